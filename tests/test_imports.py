"""What importing the package and building the ``uni6d`` parser load, and the registrations.

Each check runs in a fresh interpreter: this test process has torch and the package loaded.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
HEAVY = ("torch", "torchvision", "numpy", "cv2", "trimesh", "scipy", "pycocotools")
LIBRARY = (
    "uni6d_tv.engine.train", "uni6d_tv.engine.evaluate", "uni6d_tv.datasets", "uni6d_tv.metrics", "uni6d_tv.renderer",
    "uni6d_tv.demo.run",
)


def _run(code: str) -> dict:
    """Run ``code`` in a fresh interpreter with this checkout's sources; it prints one JSON value."""
    result = subprocess.run(
        [sys.executable, "-c", "import json, sys\n" + code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": str(SRC)},
        timeout=300,
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


def _loaded(names):
    return f"[m for m in {list(names)!r} if m in sys.modules]"


def test_the_uni6d_parser_loads_no_heavy_dependency():
    loaded = _run(f"import uni6d_tv.cli\nuni6d_tv.cli.build_parser()\nprint(json.dumps({_loaded(HEAVY + LIBRARY)}))")
    assert loaded == []


def test_the_uni6d_parser_loads_the_cli_package_and_the_training_config_only():
    """Every command module is in ``uni6d_tv.cli``; of the library only ``TrainConfig``'s
    module (plain dataclasses: the train options' defaults) is read to build the parser."""
    loaded = _run(
        "import uni6d_tv.cli\nuni6d_tv.cli.build_parser()\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('uni6d_tv'))))"
    )
    from uni6d_tv.cli import COMMAND_MODULES

    assert set(COMMAND_MODULES) <= set(loaded)
    outside_cli = {m for m in loaded if not m.startswith("uni6d_tv.cli")}
    assert outside_cli == {"uni6d_tv", "uni6d_tv._lazy", "uni6d_tv.engine", "uni6d_tv.engine.config"}


def test_import_uni6d_tv_loads_nothing_heavy():
    loaded = _run(f"import uni6d_tv\nprint(json.dumps({_loaded(HEAVY + LIBRARY)}))")
    assert loaded == []


@pytest.mark.parametrize(
    "code",
    [
        "import uni6d_tv\nimport torchvision",  # torchvision imported after the package
        "import torchvision\nimport uni6d_tv",  # and before it
        "import uni6d_tv\nuni6d_tv.encode_rgbd",  # imported by the package's own modules
        "from uni6d_tv.tv_tensors import RGBDFrame",
    ],
    ids=["after", "before", "by-the-package", "submodule"],
)
def test_builders_and_kernels_register_once_torchvision_is_loaded(code):
    """get_model finds the builders and the RGBDFrame kernels exist, but the library stays unloaded."""
    check = (
        "import torchvision\n"
        "from torchvision.transforms.v2 import functional as F\n"
        "from torchvision.transforms.v2.functional._utils import _KERNEL_REGISTRY\n"
        "from uni6d_tv.tv_tensors import RGBDFrame\n"
        "print(json.dumps([torchvision.models.get_model_builder('uni6d_resnet50_fpn').__module__,"
        f" RGBDFrame in _KERNEL_REGISTRY[F.resize], {_loaded(LIBRARY)}]))"
    )
    assert _run(code + "\n" + check) == ["uni6d_tv.models.builders", True, []]


def test_every_public_name_imports():
    import uni6d_tv

    star = _run(
        "from uni6d_tv import *\nimport uni6d_tv\n"
        "print(json.dumps(sorted(name for name in uni6d_tv.__all__ if name in globals())))"
    )
    assert star == sorted(uni6d_tv.__all__)
    for name in uni6d_tv.__all__:
        assert getattr(uni6d_tv, name) is not None, name
    assert set(uni6d_tv.__all__) <= set(dir(uni6d_tv))
    with pytest.raises(AttributeError, match="has no attribute 'nothing'"):
        uni6d_tv.nothing


def test_a_name_shared_with_its_submodule_means_the_name():
    """``uni6d_tv.engine.evaluate`` is the function, also after its module was imported first;
    ``uni6d_tv.transforms`` is the package, though it holds a ``transforms`` module."""
    kinds = _run(
        "import uni6d_tv.engine.evaluate, uni6d_tv.engine.predict\n"
        "import uni6d_tv.transforms as T\n"
        "from uni6d_tv.engine import checkpoint, evaluate, predict\n"
        "print(json.dumps([type(v).__name__ for v in (evaluate, predict, checkpoint)] + [T.__name__]))"
    )
    assert kinds == ["function", "function", "module", "uni6d_tv.transforms"]


# --- the import graph of src/ ------------------------------------------------------------------


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict:
    """Module -> the package modules it imports, at any level of its code (function-level
    imports and ``if TYPE_CHECKING:`` blocks included): ``from . import x`` and ``from .x
    import y`` resolved against the module's package, each name that is a submodule counted
    as that submodule."""
    import ast

    paths = {_module_name(p): p for p in (SRC / "uni6d_tv").rglob("*.py")}
    graph = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        imported = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
                module = ".".join(base + ([node.module] if node.module else []))
                names = [f"{module}.{alias.name}" for alias in node.names]
                submodules = [n for n in names if n in paths]
                # the module itself only where a name is not a submodule: ``from . import x``
                # of a submodule x reads no more of the package than importing x does
                targets = submodules + ([module] if len(submodules) < len(names) else [])
            else:
                continue
            imported.update(t for t in targets if t in paths and t != name)
        graph[name] = imported
    return graph


def _cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def test_the_import_graph_finds_relative_and_function_level_imports():
    graph = _import_graph()
    assert "uni6d_tv.frame" in graph["uni6d_tv"]  # under if TYPE_CHECKING:, relative
    assert "uni6d_tv.models.roi_heads" in graph["uni6d_tv.models"]  # from .roi_heads import ...
    assert "uni6d_tv.geometry" in graph["uni6d_tv.frame"]  # from .geometry import ...
    assert "uni6d_tv.metrics.bop_errors" in graph["uni6d_tv.metrics.bop"]  # from . import bop_errors
    assert "uni6d_tv.metrics" not in graph["uni6d_tv.metrics.bop"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_src_has_no_import_circle():
    """No two modules of src/uni6d_tv import each other, directly or through others; a circle
    makes the import order matter and a partly initialised module reachable."""
    cycles = _cycles(_import_graph())
    assert not cycles, "import circles in src/uni6d_tv:\n" + "\n".join(" <-> ".join(c) for c in cycles)

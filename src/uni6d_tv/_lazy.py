"""Lazy package attributes, and the registrations with torchvision that do not wait for them.

A package lists its public names once, as relative imports under ``if TYPE_CHECKING:``, which
type checkers and IDEs read as plain imports; at run time :func:`install` reads that block and
defers each import to the first access of the name (a module ``__getattr__``, PEP 562). So
``import uni6d_tv`` and ``uni6d --help`` load neither torch nor the engine, datasets, metrics
or synth until a name of theirs is used.

Two imports must not wait for a name to be used: ``uni6d_tv.models`` registers the builders
with ``torchvision.models.get_model``, and ``uni6d_tv.transforms`` registers the v2 kernels
without which torchvision would run its image kernels on an ``RGBDFrame``'s depth and pixel
coordinates. :func:`import_with_torchvision` imports them as soon as torchvision is loaded:
at once if it already is, else right after its import, and, where uni6d_tv's own modules
are what imports torchvision, right after the outermost of them has finished (before that,
the registering modules would meet partly initialised ones).
"""

import ast
import importlib
import importlib.abc
import importlib.util
import sys
import types
from typing import Dict, List, Optional, Sequence, Tuple

__all__ = ["LazyPackage", "install", "import_with_torchvision"]


class LazyPackage(types.ModuleType):
    """A package module whose public names load from their submodules on first access.

    A public name equal to its submodule's name (``uni6d_tv.engine.evaluate``, the function of
    ``engine/evaluate.py``) keeps meaning the name, as after an eager ``from .evaluate import
    evaluate``: the import system's binding of the submodule over it is skipped.
    """

    # public name -> (its submodule, relative, and the attribute read from it; None for the submodule itself)
    _lazy_names: Dict[str, Tuple[str, Optional[str]]]

    def __getattr__(self, name: str):
        origin = self.__dict__.get("_lazy_names", {}).get(name)
        if origin is None:
            raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}")
        submodule, attribute = origin
        module = importlib.import_module(submodule, self.__name__)
        value = module if attribute is None else getattr(module, attribute)
        types.ModuleType.__setattr__(self, name, value)
        return value

    def __setattr__(self, name: str, value) -> None:
        submodule = isinstance(value, types.ModuleType) and value.__name__ == f"{self.__name__}.{name}"
        if not (submodule and self._lazy_names.get(name, (None, None))[1] is not None):
            types.ModuleType.__setattr__(self, name, value)
        if submodule:  # the import system binds each submodule once it has finished loading
            _pending.run_if_ready()

    def __dir__(self) -> List[str]:
        return sorted(set(super().__dir__()) | set(self._lazy_names))


def _type_checking_imports(path: str) -> Dict[str, Tuple[str, Optional[str]]]:
    """``{name: (".submodule", attribute or None)}`` of the imports under ``if TYPE_CHECKING:`` in ``path``."""
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), path)
    names: Dict[str, Tuple[str, Optional[str]]] = {}
    for node in tree.body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            for statement in node.body:
                if not (isinstance(statement, ast.ImportFrom) and statement.level == 1):
                    raise ValueError(f"{path}: only 'from .x import y' may stand under TYPE_CHECKING")
                for alias in statement.names:
                    if statement.module is None:  # from . import submodule
                        origin = (f".{alias.name}", None)
                    else:
                        origin = (f".{statement.module}", alias.name)
                    names[alias.asname or alias.name] = origin
    return names


def install(package: str) -> None:
    """Make ``package`` (an ``__init__`` being run) a :class:`LazyPackage`.

    Args:
        package (str): the package's ``__name__``; its ``__init__.py`` holds the
            ``if TYPE_CHECKING:`` block of relative imports.
    """
    module = sys.modules[package]
    module._lazy_names = _type_checking_imports(module.__file__)
    module.__class__ = LazyPackage


class _PendingImports:
    """Modules to import once torchvision is loaded and none of ``package``'s modules is loading."""

    def __init__(self) -> None:
        self.package = ""
        self.modules: Sequence[str] = ()

    def run_if_ready(self) -> None:
        if self.modules and "torchvision" in sys.modules and not _initialising(self.package):
            self.run()

    def run(self) -> None:
        modules, self.modules = self.modules, ()  # cleared first: importing them binds submodules too
        for name in modules:
            importlib.import_module(name)


def _initialising(package: str) -> bool:
    """Whether ``package`` or a module of it is being imported (partly initialised)."""
    prefix = package + "."
    return any(
        getattr(getattr(module, "__spec__", None), "_initializing", False)
        for name, module in list(sys.modules.items())
        if name == package or name.startswith(prefix)
    )


_pending = _PendingImports()


class _AfterTorchvision(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds torchvision with the other finders; runs the pending imports once it has loaded."""

    def __init__(self) -> None:
        self._finding = False
        self._loader = None

    def find_spec(self, fullname, path=None, target=None):
        if fullname != "torchvision" or self._finding:
            return None
        self._finding = True
        try:
            spec = importlib.util.find_spec(fullname)
        finally:
            self._finding = False
        if spec is not None and spec.loader is not None:
            self._loader, spec.loader = spec.loader, self
        return spec

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        sys.meta_path.remove(self)
        module.__spec__.loader = module.__loader__ = self._loader
        self._loader.exec_module(module)
        _pending.run_if_ready()


def import_with_torchvision(package: str, modules: Sequence[str]) -> None:
    """Import ``modules`` as soon as torchvision is loaded (see the module docstring).

    Call it at the end of ``package``'s ``__init__``.

    Args:
        package (str): the package whose loading modules they must wait for (``"uni6d_tv"``).
        modules (sequence of str): absolute module names.
    """
    _pending.package, _pending.modules = package, tuple(modules)
    if "torchvision" in sys.modules:
        _pending.run()  # only the package's own __init__ is loading, and it has done its work
    else:
        sys.meta_path.insert(0, _AfterTorchvision())

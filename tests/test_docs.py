"""The documentation keeps its promises: a short README that starts with the two set-up
commands (the second being what CI runs), a Keep-a-Changelog CHANGELOG of one-line bullets,
relative links that resolve, and no measured figures or release numbers in the source's
comments and docstrings (those belong in BENCHMARKS.md and CHANGELOG.md)."""

import ast
import io
import re
import shlex
import tokenize
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
CHANGELOG = REPO / "CHANGELOG.md"
SRC = REPO / "src" / "uni6d_tv"
DOCS = sorted((REPO / "docs").glob("*.md"))

KEEP_A_CHANGELOG_SECTIONS = {"Added", "Changed", "Deprecated", "Removed", "Fixed", "Security"}
RELEASE_NUMBER = re.compile(r"\b\d+\.\d+\.\d+\b")


def _shell_blocks(text: str):
    return re.findall(r"```(?:bash|sh|shell)\n(.*?)```", text, re.DOTALL)


def _readme_commands():
    """The README's shell commands, in order, one per non-comment line of its shell blocks."""
    return [line.strip() for block in _shell_blocks(README.read_text()) for line in block.splitlines()
            if line.strip() and not line.strip().startswith("#")]  # fmt: skip


def test_readme_is_at_most_200_lines():
    lines = README.read_text().splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; move detail into docs/"


def test_readme_starts_with_the_demo_and_the_test_command():
    demo, test = _readme_commands()[:2]
    assert demo.endswith("uni6d demo --quick"), demo
    assert 'pip install -e ".[demo]"' in demo
    assert 'pip install -e ".[test]"' in test and test.endswith("python -m pytest -q"), test


def test_ci_runs_the_readme_test_command():
    readme_pytest = _readme_commands()[1].split("&&")[-1].strip()
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    ci_pytest = [line.strip() for line in ci if "pytest" in line and not line.strip().startswith("#")]
    assert ci_pytest == [readme_pytest], (ci_pytest, readme_pytest)
    assert 'pip install -q -e ".[test]"' in (REPO / ".ci" / "run").read_text()


def test_changelog_follows_keep_a_changelog_with_one_line_bullets():
    text = CHANGELOG.read_text()
    lines = text.splitlines()
    assert lines[0] == "# Changelog"
    releases = [line for line in lines if line.startswith("## ")]
    assert releases[0] == "## [Unreleased]", releases[0]
    for heading in releases[1:]:
        assert re.fullmatch(r"## \[\d+\.\d+\.\d+\] - \d{4}-\d{2}-\d{2}", heading), heading
    sections = {line[4:] for line in lines if line.startswith("### ")}
    assert sections <= KEEP_A_CHANGELOG_SECTIONS, sections - KEEP_A_CHANGELOG_SECTIONS
    in_release = False
    for number, line in enumerate(lines, 1):
        in_release = in_release or line.startswith("## ")
        if not in_release or not line.strip() or line.startswith("#"):
            continue
        assert line.startswith("- "), f"CHANGELOG.md:{number} is not a one-line bullet: {line[:80]!r}"
        assert not line.startswith("-  "), f"CHANGELOG.md:{number}: {line[:80]!r}"


def _relative_links(path: Path):
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.DOTALL)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        yield target.split("#", 1)[0]


@pytest.mark.parametrize("page", [README, REPO / "BENCHMARKS.md", *DOCS], ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page):
    missing = [target for target in _relative_links(page) if not (page.parent / target).exists()]
    assert not missing, f"{page.relative_to(REPO)} links to missing files: {missing}"


def test_the_readme_links_every_docs_page():
    linked = {(README.parent / target).resolve() for target in _relative_links(README)}
    unlinked = [p.name for p in DOCS if p.resolve() not in linked]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"


def _comments_and_docstrings(path: Path):
    """``(line, text)`` of every comment and docstring (module, class, function, attribute) of a file."""
    source = path.read_text()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            yield token.start[0], token.string
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            yield node.lineno, node.value.value


def test_no_release_number_or_benchmarks_reference_in_source_comments():
    """Measured figures and release narrative live in BENCHMARKS.md and CHANGELOG.md; a
    comment keeps the reason. Fails until every part of the source is cleaned."""
    found = []
    for path in sorted(SRC.rglob("*.py")):
        for line, text in _comments_and_docstrings(path):
            for match in [*RELEASE_NUMBER.finditer(text), *re.finditer("BENCHMARKS", text)]:
                found.append(f"{path.relative_to(REPO)}:{line}: {match.group(0)}")
    assert not found, "comments or docstrings with a release number or 'BENCHMARKS':\n" + "\n".join(found)


def test_the_source_scan_sees_comments_and_docstrings(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text('"""Module, 1.2.3."""\nX = 1  # see BENCHMARKS\n#: attribute doc 0.5.0\nY = "0.5.0 is data"\n')
    texts = [text for _, text in _comments_and_docstrings(sample)]
    assert "Module, 1.2.3." in texts and "# see BENCHMARKS" in texts and "#: attribute doc 0.5.0" in texts
    assert all("is data" not in text for text in texts)


def test_readme_commands_parse_as_shell():
    for command in _readme_commands():
        shlex.split(command, comments=True)

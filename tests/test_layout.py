"""The package's shape: data flows one way, no import circle, small files, nothing cited from
outside the repository."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "formation"

LAYERS = [
    {"formation.tree", "formation.config", "formation.config_fields"},
    {"formation.sim"},
    {"formation.control"},
    {"formation.checkpoint", "formation.models"},
    {"formation.evaluation", "formation.evaluate", "formation.views"},
    {"formation.training"},
]
"""Each layer may import its own and the layers above it, never one below."""


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> int | None:
    for i, layer in enumerate(LAYERS):
        if any(module == m or module.startswith(m + ".") for m in layer):
            return i
    return None


def imports(path: Path, top_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return {m for m in out if m == "formation" or m.startswith("formation.")}


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def test_every_import_goes_up_the_layers():
    for name, path in MODULES.items():
        mine = layer_of(name)
        for target in imports(path, top_level_only=False):
            theirs = layer_of(target)
            if mine is None or theirs is None:
                continue
            assert theirs <= mine, f"{name} (layer {mine}) imports {target} (layer {theirs})"


def test_no_import_circle():
    graph = {
        name: imports(path, top_level_only=False) & set(MODULES) for name, path in MODULES.items()
    }
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                raise AssertionError("import circle: " + " -> ".join([*stack, node, nxt]))
            if nxt not in state:
                visit(nxt, [*stack, node])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [])


def test_no_source_file_over_500_lines():
    for path in [*PACKAGE.rglob("*.py"), *(ROOT / "recipes").glob("*.py")]:
        lines = len(path.read_text(encoding="utf-8").splitlines())
        assert lines <= 500, f"{path.relative_to(ROOT)} has {lines} lines"


def test_the_readme_is_a_front_page():
    lines = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert lines <= 120, f"README.md has {lines} lines: keep the front page within 120"


def test_nothing_cites_a_file_outside_the_repository():
    outside = "SPEC" + ".md"
    for path in ROOT.rglob("*"):
        if any(p in path.parts for p in (".git", "outputs", "_build", ".venv")):
            continue
        if path.is_file() and path.suffix in {".py", ".md", ".yaml", ".toml", ".txt"}:
            assert outside not in path.read_text(encoding="utf-8", errors="ignore"), path

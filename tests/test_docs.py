"""The documentation cannot drift from the code.

1. Every ```python block of ``docs/*.md`` runs: the blocks of one page in order, in one
   namespace, in a temporary working directory (a block preceded by a ``<!-- skip-test -->``
   line is left out; use that sparingly).
2. The tables that restate the code are complete and their defaults right: every field of
   every ``EnvConfig`` group and the observation-feature and reward-term tables
   (``docs/task.md``), every key of ``recipes/ddpg_formation.yaml`` (``docs/training.md``); the
   quickstart's install commands are the README's.
3. The site builds with ``sphinx-build -W --keep-going`` (skipped without Sphinx), as CI does,
   and no built page shows leftover directive markup to a reader.
"""

from __future__ import annotations

import dataclasses
import html
import math
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from formation.config import GROUPS
from formation.sim import features, rewards

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))
SKIP_MARK = "<!-- skip-test -->"
RUN_CHECKPOINT = "outputs/run/checkpoint.pt"
"""The path a page's examples use for a trained run's checkpoint."""

_FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*(?P<info>.*?)\s*$")
# Directives whose body is Markdown (so python blocks inside them are examples too).
_CONTAINERS = {
    "note",
    "tip",
    "warning",
    "important",
    "admonition",
    "seealso",
    "hint",
    "attention",
    "caution",
    "danger",
    "error",
    "topic",
    "sidebar",
    "dropdown",
}
_CODE_DIRECTIVES = {"code-block", "code", "sourcecode"}


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """``(first line number, source)`` of every runnable python block of a Markdown page."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks: list[tuple[int, str]] = []
    containers: list[str] = []  # fences of the open directives whose body is Markdown
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, info = m["fence"], m["info"]
        if not info and containers and fence[0] == containers[-1][0]:
            if len(fence) >= len(containers[-1]):
                containers.pop()  # the end of a directive's body
            i += 1
            continue
        words = info.split()
        name = words[0] if words else ""
        directive = name[1:-1] if name.startswith("{") and name.endswith("}") else None
        if directive in _CONTAINERS:
            containers.append(fence)  # scan the directive's Markdown body like the page itself
            i += 1
            continue
        is_python = name in ("python", "py", "python3") or (
            directive in _CODE_DIRECTIVES and len(words) > 1 and words[1] in ("python", "py")
        )
        # the closing fence: the same character, at least as long, nothing after it
        close = re.compile(rf"^ {{0,3}}{re.escape(fence[0])}{{{len(fence)},}}\s*$")
        j = i + 1
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        if is_python:
            body = lines[i + 1 : j]
            start = i + 2
            if directive:  # drop the directive's options (":caption: ...") and the blank after
                while body and body[0].startswith(":"):
                    body, start = body[1:], start + 1
                if body and not body[0].strip():
                    body, start = body[1:], start + 1
            previous = next((ln.strip() for ln in reversed(lines[:i]) if ln.strip()), "")
            if previous != SKIP_MARK:
                blocks.append((start, "\n".join(body)))
        i = j + 1
    return blocks


def test_the_block_parser(tmp_path):
    page = "\n".join(
        [
            "text",
            "```python",
            "a = 1",
            "```",
            "<!-- skip-test -->",
            "",
            "```python",
            "raise SystemExit('skipped')",
            "```",
            "````markdown",
            "```python",
            "raise SystemExit('inside another block')",
            "```",
            "````",
            "```{code-block} python",
            ":caption: c",
            "",
            "b = a + 1",
            "```",
            "````{note}",
            "```python",
            "c = b + 1",
            "```",
            "````",
            "```bash",
            "exit 1",
            "```",
            "```python",
            "d = c + 1",
            "```",
        ]
    )
    path = tmp_path / "probe.md"
    path.write_text(page)
    blocks = python_blocks(path)
    assert [code for _, code in blocks] == ["a = 1", "b = a + 1", "c = b + 1", "d = c + 1"]
    assert [line for line, _ in blocks] == [3, 18, 22, 29]


def test_pages_have_examples():
    assert PAGES, "no docs/*.md found"
    assert sum(len(python_blocks(p)) for p in PAGES) >= 10


@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p)], ids=lambda p: p.name)
def test_page_examples_run(page, tmp_path, monkeypatch, request):
    monkeypatch.chdir(tmp_path)
    if RUN_CHECKPOINT in page.read_text(encoding="utf-8"):
        # the page reuses a trained run: the checkpoint of a short run of today's recipe
        target = tmp_path / RUN_CHECKPOINT
        target.parent.mkdir(parents=True)
        shutil.copy(request.getfixturevalue("recipe_checkpoint"), target)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    start = time.perf_counter()
    try:
        for line, code in python_blocks(page):
            # pad so that tracebacks give the line numbers of the Markdown page
            source = "\n" * (line - 1) + code
            exec(compile(source, str(page), "exec"), namespace)  # noqa: S102
    finally:
        torch.set_num_threads(threads)
    elapsed = time.perf_counter() - start
    assert elapsed < 30, f"{page.name}: the examples took {elapsed:.0f} s; keep them fast"


# ------------------------------------------------------------------------------ restated tables
def table_after(page: Path, marker: str) -> dict[str, str]:
    """``{first cell: second cell}`` of the Markdown table that follows ``marker``, backticks
    stripped."""
    lines = page.read_text(encoding="utf-8").splitlines()
    start = lines.index(marker) + 1
    rows: dict[str, str] = {}
    for line in lines[start:]:
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 2 or set(cells[0]) <= {"-", ":"}:
            continue
        key = cells[0].strip("`")
        if key in ("field", "key"):
            continue
        rows[key] = cells[1].strip("`")
    return rows


def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, int | float) and isinstance(b, int | float) and math.isclose(a, b)
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b and type(a) is type(b)


@pytest.mark.parametrize("group", list(GROUPS))
def test_envconfig_tables_list_every_field_with_its_default(group):
    rows = table_after(DOCS / "task.md", f"<!-- envconfig-table: {group} -->")
    instance = GROUPS[group]()
    fields = {f.name: getattr(instance, f.name) for f in dataclasses.fields(instance)}
    missing = sorted(set(fields) - set(rows))
    unknown = sorted(set(rows) - set(fields))
    assert not missing, f"docs/task.md's {group} table lacks field(s) {missing}"
    assert not unknown, f"docs/task.md's {group} table lists unknown field(s) {unknown}"
    for name, text in rows.items():
        documented = eval(text, {"math": math})  # noqa: S307 - our own docs
        assert _same(documented, fields[name]), (
            f"docs/task.md: {group}.{name} is documented as {text}, the default is {fields[name]!r}"
        )


@pytest.mark.parametrize("group", ["leader", "followers"])
@pytest.mark.parametrize("module", [features, rewards], ids=["features", "rewards"])
def test_feature_and_term_tables_are_the_declarations(module, group):
    """docs/task.md's observation and reward tables are written from the registries."""
    name = module.__name__.rsplit(".", 1)[-1]
    lines = (DOCS / "task.md").read_text(encoding="utf-8").splitlines()
    start = lines.index(f"<!-- {name}-table: {group} -->") + 1
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
    assert "\n".join(lines[start:end]) + "\n" == module.markdown_table(group), (
        f"docs/task.md's {name} table of the {group} is not the declarations': paste "
        f"formation.sim.{name}.markdown_table({group!r}) after its marker"
    )


def _flatten(node: dict, prefix: str = "") -> dict[str, object]:
    out = {}
    for key, value in node.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def test_recipe_table_lists_every_yaml_key_with_its_default():
    config = yaml.safe_load((ROOT / "recipes" / "ddpg_formation.yaml").read_text())
    config.pop("defaults", None)
    config.pop("hydra", None)  # Hydra's own settings, described in prose
    keys = _flatten(config)
    rows = table_after(DOCS / "training.md", "<!-- recipe-config-table -->")
    missing = sorted(set(keys) - set(rows))
    unknown = sorted(set(rows) - set(keys))
    assert not missing, f"docs/training.md's config table lacks key(s) {missing}"
    assert not unknown, f"docs/training.md's config table lists unknown key(s) {unknown}"
    for key, text in rows.items():
        documented = yaml.safe_load(text)
        assert _same(documented, keys[key]), (
            f"docs/training.md: {key} is documented as {text}, the YAML has {keys[key]!r}"
        )


def test_quickstart_commands_are_the_readme_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    quickstart = (DOCS / "quickstart.md").read_text(encoding="utf-8")
    commands = [ln for ln in quickstart.splitlines() if ln.startswith("python -m venv")]
    assert len(commands) == 2
    for command in commands:
        assert command in readme.splitlines(), f"not in README.md: {command}"


def test_figures_exist_and_are_small():
    figures = [DOCS / "_static" / "formation.gif", DOCS / "_static" / "paper9_classical.png"]
    for figure in figures:
        assert figure.is_file(), f"{figure} is missing: run python docs/make_figures.py"
    total = sum(f.stat().st_size for f in (DOCS / "_static").iterdir() if f.is_file())
    assert total < 2_000_000, f"docs/_static holds {total / 1e6:.1f} MB; keep it under 2 MB"


# ------------------------------------------------------------------------------ the build
def test_sphinx_build_has_no_warning(tmp_path):
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    pytest.importorskip("furo")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sphinx",
            "-W",
            "--keep-going",
            "-q",
            "-b",
            "html",
            str(DOCS),
            str(tmp_path / "html"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, (
        f"sphinx-build failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-8000:]}"
    )
    assert (tmp_path / "html" / "index.html").is_file()
    stray = stray_markup(tmp_path / "html")
    assert not stray, "markup a reader would see on the built pages:\n" + "\n".join(stray)


_STRAY = re.compile(
    r"```\{|:(width|align|alt|height|scale|name|class|caption|maxdepth|language):"
    r"|\{(ref|doc|class|func|meth|mod|data|attr)\}`|<!--"
)


def stray_markup(html_dir: Path) -> list[str]:
    """Leftover MyST/Sphinx markup in the text a reader sees, per built page (code blocks
    excluded: they may show markup on purpose)."""
    hits = []
    for page in sorted(html_dir.rglob("*.html")):
        if "_modules" in page.parts or page.name in {"genindex.html", "search.html"}:
            continue
        body = page.read_text(encoding="utf-8").split("<article", 1)[-1]
        body = body.split("</article>", 1)[0]
        body = re.sub(r"<pre.*?</pre>", "", body, flags=re.S)
        text = html.unescape(re.sub(r"<[^>]+>", "", body))
        hits += [
            f"{page.relative_to(html_dir)}: ...{text[max(0, m.start() - 50) : m.end() + 30]!r}"
            for m in _STRAY.finditer(text)
        ]
    return hits


def test_stray_markup_finds_a_broken_figure(tmp_path):
    page = tmp_path / "page.html"
    page.write_text(
        "<article><p>layout 0 :width: 400px :align: center</p>"
        "<pre>```{figure} x.png</pre></article>"
    )
    assert len(stray_markup(tmp_path)) == 2  # :width: and :align:, not the code block
    page.write_text("<article><p>a figure</p></article>")
    assert stray_markup(tmp_path) == []

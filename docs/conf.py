"""Sphinx configuration of the formation documentation.

Build (warnings are errors, as in CI)::

    pip install -e ".[docs]"
    sphinx-build -W --keep-going -b html docs docs/_build/html

Nothing here needs a network: no intersphinx, no remote images, no analytics.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the package, even without an editable install
os.environ.setdefault("MPLBACKEND", "Agg")

import formation  # noqa: E402

# -- project -------------------------------------------------------------------------------
project = "formation"
author = "formation developers"
copyright = "formation developers, MIT License"
release = formation.__version__
version = release

# -- general -------------------------------------------------------------------------------
extensions = [
    "myst_parser",  # Markdown pages
    "sphinx.ext.autodoc",  # API reference from the docstrings
    "sphinx.ext.napoleon",  # Google-style docstrings
    "sphinx.ext.viewcode",  # highlighted source pages, built locally
]
source_suffix = {".md": "markdown"}
root_doc = "index"
# benchmarks_results.md is pulled into benchmarks.md with {include}; make_figures.py is a script,
# not a page.
exclude_patterns = ["_build", "benchmarks_results.md", "Thumbs.db", ".DS_Store"]
templates_path: list[str] = []

myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3  # #section-name links to headings of levels 1-3

# -- autodoc -------------------------------------------------------------------------------
autodoc_default_options = {
    "members": True,
    "member-order": "bysource",
    "show-inheritance": True,
}
autodoc_typehints = "signature"
autodoc_preserve_defaults = True  # function defaults as written in the source
autoclass_content = "class"
# Methods that override a third-party one without a docstring of their own (gymnasium.Env.step,
# ParallelEnv.render, ...) would show the third party's text, written for its own generic API and
# not always valid reStructuredText: leave them out instead.
autodoc_inherit_docstrings = False
python_use_unqualified_type_names = True  # "Formation | str", not "formation.tree.Formation | str"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_attr_annotations = True

# -- HTML ----------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"formation {release}"
html_static_path = ["_static"]
html_theme_options = {"navigation_with_keys": True}
html_show_sourcelink = False


# -- napoleon and attribute docstrings -----------------------------------------------------
# Napoleon reads the first line of an attribute's or a module constant's docstring as
# "type: description" and splits it at the first colon, so that
#     LEFT = 3 * math.pi / 4
#     """The paper's "Left" follower: behind the parent, ..."""
# would render with the type "The paper's "Left" follower". This project gives types as
# annotations, never in docstrings, and its attribute docstrings are plain reStructuredText: they
# are kept as written (saved before napoleon runs, priority 500, and put back after it).
_ATTRIBUTE_DOCSTRINGS: dict[str, list[str]] = {}


def _save_attribute_docstring(app, what, name, obj, options, lines):
    if what in ("attribute", "data"):
        _ATTRIBUTE_DOCSTRINGS[name] = list(lines)


def _restore_attribute_docstring(app, what, name, obj, options, lines):
    if what in ("attribute", "data") and name in _ATTRIBUTE_DOCSTRINGS:
        lines[:] = _ATTRIBUTE_DOCSTRINGS.pop(name)


# -- signatures --------------------------------------------------------------------------------
# TorchRL's EnvBase has a metaclass whose __call__(*args, **kwargs) autodoc would show as the
# signature of every env class: show the class's own __init__ signature instead.
def _init_signature(app, what, name, obj, options, signature, return_annotation):
    if what == "class" and signature == "(*args, **kwargs)" and "__init__" in vars(obj):
        import inspect

        try:  # the annotations are strings (from __future__ import annotations)
            sig = inspect.signature(obj.__init__, eval_str=True)
        except Exception:  # a name only imported for type checking: show the strings
            sig = inspect.signature(obj.__init__)
        params = list(sig.parameters.values())[1:]  # without self
        return str(sig.replace(parameters=params, return_annotation=inspect.Signature.empty)), None
    return None


def setup(app):
    app.connect("autodoc-process-docstring", _save_attribute_docstring, priority=100)
    app.connect("autodoc-process-docstring", _restore_attribute_docstring, priority=900)
    app.connect("autodoc-process-signature", _init_signature)

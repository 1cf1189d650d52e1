"""Sphinx configuration of the sb3-gps documentation (``make docs``).

The API reference is generated at build time (``apigen.write_pages`` of ``docs/apigen.py``): one page per
subpackage or top-level module of ``sb3_gps`` under ``docs/api/generated/`` (git-ignored), each with an
``automodule`` per module found by walking the package, so a new module shows up without editing the docs.
Every object is documented once, at the module that defines it (its members are named explicitly, so the
packages' re-exports are not documented twice), which keeps ``-W`` builds free of duplicate-object warnings.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path[:0] = [str(ROOT), str(DOCS)]
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import apigen  # noqa: E402  (docs/apigen.py)
from sphinx.util.inspect import TypeAliasForwardRef  # noqa: E402

import sb3_gps  # noqa: E402

project = "sb3-gps"
author = "sb3-gps developers"
copyright = "2026, sb3-gps developers"
release = sb3_gps.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
templates_path: list[str] = []

# Markdown pages: MyST with ``:::`` fences, ``$...$`` math and heading anchors for cross-page links.
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3

# autodoc: the docstrings are reST with ``:param x:`` fields; the types come from the signatures.
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_member_order = "bysource"
autodoc_class_signature = "mixed"
autodoc_default_options = {
    "members": True,
    "undoc-members": True,
    "show-inheritance": True,
}
autodoc_preserve_defaults = True
# The annotations are strings (``from __future__ import annotations``): name the package's type aliases so that
# signatures read ``X: Array`` (a link) instead of the expanded ``ndarray[tuple[Any, ...], dtype[float64]]``.
# Several modules define the same alias (``Array``, ``StateDiff``); each maps to one documented definition.
autodoc_type_aliases = {
    "Array": "~sb3_gps.dynamics.base.Array",
    "IndexArray": "~sb3_gps.dynamics.tangent.IndexArray",
    "StateDiff": "~sb3_gps.costs.quadratic.StateDiff",
    "Demonstration": "~sb3_gps.algos.base.Demonstration",
    "PolicyMean": "~sb3_gps.trajopt.policy_kl.PolicyMean",
    "PolicyMeanJacobian": "~sb3_gps.trajopt.policy_kl.PolicyMeanJacobian",
    "StateAdd": "~sb3_gps.trajopt.policy_kl.StateAdd",
    "NDArrayBool": "~sb3_gps.evaluation.NDArrayBool",
    "FeatureKind": "~sb3_gps.envs.base.FeatureKind",
    "ArrayLike": "~numpy.typing.ArrayLike",
}


def _alias_name(self: object) -> str:
    return self.name  # type: ignore[attr-defined]


# Sphinx 9.0.4 renders an aliased type inside a union (``Array | None``) by its ``repr``,
# ``TypeAliasForwardRef('...')``; its name is what the alias stands for.
TypeAliasForwardRef.__repr__ = _alias_name  # type: ignore[method-assign]
# Without network there is no intersphinx: references to numpy, torch or SB3 stay plain text.
nitpicky = False

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-gps {release}"
html_static_path: list[str] = []
html_theme_options = {"navigation_depth": 3, "collapse_navigation": False}

# Pages of the API reference, written before every build (see the module docstring).
API_DIR = DOCS / "api" / "generated"


def _resolve_alias_strings(app: object, doctree: object) -> None:
    """Map type names that autodoc left as strings (a class's ``__init__`` annotations, shown with the class)
    through ``autodoc_type_aliases`` too, so ``StateDiff`` links to the one documented definition instead of
    matching every module's copy."""
    from docutils import nodes
    from sphinx.addnodes import pending_xref

    assert isinstance(doctree, nodes.Node)
    for node in doctree.findall(pending_xref):
        target = autodoc_type_aliases.get(node.get("reftarget", ""))
        if node.get("refdomain") == "py" and target is not None:
            node["reftarget"] = target.lstrip("~")


def _class_typehints_from_init(
    app: object, what: str, name: str, obj: object, options: object, signature: object, return_annotation: object
) -> None:
    """Record a class's parameter types from its ``__init__``. Sphinx 9.0.4 reads ``typing.get_type_hints(cls)``,
    the class-*attribute* annotations, and matches them to the constructor's parameters by name, so
    ``GuidedPolicySearch.policy: GaussianMlpPolicy`` became the type of the ``policy`` argument
    (``str | type[GaussianMlpPolicy]``). Runs after autodoc's own recorder and replaces what it recorded."""
    import inspect

    from sphinx.ext.autodoc.typehints import record_typehints

    if what == "class" and inspect.isclass(obj):
        annotations = app.env.current_document.autodoc_annotations  # type: ignore[attr-defined]
        annotations.pop(name, None)
        record_typehints(app, what, name, obj.__init__, options, "", "")  # type: ignore[arg-type]
        annotations.get(name, {}).pop("return", None)


def setup(app):  # noqa: ANN001, ANN201 (Sphinx's hook)
    # Before Sphinx reads any source: the pages must exist when it collects the documents.
    apigen.write_pages(API_DIR)
    app.connect("autodoc-process-signature", _class_typehints_from_init, priority=600)
    app.connect("doctree-read", _resolve_alias_strings)

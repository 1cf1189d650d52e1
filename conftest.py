"""Every Python example of the documentation is a test: the ```python blocks of ``README.md`` and ``docs/**/*.md``.

Sybil (https://sybil.readthedocs.io) collects each fenced ``python`` block as one pytest item; the blocks of a
page run in order in one namespace, as a reader would paste them. ``<!-- skip: next -->`` before a block keeps
it from running (used only where a page says why). Each page runs in a fresh temporary folder (what the
examples write stays out of the checkout) with headless rendering. ``make unit`` passes ``README.md docs`` to
pytest (as ``testpaths`` in pyproject.toml does), so ``make test`` runs them with the unit tests.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sybil import Sybil
from sybil.parsers.myst import PythonCodeBlockParser, SkipParser

ROOT = Path(__file__).resolve().parent
DOCS = ROOT / "docs"


@pytest.fixture(scope="module")  # one per page: Sybil scopes "module" fixtures to the document
def doc_workdir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A fresh working directory for one page, with headless rendering; the old directory comes back after."""
    path = tmp_path_factory.mktemp("doc")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(path)
        mp.setenv("MUJOCO_GL", "egl")
        mp.setenv("SDL_VIDEODRIVER", "offscreen")
        yield path


_sybil = Sybil(
    parsers=[PythonCodeBlockParser(), SkipParser()],
    patterns=["*.md"],
    fixtures=["doc_workdir"],
)
_collect = _sybil.pytest()


def is_documentation(path: Path) -> bool:
    """``README.md`` and the Markdown pages under ``docs/`` (not the built site under ``docs/_build/``)."""
    path = path.resolve()
    if path == ROOT / "README.md":
        return True
    return path.suffix == ".md" and DOCS in path.parents and DOCS / "_build" not in path.parents


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    """Hand README.md and the docs' Markdown pages to Sybil (other files are collected as usual)."""
    if is_documentation(file_path):
        return _collect(file_path, parent)
    return None

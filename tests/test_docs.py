"""The documentation: the API reference lists every public class and function, and every Python example of the
docs and the README is collected as a test (the examples themselves run as tests through ``conftest.py``)."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import re
from pathlib import Path
from types import ModuleType

import pytest
from _scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
INVENTORY = DOCS / "_build" / "html" / "objects.inv"


def _apigen() -> ModuleType:
    return load_script(DOCS / "apigen.py", "docs_apigen")


def test_the_reference_covers_every_public_class_and_function_defined_in_a_public_module() -> None:
    """A second opinion on ``docs/apigen.py``'s source reading: every class or function whose ``__module__`` is a
    public module of the package, under a public name there, is in the list the reference documents."""
    apigen = _apigen()
    documented = set(apigen.public_classes_and_functions())
    missing = []
    for name in apigen.public_modules():
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if attr.startswith("_") or not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            if getattr(obj, "__module__", None) == name and obj.__name__ == attr:
                if f"{name}.{attr}" not in documented:
                    missing.append(f"{name}.{attr}")
    assert not missing, f"not in the API reference: {missing}"
    # The private module's re-exports are documented by the package that lists them.
    assert "sb3_gps.register_envs" in documented


@pytest.mark.skipif(not INVENTORY.exists(), reason="the docs are not built (make docs)")
def test_the_built_reference_lists_every_public_class_and_function() -> None:
    from sphinx.util.inventory import InventoryFile

    with INVENTORY.open("rb") as f:
        inventory = InventoryFile.load(f, "", lambda base, uri: uri)
    # Any Python object kind: an alias such as ``MlpPolicy = GaussianMlpPolicy`` is listed as an attribute.
    listed = {name for kind, objects in inventory.items() if kind.startswith("py:") for name in objects}
    missing = sorted(set(_apigen().public_classes_and_functions()) - listed)
    assert not missing, f"missing from {INVENTORY} (rebuild with make docs): {missing}"


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)]


def test_every_python_block_of_the_docs_and_the_readme_is_collected() -> None:
    """Sybil runs ```python fences only: a block fenced as ```py or ```python3 would silently not run."""
    root_conftest = load_script(ROOT / "conftest.py", "root_conftest")

    for page in _pages():
        assert root_conftest.is_documentation(page), page
        text = page.read_text()
        fences = re.findall(r"^\s*```+\s*\{?([A-Za-z0-9_-]*)\}?", text, flags=re.MULTILINE)
        assert not [f for f in fences if f in ("py", "python3", "pycon", "ipython")], f"{page}: use ```python"
        blocks = len(re.findall(r"^\s*```python\s*$", text, flags=re.MULTILINE))
        skipped = len(re.findall(r"<!--\s*skip:\s*next", text))
        examples = list(root_conftest._sybil.parse(page).examples())
        # One example per block, plus one per skip directive (Sybil's skip markers are examples too).
        assert len(examples) == blocks + skipped, f"{page}: {len(examples)} examples for {blocks} ```python blocks"

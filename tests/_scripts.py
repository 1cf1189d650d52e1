"""Loading the scripts of ``benchmarks/`` in tests: they are files, not a package."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(path: Path | str, module_name: str | None = None) -> ModuleType:
    """Import a script as a module under its own name in ``sys.modules``.

    It is registered there before it runs because dataclasses look their module up in ``sys.modules``.

    :param path: the script's path, or the name of a file in ``benchmarks/`` without ``.py``.
    :param module_name: the name to register it under; by default the file's stem. Tests that need a fresh
        copy of a script that another test also loads (module-level state) give their own.
    :return: the executed module.
    """
    file = Path(path) if isinstance(path, Path) or str(path).endswith(".py") else BENCHMARKS / f"{path}.py"
    name = module_name or file.stem
    spec = importlib.util.spec_from_file_location(name, file)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load the script {file}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module

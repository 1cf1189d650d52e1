"""The benchmarks use sb3_gps' public API only: no underscored attribute, method or module of the package.

A benchmark that reaches into internals (or copies them) breaks silently when they change; what a benchmark
needs belongs in the public API. The check reads the benchmarks' syntax trees, so comments and strings
(which may name internals to explain them) do not count.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

BENCHMARKS = sorted((Path(__file__).parent.parent / "benchmarks").glob("*.py"))


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(source: str) -> list[str]:
    """``line: what`` for every underscored attribute access and every underscored name imported from sb3_gps,
    in line order."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            found.append(f"{node.lineno}: .{node.attr}")
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "sb3_gps":
            parts = (node.module or "").split(".")
            found += [f"{node.lineno}: {node.module}" for p in parts if _private(p)]
            found += [f"{node.lineno}: {node.module}.{a.name}" for a in node.names if _private(a.name)]
        elif isinstance(node, ast.Import):
            found += [
                f"{node.lineno}: {a.name}"
                for a in node.names
                if a.name.split(".")[0] == "sb3_gps" and any(_private(p) for p in a.name.split("."))
            ]
    return sorted(found, key=lambda use: int(use.split(":")[0]))


def test_the_check_finds_what_it_should():
    source = (
        "import sb3_gps._hidden\n"
        "from sb3_gps.algos import _helper\n"
        "from sb3_gps.algos._impl import thing\n"
        "model._policy_rollouts(deterministic=True)\n"
        "x = dyn._rollout_datas\n"
        "# model._in_a_comment()\n"
        "s = 'model._in_a_string()'\n"
        "y = obj.__class__\n"
    )
    assert [u.split(": ")[0] for u in private_uses(source)] == ["1", "2", "3", "4", "5"]


@pytest.mark.parametrize("path", BENCHMARKS, ids=lambda p: p.name)
def test_benchmark_uses_no_private_name(path):
    assert BENCHMARKS, "no benchmarks found"
    assert private_uses(path.read_text()) == []

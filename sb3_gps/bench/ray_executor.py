"""Run benchmark runs as Ray tasks (``--executor ray``; ``pip install sb3-gps[ray]``).

The tasks call the same :func:`~sb3_gps.bench.runner.execute_run` as the local executors, one CPU each and
single-threaded; the run directories must be on storage every node sees (a shared file system), since each
task writes its own results there. ``ray`` is imported only here.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

from sb3_gps.bench.config import RunSpec
from sb3_gps.bench.runner import SINGLE_THREAD_ENV, execute_run

logger = logging.getLogger(__name__)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("--executor ray needs Ray: pip install 'sb3-gps[ray]' (or pip install ray)") from e
    return ray


def run_ray(
    specs: Iterable[RunSpec],
    address: str | None = "auto",
    num_cpus: int | None = None,
    on_result: Callable[[RunSpec, dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the specs as Ray tasks and wait for all of them.

    :param specs: the runs (finished ones return at once, from their result files).
    :param address: the cluster to join (``"auto"``: the running cluster); ``None`` starts a local Ray
        with ``num_cpus`` CPUs. Ignored when Ray is already initialized.
    :param num_cpus: CPUs of a local Ray (``address=None``).
    :param on_result: called with each run and its result as it finishes.
    :return: the results, in the order of ``specs``.
    """
    ray = _import_ray()
    if not ray.is_initialized():
        if address is None:
            ray.init(num_cpus=num_cpus)
        else:
            ray.init(address=address)
    # absolute directories (a task's working directory is the worker's) and no per-run bars in the workers
    specs = [replace(s, out=Path(s.out).resolve(), progress=False, threads=1) for s in specs]
    task = ray.remote(num_cpus=1)(execute_run).options(runtime_env={"env_vars": dict(SINGLE_THREAD_ENV)})
    refs = {task.remote(s): i for i, s in enumerate(specs)}
    results: list[dict[str, Any] | None] = [None] * len(specs)
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for ref in ready:
            i = refs[ref]
            results[i] = ray.get(ref)
            if on_result is not None:
                on_result(specs[i], results[i])  # type: ignore[arg-type]
    return [r for r in results if r is not None]

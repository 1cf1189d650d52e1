"""Spawned, single-threaded worker processes: the suite runner's pool and the driving experiment's tasks.

Workers are started with ``spawn`` (not ``fork``: the parent may hold torch's and BLAS's thread pools) and
with one BLAS thread each, so ``jobs`` workers use ``jobs`` cores and not ``jobs`` times all of them. BLAS
reads its thread count when numpy is imported, which in a spawned child happens while the task's module is
unpickled, before any initializer runs; so the variables are set in the parent's environment, which the
children inherit, for as long as the pool may start workers.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import ExitStack, contextmanager
from types import TracebackType
from typing import Any, TypeVar

SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
"""Environment of parallel workers: one BLAS thread each (torch is set to one thread too)."""

LOG_FORMAT = "%(asctime)s %(name)s: %(message)s"
"""The format of the workers' log records (the experiments' own)."""

R = TypeVar("R")


def init_single_threaded_worker(log_level: int | None = None) -> None:
    """Initializer of a pool worker: one thread for BLAS and torch, and optionally logging to stderr.

    :param log_level: the level of a root handler in :data:`LOG_FORMAT`; ``None`` leaves logging alone.
    """
    os.environ.update(SINGLE_THREAD_ENV)
    import torch as th

    th.set_num_threads(1)
    if log_level is not None:
        logging.basicConfig(level=log_level, format=LOG_FORMAT)


@contextmanager
def single_threaded_pool(jobs: int, log_level: int | None = None) -> Iterator[ProcessPoolExecutor]:
    """A ``spawn`` process pool of ``jobs`` single-threaded workers (module docstring).

    :param jobs: the number of worker processes.
    :param log_level: passed to :func:`init_single_threaded_worker`.
    :return: a context manager of the pool; the parent's environment is restored when it closes.
    :raises ValueError: if ``jobs < 1``.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)
    try:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=init_single_threaded_worker, initargs=(log_level,)
        ) as pool:
            yield pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Workers:
    """Runs independent tasks in this process (``jobs=1``) or in ``jobs`` spawned single-threaded processes.

    Results come back in the order of the inputs, so what is computed from them does not depend on ``jobs``.
    Tasks and their arguments must be picklable when ``jobs > 1``. Use it as a context manager; the pool is
    started on entry and shut down on exit.

    :param jobs: the number of processes; 1 runs every task here, in order.
    :param log_level: the workers' logging level (:func:`init_single_threaded_worker`); ``None``: this
        process's root level.
    :raises ValueError: if ``jobs < 1``.
    """

    def __init__(self, jobs: int = 1, log_level: int | None = None) -> None:
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs = int(jobs)
        self.log_level = logging.getLogger().getEffectiveLevel() if log_level is None else log_level
        self._stack: ExitStack | None = None
        self._pool: Executor | None = None

    def __enter__(self) -> Workers:
        if self.jobs > 1:
            self._stack = ExitStack()
            self._pool = self._stack.enter_context(single_threaded_pool(self.jobs, self.log_level))
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._stack is not None:
            self._stack.close()
        self._stack, self._pool = None, None

    def map(self, fn: Callable[..., R], *iterables: Iterable[Any]) -> list[R]:
        """``[fn(*args) for args in zip(*iterables)]``, in parallel with ``jobs > 1``.

        :param fn: the task (a module-level function when ``jobs > 1``).
        :param iterables: its arguments, one iterable per parameter.
        :return: the results in input order.
        :raises RuntimeError: with ``jobs > 1`` outside the ``with`` block.
        """
        if self.jobs == 1:
            return [fn(*args) for args in zip(*iterables, strict=True)]
        if self._pool is None:
            raise RuntimeError("Workers with jobs > 1 must be used inside a `with` block")
        return list(self._pool.map(fn, *iterables))

"""Worker processes: spawned (never forked), one thread each, since the workers are the parallelism.

Forking a process that holds torch / OpenMP threads can deadlock the children, and threads beyond one per worker
fight over the cores (measured: a 2-thread job beside another on two cores ran 5-10x slower).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Callable, Iterator

import torch


def single_threaded() -> None:
    """This process computes on one thread (OpenMP and torch)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


def _start_worker(initializer: Callable | None, initargs: tuple) -> None:
    single_threaded()
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def spawn_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()
               ) -> Iterator[multiprocessing.pool.Pool]:
    """A pool of ``workers`` spawned single-threaded processes, each running ``initializer(*initargs)`` first;
    terminated on leaving the block, on any exception (Ctrl-C included)."""
    previous = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the spawned workers from their start
    try:
        pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_start_worker,
                                                         initargs=(initializer, initargs))
    finally:
        if previous is None:
            os.environ.pop("OMP_NUM_THREADS")
        else:
            os.environ["OMP_NUM_THREADS"] = previous
    with pool:
        yield pool

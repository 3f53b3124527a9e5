"""Worker processes: forked from a forkserver (never from the caller), one thread each, since the workers are
the parallelism.

Forking a process that holds torch / OpenMP threads can deadlock the children, and threads beyond one per worker
fight over the cores (measured: a 2-thread job beside another on two cores ran 5-10x slower).  The forkserver is
a clean process that has run nothing: it imports the libraries every worker needs (``PRELOADED``) once, and each
worker forks from it holding them (measured: a pool of two started in 7.7 s spawned, each importing torch,
torchrl and highway-env, and in 0.08 s from a started forkserver).  A worker takes its caller's environment
variables when it starts, not the forkserver's of its own start (``adopt_environment``).
``use_the_forkserver`` makes it multiprocessing's default, for the libraries that start their own processes
(torchrl's collectors).

The pool is ``concurrent.futures.ProcessPoolExecutor``, not ``multiprocessing.Pool``: a Pool whose worker is
killed replaces the worker and loses its task, so ``imap`` waits for it forever (issue 17: an evaluation hung
with nothing said); the executor notices the dead process and fails the pending tasks at once
(``BrokenProcessPool``).  A worker that lives but stops answering (stopped, deadlocked) is noticed when no task
finishes within ``timeout_s``; its pool's processes are then killed.  Either way ``map_in_workers`` reruns the
unfinished tasks in a fresh pool, which gives the same results since every task is seeded, and says so.

The workers ignore SIGINT: Ctrl-C reaches the whole process group, and the main process, which owns the pool,
decides what stops (``stopped``).  They keep SIGTERM's default, which the executor uses to end a broken pool.
A worker whose main process is gone (killed before it could end its pool) exits within MAIN_POLL_S: it would
otherwise wait on its task queue forever, holding its memory (measured: orphans of SIGTERM'd runs, 600 MB each,
were still there 1.5 h later).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import torch
from tqdm import tqdm

RESTARTS = 2  # fresh pools after a worker died or hung, per map_in_workers call
MAIN_POLL_S = 2.0  # [s] how often a worker looks whether its main process is still there
TIMEOUT_S = 120.0  # [s] without any finished task (a worker's start counts), a worker is taken to have hung; a
#                   task takes 2-20 s here, starting a worker 0.1 s (6-10 s when it starts the forkserver)
PRELOADED = ("torch", "tensordict", "torchrl", "gymnasium", "highway_env")  # what the workers import anyway
PROCESS_STATES = {"R": "running", "S": "sleeping", "D": "in an uninterruptible wait", "T": "stopped",
                  "t": "stopped by a debugger", "Z": "a zombie"}  # /proc/<pid>/stat's third field


class _Hung(Exception):
    """No task of a pool finished within its timeout."""


class WorkerLost(RuntimeError):
    """A worker process died (killed, out of memory, a crash in native code) more often than the restarts allow."""


def single_threaded() -> None:
    """This process computes on one thread (OpenMP and torch)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


def worker_context() -> multiprocessing.context.ForkServerContext:
    """The multiprocessing context every worker starts from: the forkserver, importing PRELOADED at its start."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOADED))  # read once, when the forkserver starts
    return context


def use_the_forkserver() -> None:
    """multiprocessing's default start becomes the forkserver (worker_context), unless this process chose one:
    torchrl's collectors start their workers by the default (else spawned), each then importing PRELOADED."""
    worker_context()
    if multiprocessing.get_start_method(allow_none=True) is None:
        multiprocessing.set_start_method("forkserver")


def adopt_environment(environment: dict[str, str]) -> None:
    """This process's environment variables become ``environment``, its caller's: a worker forked from the
    forkserver holds the forkserver's, those of the caller when the forkserver started."""
    if os.environ != environment:
        os.environ.clear()
        os.environ.update(environment)


def has_ended(pid: int) -> bool:
    """Whether process ``pid`` is gone or a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return process_state(pid) == "a zombie"


def exit_with(main: int) -> None:
    """This process ends (exit code 1) once process ``main`` has ended.  Not its parent: that is the forkserver,
    which lives on while any of its children holds its liveness pipe, as every worker does."""
    def watch():
        while not has_ended(main):
            time.sleep(MAIN_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-main").start()


def _start_worker(main: int, environment: dict[str, str], initializer: Callable | None, initargs: tuple) -> None:
    adopt_environment(environment)
    single_threaded()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with(main)
    if initializer is not None:
        initializer(*initargs)


def _processes(pool: ProcessPoolExecutor) -> dict:
    """The pool's worker processes by pid (the executor keeps them in ``_processes``, which it empties once a
    worker died, and has no public accessor)."""
    return dict(getattr(pool, "_processes", None) or {})


def _await_reaping(pool: ProcessPoolExecutor, timeout_s: float = 10.0) -> None:
    """Wait for the executor's own thread to end a broken pool: it joins the processes, and a second reader of a
    forkserver child's exit code meanwhile gets 255 in its place (measured: "exited with code 255" for a worker
    the executor had ended by SIGTERM).  The thread is the executor's private ``_executor_manager_thread``."""
    thread = getattr(pool, "_executor_manager_thread", None)
    if thread is not None:
        thread.join(timeout_s)


def how_it_ended(exitcode: int) -> str:
    """A process's exit code in words: "ended by SIGKILL" (a negative code is the signal), "exited with code 1"."""
    return f"ended by {signal.Signals(-exitcode).name}" if exitcode < 0 else f"exited with code {exitcode}"


def _tasks(count: int, what: str = "") -> str:
    return f"{count} {what}task{'' if count == 1 else 's'}"


def process_state(pid: int) -> str:
    """What a live process is doing, from /proc ("stopped", "sleeping", ...); "" where /proc does not say."""
    try:
        return PROCESS_STATES.get(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0], "")
    except (OSError, IndexError):
        return ""


def _states(processes: dict) -> list[str]:
    """The live worker processes, e.g. "pid 123 stopped"."""
    return [f"pid {pid} {process_state(pid) or 'alive'}" for pid, process in processes.items() if process.is_alive()]


def _exits(processes: dict) -> list[str]:
    """How worker processes ended, e.g. "pid 123 ended by SIGKILL"; the live ones and clean exits are left out."""
    out = []
    for pid, process in processes.items():
        process.join(5)  # reaped: a broken pool ends every worker, and the exit code is set once one is joined
        if process.exitcode:
            out.append(f"pid {pid} {how_it_ended(process.exitcode)}")
    return out


@contextlib.contextmanager
def worker_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()
                ) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` single-threaded processes (from worker_context), each running
    ``initializer(*initargs)`` first; its processes are ended on leaving the block, on any exception (Ctrl-C
    included)."""
    previous = os.environ.get("OMP_NUM_THREADS")
    # the forkserver's, should this pool start it (its libraries are imported there), and each worker's
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        pool = ProcessPoolExecutor(workers, mp_context=worker_context(), initializer=_start_worker,
                                   initargs=(os.getpid(), dict(os.environ), initializer, initargs))
        try:
            yield pool
        finally:
            processes = _processes(pool).values()
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                if process.is_alive():
                    process.terminate()
                process.join(10)
                if process.is_alive():  # stopped or stuck: SIGTERM waits for it, SIGKILL does not
                    process.kill()
                    process.join(10)
    finally:
        if previous is None:
            os.environ.pop("OMP_NUM_THREADS")
        else:
            os.environ["OMP_NUM_THREADS"] = previous


def map_in_workers(fn: Callable, tasks: Iterable, workers: int, initializer: Callable | None = None,
                   initargs: tuple = (), ordered: bool = True, restarts: int = RESTARTS, timeout_s: float = TIMEOUT_S,
                   stopped: Callable[[], bool] = lambda: False) -> Iterator:
    """``fn(task)`` of every task in ``workers`` worker processes: the results in task order (``ordered``) or as
    they finish.  When a worker dies, or no task finishes within ``timeout_s`` (a hung worker), the tasks not
    finished run again in a fresh pool (said on stderr), at most ``restarts`` times; after that, WorkerLost names
    how the workers ended.  Once ``stopped()`` is true (the caller was asked to stop) a broken or hung pool ends
    the results instead of restarting: the workers may have been signalled with the caller's process group."""
    pending = dict(enumerate(tasks))
    ready: dict[int, object] = {}
    next_out = 0
    for attempt in range(restarts + 1):
        with worker_pool(min(workers, len(pending)) or 1, initializer, initargs) as pool:
            futures: dict[Future, int] = {pool.submit(fn, task): i for i, task in pending.items()}
            processes = _processes(pool)  # the executor starts them on demand and forgets them once broken
            try:
                while futures:
                    done, _ = wait(futures, timeout=timeout_s, return_when=FIRST_COMPLETED)
                    processes |= _processes(pool)
                    if not done:
                        raise _Hung
                    for future in done:
                        i = futures.pop(future)
                        ready[i] = future.result()  # BrokenProcessPool when a worker died
                        del pending[i]
                    if ordered:
                        while next_out in ready:
                            yield ready.pop(next_out)
                            next_out += 1
                    else:
                        yield from (ready.pop(i) for i in list(ready))
                return
            except BrokenProcessPool:
                _await_reaping(pool)
                fault = f"a worker process died ({', '.join(_exits(processes)) or 'how, the pool does not say'})"
                advice = "Out of memory? Run with fewer workers, or look for a crash in the tasks"
            except _Hung:
                fault = (f"no task finished within {timeout_s:g} s, so a worker hung "
                         f"({', '.join(_states(processes)) or 'no worker alive'})")
                advice = "If a task can take that long, raise the worker timeout; else look for a deadlock"
                for process in processes.values():
                    process.kill()
                for process in processes.values():  # reaped before the restart or the error: none is left behind
                    process.join(5)
        if stopped():
            return
        if attempt == restarts:
            times = "once" if restarts == 0 else f"{restarts + 1} times"
            raise WorkerLost(f"{fault}, {times}; {_tasks(len(pending))} did not finish. {advice}")
        tqdm.write(f"{fault}; running the {_tasks(len(pending), 'unfinished ')} again in a fresh pool (restart "
                   f"{attempt + 1} of {restarts})", file=sys.stderr)

"""rl_veteranad.common.pools: a worker process that dies or hangs is noticed, its unfinished tasks run again in a
fresh pool (the same results, said on stderr), and one that keeps failing is one error; envs.rollout's episodes
survive it, and a stop request of the main process ends them early with the first episodes' records."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from helpers import FAULT_SIGNAL, FAULT_TARGET, KILL_MARK, SHORT, build_faults_once, merge_tasks, square_or_fault

from envs.rollout import run_episodes
from policies import make_policy
from rl_veteranad.common.cli import StopRequest
from rl_veteranad.common.pools import MAIN_POLL_S, WorkerLost, has_ended, map_in_workers


@pytest.mark.parametrize("ordered", [True, False])
def test_a_killed_workers_tasks_run_again_in_a_fresh_pool(tmp_path, monkeypatch, capsys, ordered):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark"))
    results = list(map_in_workers(square_or_fault, range(8), 2, ordered=ordered))
    assert (results if ordered else sorted(results)) == [i * i for i in range(8)]
    assert (tmp_path / "mark").exists()  # the fault did happen
    # how the workers ended (the killed one, and those the broken executor ends itself, SIGTERM), where the
    # executor's process table held them when it was looked at; it forgets them once broken
    assert re.search(r"a worker process died \(((pid \d+ ended by SIG[A-Z]+(, )?)+|how, the pool does not say)\); "
                     r"running the \d unfinished "
                     r"tasks? again in a fresh pool \(restart 1 of 2\)", capsys.readouterr().err)


def test_a_worker_that_dies_every_time_is_one_error(tmp_path, monkeypatch):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark_always"))
    with pytest.raises(WorkerLost, match=r"a worker process died \(.*\), 3 times; \d tasks? did not finish"):
        list(map_in_workers(square_or_fault, range(8), 2))


# the timeout covers the workers' start (the first pool also starts the forkserver, importing the libraries:
# several seconds here), so it is not set lower
@pytest.mark.slow
def test_a_hung_worker_is_noticed_within_the_timeout_and_its_tasks_run_again(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark"))
    monkeypatch.setenv(FAULT_SIGNAL, "SIGSTOP")  # alive, but it never answers again
    assert list(map_in_workers(square_or_fault, range(8), 2, timeout_s=20)) == [i * i for i in range(8)]
    assert re.search(r"no task finished within 20 s, so a worker hung \((pid \d+ \w+, )*pid \d+ stopped(, pid \d+ "
                     r"\w+)*\); running the \d unfinished tasks? again in a fresh pool \(restart 1 of 2\)",
                     capsys.readouterr().err)


@pytest.mark.slow
def test_a_worker_that_hangs_with_no_restart_left_is_one_error_and_no_process_is_left(tmp_path, monkeypatch):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark"))
    monkeypatch.setenv(FAULT_SIGNAL, "SIGSTOP")
    with pytest.raises(WorkerLost, match=r"no task finished within 20 s, so a worker hung \(.*stopped.*\), once; "
                                         r"\d tasks? did not finish. If a task can take that long, raise the worker "
                                         r"timeout"):
        list(map_in_workers(square_or_fault, range(8), 2, timeout_s=20, restarts=0))
    # the stopped one was killed, not left behind: a leak stays, while on a loaded machine a child can take seconds
    # to be gone (an immediate check failed twice with the suite sharing both cores; alone it never did)
    deadline = time.monotonic() + 30
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert multiprocessing.active_children() == []


@pytest.mark.slow
def test_an_evaluation_whose_worker_is_killed_finishes_with_the_same_records(tmp_path, monkeypatch):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark"))
    tasks = merge_tasks("constant-velocity", 3)
    killed = run_episodes(tasks, SHORT, build_faults_once, workers=2)
    assert (tmp_path / "mark").exists()
    plain = run_episodes(tasks, SHORT, make_policy, workers=1)
    drop_latency = lambda r: dataclasses.replace(r, planning_latency_ms=0.0)  # noqa: E731
    assert [drop_latency(r) for r in killed] == [drop_latency(r) for r in plain]


@pytest.mark.slow
def test_a_sigterm_to_the_main_process_ends_the_episodes_with_the_first_ones(tmp_path, monkeypatch):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark"))
    monkeypatch.setenv(FAULT_SIGNAL, "SIGTERM")
    monkeypatch.setenv(FAULT_TARGET, str(os.getpid()))  # a worker signals the main process at its first plan
    tasks = merge_tasks("constant-velocity", 6)
    with StopRequest() as stop:
        stopped = run_episodes(tasks, SHORT, build_faults_once, workers=2, stopped=lambda: stop.requested)
    assert stop.requested and stop.signum == signal.SIGTERM
    assert 1 <= len(stopped) < len(tasks)
    plain = run_episodes(tasks[:len(stopped)], SHORT, make_policy, workers=1)
    drop_latency = lambda r: dataclasses.replace(r, planning_latency_ms=0.0)  # noqa: E731
    assert [drop_latency(r) for r in stopped] == [drop_latency(r) for r in plain]  # the first tasks', whole


def test_the_workers_of_a_killed_main_process_exit_instead_of_waiting_forever():
    main = subprocess.Popen([sys.executable, "-c", (
        "import os, time\n"
        "from rl_veteranad.common.pools import worker_pool\n"
        "with worker_pool(1) as pool:\n"
        "    print(pool.submit(os.getpid).result(), flush=True)\n"
        "    time.sleep(600)\n")], stdout=subprocess.PIPE, text=True)
    worker = int(main.stdout.readline())
    main.kill()  # SIGKILL: no chance to end its pool
    main.wait()
    deadline = time.monotonic() + 10 * MAIN_POLL_S
    while not has_ended(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert has_ended(worker)  # gone (or gone and not yet reaped by init)

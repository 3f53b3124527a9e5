"""rl_veteranad.common.pools: a worker process that dies is noticed, its unfinished tasks run again in a fresh pool
(the same results, said on stderr), and one that keeps dying is one error; envs.rollout's episodes survive it."""

from __future__ import annotations

import dataclasses
import re

import pytest
from helpers import KILL_MARK, SHORT, build_dies_once, merge_tasks, square_or_die

from envs.rollout import run_episodes
from policies import make_policy
from rl_veteranad.common.pools import WorkerLost, map_in_workers


@pytest.mark.parametrize("ordered", [True, False])
def test_a_killed_workers_tasks_run_again_in_a_fresh_pool(tmp_path, monkeypatch, capsys, ordered):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark"))
    results = list(map_in_workers(square_or_die, range(8), 2, ordered=ordered))
    assert (results if ordered else sorted(results)) == [i * i for i in range(8)]
    assert (tmp_path / "mark").exists()  # the fault did happen
    # how the workers ended (the killed one, and those the broken executor ends itself, SIGTERM), where the
    # executor's process table held them when it was looked at; it forgets them once broken
    assert re.search(r"a worker process died \(((pid \d+ ended by SIG[A-Z]+(, )?)+|how, the pool does not say)\); "
                     r"running the \d unfinished "
                     r"tasks again in a fresh pool \(restart 1 of 2\)", capsys.readouterr().err)


def test_a_worker_that_dies_every_time_is_one_error(tmp_path, monkeypatch):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark_always"))
    with pytest.raises(WorkerLost, match=r"a worker process died 3 times \(.*\); \d tasks did not finish"):
        list(map_in_workers(square_or_die, range(8), 2))


@pytest.mark.slow
def test_an_evaluation_whose_worker_is_killed_finishes_with_the_same_records(tmp_path, monkeypatch):
    monkeypatch.setenv(KILL_MARK, str(tmp_path / "mark"))
    tasks = merge_tasks("constant-velocity", 3)
    killed = run_episodes(tasks, SHORT, build_dies_once, workers=2)
    assert (tmp_path / "mark").exists()
    plain = run_episodes(tasks, SHORT, make_policy, workers=1)
    drop_latency = lambda r: dataclasses.replace(r, planning_latency_ms=0.0)  # noqa: E731
    assert [drop_latency(r) for r in killed] == [drop_latency(r) for r in plain]

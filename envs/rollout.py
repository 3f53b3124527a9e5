"""Closed-loop episodes: a policy drives one (scenario, seed), summarized as an ``envs.metrics.EpisodeRecord``.

The benchmark (``veteranad evaluate``), its videos and PPO's val evaluation all drive episodes here.  Which object a
policy spec names is the caller's business: the runner takes a ``build_policy(spec)`` factory, so this layer
knows nothing of the networks or the policies above it.  A policy that raises, or returns a plan the env rejects
(``InvalidPlanError``), fails that episode only: the failure is recorded and the caller goes on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator

import gymnasium as gym
from tqdm import tqdm

from envs.driving_env import InvalidPlanError
from envs.metrics import EpisodeRecord, episode_record
from envs.scenarios import env_id, scenario_seeds
from rl_veteranad.common.pools import TIMEOUT_S, map_in_workers


class PolicyError(Exception):
    """The policy under evaluation raised: its episode fails, the benchmark goes on."""


def call_policy(method: Callable, *args):
    """Call a policy method, turning any exception into a PolicyError so it is told apart from an env bug."""
    try:
        return method(*args)
    except Exception as error:
        raise PolicyError(f"{method.__qualname__} raised {type(error).__name__}: {error}") from error


@dataclasses.dataclass(frozen=True)
class EpisodeTask:
    policy: str  # policy spec, resolved by the runner's build_policy
    scenario: str
    seed: int


def episode_tasks(policies: list[str], env_configs: dict[str, dict], episodes: int, split: str) -> list[EpisodeTask]:
    """Every (policy, scenario, seed) of the first ``episodes`` seeds of ``split``, policy-major."""
    return [
        EpisodeTask(policy, scenario, seed)
        for policy in policies
        for scenario, config in env_configs.items()
        for seed in scenario_seeds(config, split, episodes)
    ]


class ScenarioEnvs(dict):
    """scenario -> its env with the same config overrides, made on first use: making one costs more than an episode.

    What a process that drives many episodes keeps (the benchmark's runner, a collection worker).
    """

    def __init__(self, overrides: dict):
        super().__init__()
        self.overrides = overrides

    def __missing__(self, scenario: str) -> gym.Env:
        env = self[scenario] = gym.make(env_id(scenario), config=self.overrides)
        return env

    def close(self) -> None:
        for env in self.values():
            env.close()
        self.clear()


class EpisodeRunner:
    """Runs episodes, keeping one env per scenario and one policy per spec: building them costs more than an episode."""

    def __init__(self, env_overrides: dict, build_policy: Callable[[str], object]):
        self.build_policy = build_policy
        self.envs = ScenarioEnvs(env_overrides)
        self.policies: dict[str, object] = {}

    def env(self, scenario: str) -> gym.Env:
        return self.envs[scenario]

    def policy(self, spec: str):
        if spec not in self.policies:
            self.policies[spec] = self.build_policy(spec)
        return self.policies[spec]

    def run(self, task: EpisodeTask) -> EpisodeRecord:
        env, policy = self.env(task.scenario), self.policy(task.policy)
        observation, _ = env.reset(seed=task.seed)
        step_infos, latencies_s = [], []
        truncated, failure = False, None
        try:
            call_policy(policy.reset, env.unwrapped)
            done = False
            while not done:
                start = time.perf_counter()
                plan = call_policy(policy.act, observation, env.unwrapped)
                latencies_s.append(time.perf_counter() - start)
                # an invalid plan is rejected before the simulator moves, so the env is left as it was
                observation, _, terminated, truncated, info = env.step(plan)
                step_infos.append(info)
                done = terminated or truncated
        except (PolicyError, InvalidPlanError) as error:
            failure = f"step {len(step_infos)}: {error}"
        timed_out = bool(truncated and not step_infos[-1]["route_completed"])
        return episode_record(task.policy, task.scenario, task.seed, step_infos, env.unwrapped.time, timed_out,
                              latencies_s, failure)

    def close(self) -> None:
        self.envs.close()


_worker_runner: EpisodeRunner | None = None  # one per worker process, so its env and policy caches live there


def _start_worker(env_overrides: dict, build_policy: Callable[[str], object]) -> None:
    global _worker_runner
    _worker_runner = EpisodeRunner(env_overrides, build_policy)


def _run_in_worker(task: EpisodeTask) -> EpisodeRecord:
    return _worker_runner.run(task)


def _run_in_process(tasks: list[EpisodeTask], env_overrides: dict, build_policy: Callable[[str], object]
                    ) -> Iterator[EpisodeRecord]:
    runner = EpisodeRunner(env_overrides, build_policy)
    try:
        yield from (runner.run(task) for task in tasks)
    finally:
        runner.close()


def run_episodes(tasks: list[EpisodeTask], env_overrides: dict, build_policy: Callable[[str], object],
                 workers: int, timeout_s: float = TIMEOUT_S, stopped: Callable[[], bool] = lambda: False
                 ) -> list[EpisodeRecord]:
    """One record per task, in task order; ``workers == 1`` runs in this process.  ``build_policy`` must be a
    module-level function when ``workers > 1`` (it is sent to the worker processes).  ``timeout_s``: without a
    finished episode for that long, a worker is taken to have hung (``common.pools.map_in_workers``).  Once
    ``stopped()`` is true, the records so far are returned: the first tasks' (a Ctrl-C / SIGTERM)."""
    if workers == 1:
        results = _run_in_process(tasks, env_overrides, build_policy)
    else:
        results = map_in_workers(_run_in_worker, tasks, workers, _start_worker, (env_overrides, build_policy),
                                 timeout_s=timeout_s, stopped=stopped)
    records = []
    # closing: a stop ends the pool here, not whenever the generator is collected
    with contextlib.closing(results), tqdm(total=len(tasks), desc="episodes", unit="episode") as bar:
        for record in results:
            records.append(record)
            bar.update()
            if stopped():
                break
    return records

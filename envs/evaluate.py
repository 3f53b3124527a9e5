"""python -m envs.evaluate: closed-loop benchmark of driving policies on the veteranad/* scenarios.

    python -m envs.evaluate --policy idm --policy pdm-closed --episodes 20 duration=30
    python -m envs.evaluate --checkpoint runs/pretrain/best.pt --policy pdm-closed --episodes 20

A policy spec is a built-in policy name or ``checkpoint:<path>`` (what ``--checkpoint PATH`` adds): a
"pretrain" or "ppo" checkpoint driven deterministically (policies.checkpoint_policy), shown in the table by
its path.  Each checkpoint is loaded once in the main process and checked against every scenario's camera
rig before any episode runs.

Every (policy, scenario, seed) of the seed split (``test`` by default) is one
episode, run in a pool of worker processes.  Each episode is summarized into an
``envs.metrics.EpisodeRecord``; the records are aggregated per scenario and
overall into RC, DS, SR, collision and comfort rates, per-step PDMS and planning
latency (the definitions are in ``envs.metrics``).  Results go to
``<out>/<name>/``: ``metrics.json`` (records, aggregates, resolved config, git
revision, command line), ``report.md`` (the comparison table) and
``episodes.csv``; the table is also printed.

A policy that raises, or returns a plan the env rejects (``InvalidPlanError``),
fails that episode only: the failure is recorded and the benchmark goes on.

``--mode open-loop`` is the navtest analogue instead (``run_open_loop``): PDM-Closed's drives of the first
``--open-loop-episodes`` seeds per scenario are stored once as demonstration frames (``--open-loop-data``),
every policy plans once per frame and each plan is scored non-reactively (``envs.open_loop``): NC, DAC, TTC,
C, EP, PDMS (the paper's Table 1) and L2 at 1-4 s to the logged future (Table 2).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import multiprocessing
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import torch
from tqdm import tqdm

import envs  # noqa: F401  (registers the veteranad/* scenarios)
from envs.config import ConfigError, load_yaml, merge, parse_overrides
from envs.driving_env import InvalidPlanError
from envs.metrics import ClosedLoopMetricsConfig, EpisodeRecord, episode_record, summarize
from envs.scenarios import SCENARIOS, env_id, scenario_seeds
from policies import BUILTIN_POLICIES, make_policy

REPO_ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ policies
CHECKPOINT_PREFIX = "checkpoint:"


def build_policy(spec: str):
    """The policy a spec names; the only place specs become policies, in the main process and in the workers.

    A spec is the name of a built-in policy, or ``checkpoint:<path>`` for a pretrain / ppo checkpoint
    (a missing, corrupt or wrong file raises rl_veteranad.checkpoint.CheckpointError, a ValueError).
    """
    if spec.startswith(CHECKPOINT_PREFIX):
        from policies.checkpoint_policy import CheckpointPolicy  # torch model code: only when a checkpoint is asked

        path = spec[len(CHECKPOINT_PREFIX):]
        if not path:
            raise ValueError(f"policy spec '{spec}' names no checkpoint; write checkpoint:<path of a .pt file>")
        return CheckpointPolicy(path)
    return make_policy(spec)


def policy_label(spec: str) -> str:
    """How a spec is shown in the table and records: a checkpoint by its path, a built-in policy by its name."""
    return spec[len(CHECKPOINT_PREFIX):] if spec.startswith(CHECKPOINT_PREFIX) else spec


def check_policies_fit(policies: dict[str, object], observation_spaces: dict, env_configs: dict[str, dict]) -> None:
    """Refuse, before any episode, a policy that says it cannot read a scenario's observation (a camera rig)."""
    for policy in policies.values():
        check = getattr(policy, "check_observation_space", None)
        if check is None:
            continue
        for scenario, space in observation_spaces.items():
            check(space, env_configs[scenario], where=f"scenario '{scenario}'")


class PolicyError(Exception):
    """The policy under evaluation raised: its episode fails, the benchmark goes on."""


def call_policy(method: Callable, *args):
    """Call a policy method, turning any exception into a PolicyError so it is told apart from an env bug."""
    try:
        return method(*args)
    except Exception as error:
        raise PolicyError(f"{method.__qualname__} raised {type(error).__name__}: {error}") from error


# ------------------------------------------------------------------ episodes
@dataclasses.dataclass(frozen=True)
class EpisodeTask:
    policy: str  # policy spec, see build_policy
    scenario: str
    seed: int


class EpisodeRunner:
    """Runs episodes, keeping one env per scenario and one policy per spec: building them costs more than an episode."""

    def __init__(self, env_overrides: dict):
        self.env_overrides = env_overrides
        self.envs: dict[str, gym.Env] = {}
        self.policies: dict[str, object] = {}

    def run(self, task: EpisodeTask) -> EpisodeRecord:
        if task.scenario not in self.envs:
            self.envs[task.scenario] = gym.make(env_id(task.scenario), config=self.env_overrides)
        if task.policy not in self.policies:
            self.policies[task.policy] = build_policy(task.policy)
        env, policy = self.envs[task.scenario], self.policies[task.policy]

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


_worker_runner: EpisodeRunner | None = None  # one per worker process, so its env and policy caches live there


def _start_worker(env_overrides: dict) -> None:
    # one thread per worker: the workers are the parallelism, and more threads would fight over the cores
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    global _worker_runner
    _worker_runner = EpisodeRunner(env_overrides)


def _run_in_worker(task: EpisodeTask) -> EpisodeRecord:
    return _worker_runner.run(task)


def run_episodes(tasks: list[EpisodeTask], env_overrides: dict, workers: int) -> list[EpisodeRecord]:
    """One record per task, in task order; ``workers == 1`` runs in this process."""
    with contextlib.ExitStack() as stack:
        if workers == 1:
            records = map(EpisodeRunner(env_overrides).run, tasks)
        else:
            # spawn, not fork: forking a process that may hold torch/OpenMP threads can deadlock the children
            pool = multiprocessing.get_context("spawn").Pool(
                min(workers, len(tasks)), initializer=_start_worker, initargs=(env_overrides,)
            )
            stack.enter_context(pool)
            records = pool.imap(_run_in_worker, tasks)
        return list(tqdm(records, total=len(tasks), desc="episodes", unit="episode"))


# --------------------------------------------------------------------- setup
def resolve_env_configs(scenarios: list[str], env_overrides: dict,
                        observation_spaces: dict | None = None) -> dict[str, dict]:
    """Each scenario's full env config with the overrides; a bad override fails here, before any episode runs.

    ``observation_spaces``, if given, is filled with each scenario's observation space.
    """
    configs = {}
    for scenario in scenarios:
        try:
            env = gym.make(env_id(scenario), config=env_overrides)
        except ConfigError as error:
            raise ConfigError(
                f"env override for scenario '{scenario}': {error} "
                "(overrides apply to every scenario; pass --scenarios to leave out those without the key)"
            ) from error
        configs[scenario] = env.unwrapped.config
        if observation_spaces is not None:
            observation_spaces[scenario] = env.observation_space
        env.close()
    return configs


def episode_tasks(policies: list[str], env_configs: dict[str, dict], episodes: int, split: str) -> list[EpisodeTask]:
    return [
        EpisodeTask(policy, scenario, seed)
        for policy in policies
        for scenario, config in env_configs.items()
        for seed in scenario_seeds(config, split, episodes)
    ]


def git_revision() -> str:
    try:
        result = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return result.stdout.strip()


# -------------------------------------------------------------------- report
REPORT_COLUMNS = (  # header, aggregate key, format
    ("RC", "rc", "{:.3f}"),
    ("DS", "ds", "{:.3f}"),
    ("SR", "sr", "{:.3f}"),
    ("at-fault %", "at_fault_collision_rate", "{:.1%}"),
    ("off-road %", "off_road_rate", "{:.1%}"),
    ("coll/km", "collisions_per_km", "{:.2f}"),
    ("speed", "mean_speed", "{:.1f}"),
    ("comfort viol.", "comfort_violations_per_episode", "{:.2f}"),
    ("PDMS", "pdms", "{:.3f}"),
    ("NC", "nc", "{:.3f}"),
    ("DAC", "dac", "{:.3f}"),
    ("EP", "ep", "{:.3f}"),
    ("TTC", "ttc", "{:.3f}"),
    ("C", "comfort", "{:.3f}"),
    ("latency ms", "planning_latency_ms", "{:.2f}"),
    ("episodes", "episodes", "{}"),
)


def markdown_table(summary: dict) -> str:
    """Rows policy x scenario, then each policy's overall row."""
    lines = [
        "| policy | scenario | " + " | ".join(header for header, _, _ in REPORT_COLUMNS) + " |",
        "|---|---|" + "---:|" * len(REPORT_COLUMNS),
    ]
    for policy, rows in summary.items():
        for scenario, metrics in rows.items():
            cells = ["n/a" if metrics[key] is None else fmt.format(metrics[key]) for _, key, fmt in REPORT_COLUMNS]
            name = f"**{scenario}**" if scenario == "overall" else scenario
            lines.append(f"| {policy} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def failures_section(records: list[EpisodeRecord]) -> str:
    failed = [r for r in records if r.failure is not None]
    if not failed:
        return ""
    items = "\n".join(f"- {r.policy} / {r.scenario} / seed {r.seed}: {r.failure}" for r in failed)
    return f"\n\nFailed episodes ({len(failed)}; DS 0, SR 0):\n\n{items}"


def episodes_csv(records: list[EpisodeRecord]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=[field.name for field in dataclasses.fields(EpisodeRecord)])
    writer.writeheader()
    writer.writerows(dataclasses.asdict(record) for record in records)
    return buffer.getvalue()


def write_atomic(path: Path, text: str) -> None:
    """Write to a temporary file, then rename: an interrupted run leaves the old file or the new one, never half."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


# ---------------------------------------------------------------------- main
def run_name(labels: list[str]) -> str:
    """The default run directory name: the labels joined by '-vs-', safe as one directory name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", "-vs-".join(labels)).strip("._") or "run"


def build_parser(defaults: dict) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m envs.evaluate",
        description="Closed-loop benchmark: RC, DS, SR, collisions, comfort, per-step PDMS and latency "
                    "of driving policies on held-out seeds.",
        epilog="Put key=value overrides after a single-valued flag or before --scenarios, "
               "since --scenarios takes every word that follows it.",
    )
    parser.add_argument("--policy", action="append", dest="policies", metavar="NAME",
                        help=f"policy to evaluate, one of {sorted(BUILTIN_POLICIES)} or checkpoint:PATH; "
                             "repeat to compare several")
    parser.add_argument("--checkpoint", action="append", dest="policies", metavar="PATH",
                        type=lambda path: CHECKPOINT_PREFIX + path,
                        help="a pretrain or ppo checkpoint to evaluate (deterministic: argmax mode, mean "
                             "refinement), shown by its path; repeatable, and usable with --policy; needs the "
                             "camera rig the model was trained on (the env default)")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=defaults["scenarios"],
                        help="scenarios to drive (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=defaults["episodes"],
                        help="episodes per scenario, the first seeds of the split (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=defaults["workers"],
                        help="worker processes; 1 runs in-process (default: %(default)s)")
    parser.add_argument("--split", default=defaults["split"], help="seed split (default: %(default)s)")
    parser.add_argument("--out", default=defaults["out"], help="parent of the run directory (default: %(default)s)")
    parser.add_argument("--name", help="run directory name (default: the policy names or checkpoint paths "
                                       "joined by '-vs-', '/' as '_')")
    parser.add_argument("--video", type=int, default=0, metavar="N",
                        help="also film the first N episodes of each policy and scenario (N <= --episodes) as "
                             "GIFs in <run>/videos/, after the benchmark, in this process (envs.video)")
    parser.add_argument("--plots", action="store_true",
                        help="also draw the comparison and sub-score bar charts into <run>/plots/ (envs.plots)")
    parser.add_argument("--mode", choices=("closed-loop", "open-loop"), default=defaults["mode"],
                        help="closed-loop: drive the episodes; open-loop: score one plan per stored frame of "
                             "PDM-Closed's drives on the split's seeds, non-reactively (NAVSIM's way): NC, DAC, "
                             "TTC, C, EP, PDMS and L2 at 1-4 s (default: %(default)s)")
    parser.add_argument("--open-loop-data", default=defaults["open_loop"]["data"], metavar="DIR",
                        help="open-loop mode: where the stored frames are (made there once if missing; "
                             "default: %(default)s)")
    parser.add_argument("--open-loop-episodes", type=int, default=defaults["open_loop"]["episodes"], metavar="N",
                        help="open-loop mode: stored expert episodes per scenario, the first seeds of the split "
                             "(default: %(default)s)")
    parser.add_argument("overrides", nargs="*", metavar="key.sub=value",
                        help=f"env-config overrides for every scenario, on top of configs/eval.yaml's env section "
                             f"{defaults['env']} (e.g. duration=10 reward.form=progress)")
    return parser


def run_open_loop(args: argparse.Namespace, defaults: dict, parser: argparse.ArgumentParser,
                  labels: dict[str, str], name: str, command: list[str]) -> None:
    """--mode open-loop, the navtest analogue: every policy plans once per stored frame, each plan is scored
    non-reactively (``envs.open_loop``, EP against PDM-Closed's plan at the frame); results per scenario and
    overall go to ``<out>/<name>/``: ``metrics.json``, ``report.md``, ``frames.csv`` (one row per policy and frame).
    """
    # rl_veteranad.data imports this module, so the open-loop benchmark is imported only when it runs
    from rl_veteranad.open_loop_metrics import (check_open_loop_policy, frame_plans, open_loop_benchmark,
                                                open_loop_csv, open_loop_markdown, open_loop_summary,
                                                open_loop_test_set)

    if args.video or args.plots:
        parser.error("--video and --plots show closed-loop episodes; leave them out with --mode open-loop")
    if args.open_loop_episodes < 1:
        parser.error("--open-loop-episodes must be at least 1")
    try:
        for spec in args.policies:  # before any frame is made
            check_open_loop_policy(spec)
        policies = {spec: build_policy(spec) for spec in args.policies}
        env_overrides = merge(defaults["env"], parse_overrides(args.overrides), strict=False)
        observation_spaces: dict = {}
        env_configs = resolve_env_configs(args.scenarios, env_overrides, observation_spaces)
        check_policies_fit(policies, observation_spaces, env_configs)
        frames, set_configs, dataset = open_loop_test_set(args.open_loop_data, env_overrides, args.scenarios,
                                                          args.open_loop_episodes, args.split, args.workers)
    except ValueError as error:  # ConfigError, DatasetError, CheckpointError, rig mismatch, live-env policy, ...
        parser.error(str(error))
    plans = {labels[spec]: frame_plans(spec, policy, frames) for spec, policy in policies.items()}
    reports = open_loop_benchmark(plans, frames, set_configs)
    summaries = {label: open_loop_summary(report) for label, report in reports.items()}
    report = open_loop_markdown(summaries)
    run_dir = Path(args.out) / name
    run_dir.mkdir(parents=True, exist_ok=True)
    results = {
        "command": command,
        "git_revision": git_revision(),
        "mode": "open-loop",
        "config": {
            "eval": {key: value for key, value in vars(args).items() if key != "overrides"} | {"name": name},
            "env_overrides": env_overrides,
            "open_loop_set": {"data": str(args.open_loop_data), "episodes": args.open_loop_episodes,
                              "frames": len(frames), "env_config_hash": dataset.env_config_hash,
                              "expert": dataset.manifest["expert"], "env": dataset.manifest["env_configs"]},
        },
        "aggregates": summaries,
    }
    write_atomic(run_dir / "metrics.json", json.dumps(results, indent=2))
    write_atomic(run_dir / "frames.csv", open_loop_csv(reports, frames))
    write_atomic(run_dir / "report.md", f"# Open-loop evaluation: {name}\n\n"
                                        f"`{' '.join(command)}` at git revision {results['git_revision']}, "
                                        f"{len(frames)} frames of {args.open_loop_data}\n\n{report}\n")
    print(report)
    print(f"\nwrote {run_dir}/metrics.json, report.md, frames.csv")


def main(argv: list[str] | None = None) -> None:
    defaults = load_yaml("eval.yaml")
    parser = build_parser(defaults)
    args = parser.parse_intermixed_args(argv)  # intermixed: overrides may sit between flags
    if not args.policies:
        parser.error("give at least one --policy NAME or --checkpoint PATH")
    if args.episodes < 1 or args.workers < 1:
        parser.error("--episodes and --workers must be at least 1")
    if not 0 <= args.video <= args.episodes:
        parser.error(f"--video {args.video}: films some of the benchmarked episodes, so it must lie in "
                     f"[0, --episodes={args.episodes}]")
    if len(set(args.policies)) != len(args.policies):
        parser.error(f"a policy is given twice: {[policy_label(p) for p in args.policies]}")
    labels = {spec: policy_label(spec) for spec in args.policies}
    name = args.name or run_name(list(labels.values()))
    command = [sys.executable, "-m", "envs.evaluate", *(sys.argv[1:] if argv is None else argv)]
    if args.mode == "open-loop":
        return run_open_loop(args, defaults, parser, labels, name, command)

    # everything that can be wrong with the input is checked before the first episode
    try:
        policies = {spec: build_policy(spec) for spec in args.policies}  # a checkpoint is loaded (validated) here
        env_overrides = merge(defaults["env"], parse_overrides(args.overrides), strict=False)
        observation_spaces: dict = {}
        env_configs = resolve_env_configs(args.scenarios, env_overrides, observation_spaces)
        check_policies_fit(policies, observation_spaces, env_configs)
        tasks = episode_tasks(args.policies, env_configs, args.episodes, args.split)
    except ValueError as error:  # ConfigError, CheckpointError, rig mismatch, unknown policy or split, ...
        parser.error(str(error))
    del policies  # the workers build their own

    records = [dataclasses.replace(r, policy=labels[r.policy]) for r in run_episodes(tasks, env_overrides,
                                                                                      args.workers)]

    metrics_config = ClosedLoopMetricsConfig()
    summary = summarize(records, metrics_config)
    report = markdown_table(summary) + failures_section(records)
    run_dir = Path(args.out) / name
    run_dir.mkdir(parents=True, exist_ok=True)
    results = {
        "command": command,
        "git_revision": git_revision(),
        "config": {
            "eval": {key: value for key, value in vars(args).items() if key != "overrides"} | {"name": name},
            "env_overrides": env_overrides,
            "env": env_configs,
            "metrics": dataclasses.asdict(metrics_config),
        },
        "aggregates": summary,
        "failures": [dataclasses.asdict(r) for r in records if r.failure is not None],
        "episodes": [dataclasses.asdict(r) for r in records],
    }
    write_atomic(run_dir / "metrics.json", json.dumps(results, indent=2))
    write_atomic(run_dir / "episodes.csv", episodes_csv(records))
    write_atomic(run_dir / "report.md", f"# Closed-loop evaluation: {name}\n\n"
                                        f"`{' '.join(command)}` at git revision {results['git_revision']}\n\n"
                                        f"{report}\n")
    print(report)
    print(f"\nwrote {run_dir}/metrics.json, report.md, episodes.csv")
    if args.plots:
        from envs.plots import write_plots  # matplotlib only when pictures are asked for

        print("wrote " + ", ".join(str(path) for path in write_plots(summary, run_dir)))
    if args.video:
        from envs.video import write_videos

        videos = write_videos(episode_tasks(args.policies, env_configs, args.video, args.split), env_overrides,
                              env_configs, run_dir / "videos")
        print(f"wrote {len(videos)} videos to {run_dir / 'videos'}")


if __name__ == "__main__":
    main()

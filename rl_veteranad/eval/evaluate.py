"""python -m rl_veteranad.eval.evaluate: closed-loop benchmark of driving policies on the veteranad/* scenarios.

    python -m rl_veteranad.eval.evaluate --policy idm --policy pdm-closed --episodes 20 duration=30
    python -m rl_veteranad.eval.evaluate --checkpoint runs/pretrain/best.pt --policy pdm-closed --episodes 20

A policy spec is a built-in policy name or ``checkpoint:<path>`` (what ``--checkpoint PATH`` adds): a
"pretrain" or "ppo" checkpoint driven deterministically (policies.checkpoint_policy), shown in the table by
its path.  ``oracle-mode:<path>``, ``oracle-choice:<path>`` and ``oracle-refine[@DX,DY,DHEADING]:<path>``
(policies.oracles, closed loop only) drive that checkpoint's mode nearest the privileged PDM-Closed plan:
unrefined, with the checkpoint's own refinement, or moved toward the expert plan within the bounds (default: the
checkpoint's actor delta_max); ``oracle-driven-refine[@DX,DY,DHEADING]:<path>`` moves the checkpoint's own argmax
mode so.  They are shown by their whole spec: upper bounds that split a checkpoint's failure between scorer,
refinement and generator.  Each checkpoint is loaded once in the main process
and checked against every scenario's camera rig before any episode runs.

Every (policy, scenario, seed) of the seed split (``test`` by default) is one
episode, run in a pool of worker processes.  Each episode is summarized into an
``envs.metrics.EpisodeRecord``; the records are aggregated per scenario and
overall into RC, DS, SR, collision and comfort rates, per-step PDMS and planning
latency (the definitions are in ``envs.metrics``).  Results go to
``<out>/<name>/``: ``metrics.json`` (records, aggregates, resolved config, git
revision, command line), ``report.md`` (the comparison table) and
``episodes.csv``; the table is also printed.  Ctrl-C or SIGTERM stops at the next finished episode and writes
what finished (``metrics.json``'s ``partial``, the report says so), then exits 130 / 143.

A policy that raises, or returns a plan the env rejects (``InvalidPlanError``),
fails that episode only: the failure is recorded and the benchmark goes on.

``--mode open-loop`` is the navtest analogue instead (``run_open_loop``): PDM-Closed's drives of the first
``--open-loop-episodes`` seeds per scenario are stored once as demonstration frames (``--open-loop-data``),
every policy plans once per frame and each plan is scored non-reactively (``envs.open_loop``): NC, DAC, TTC,
C, EP, PDMS (the paper's Table 1) and L2 at 1-4 s to the logged future (Table 2).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import signal
import sys
from pathlib import Path

from envs.metrics import REPORT_COLUMNS, ClosedLoopMetricsConfig, EpisodeRecord, summarize
from envs.rollout import episode_tasks, run_episodes
from envs.scenarios import SCENARIOS, resolve_env_configs
from policies import BUILTIN_POLICIES, CHECKPOINT_PREFIX, make_policy, policy_label
from rl_veteranad.common.cli import StopRequest, exits_on_failed_write, parse_arguments
from rl_veteranad.common.config import load_config, merge, parse_overrides
from rl_veteranad.common.files import git_revision, machine_description, run_name, write_atomic
from rl_veteranad.common.tables import policy_scenario_table
from rl_veteranad.eval.config import EvalConfig
from rl_veteranad.eval.open_loop_metrics import (
    OPEN_LOOP_COLUMNS,
    PERCEPTION_COLUMNS,
    check_open_loop_policy,
    frame_plans,
    open_loop_benchmark,
    open_loop_csv,
    open_loop_summary,
    open_loop_test_set,
    perception_metrics,
)
from rl_veteranad.eval.plots import write_plots
from rl_veteranad.eval.video import write_videos
from rl_veteranad.model.veteranad import VeteranAD


def check_policies_fit(policies: dict[str, object], observation_spaces: dict, env_configs: dict[str, dict]) -> None:
    """Refuse, before any episode, a policy that says it cannot read a scenario's observation (a camera rig)."""
    for policy in policies.values():
        check = getattr(policy, "check_observation_space", None)
        if check is None:
            continue
        for scenario, space in observation_spaces.items():
            check(space, env_configs[scenario], where=f"scenario '{scenario}'")


# -------------------------------------------------------------------- report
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


# ---------------------------------------------------------------------- main
def build_parser(defaults: EvalConfig) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="veteranad evaluate",
        description="Closed-loop benchmark: RC, DS, SR, collisions, comfort, per-step PDMS and latency "
                    "of driving policies on held-out seeds.",
        epilog="A key.sub=value word is an env-config override wherever it sits on the line (after --scenarios "
               "too), unless it is the value of the flag before it (--name a=b).",
    )
    parser.add_argument("--policy", action="append", dest="policies", metavar="NAME",
                        help=f"policy to evaluate, one of {sorted(BUILTIN_POLICIES)}, checkpoint:PATH, "
                             "oracle-mode:PATH, oracle-choice:PATH, oracle-refine[@DX,DY,DHEADING]:PATH or "
                             "oracle-driven-refine[@DX,DY,DHEADING]:PATH; "
                             "repeat to compare several")
    parser.add_argument("--checkpoint", action="append", dest="policies", metavar="PATH",
                        type=lambda path: CHECKPOINT_PREFIX + path,
                        help="a pretrain or ppo checkpoint to evaluate (deterministic: argmax mode, mean "
                             "refinement), shown by its path; repeatable, and usable with --policy; needs the "
                             "camera rig the model was trained on (the env default)")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=defaults.scenarios,
                        help="scenarios to drive (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=defaults.episodes,
                        help="episodes per scenario, the first seeds of the split (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=defaults.workers,
                        help="worker processes; 1 runs in-process (default: %(default)s)")
    parser.add_argument("--worker-timeout", type=float, default=defaults.worker_timeout_s, metavar="S",
                        help="without a finished episode for S seconds a worker is taken to have hung: its pool is "
                             "killed and the unfinished episodes run again, twice at most (default: %(default)s)")
    parser.add_argument("--split", default=defaults.split, help="seed split (default: %(default)s)")
    parser.add_argument("--out", default=defaults.out, help="parent of the run directory (default: %(default)s)")
    parser.add_argument("--name", help="run directory name (default: the policy names or checkpoint paths "
                                       "joined by '-vs-', '/' as '_')")
    parser.add_argument("--video", type=int, default=0, metavar="N",
                        help="also film the first N episodes of each policy and scenario (N <= --episodes) as "
                             "GIFs in <run>/videos/, after the benchmark, with its --workers (rl_veteranad.eval.video)")
    parser.add_argument("--film", action="append", metavar="POLICY",
                        help="with --video: film only this policy, named as the table names it (a built-in name "
                             "or a checkpoint's path); repeatable (default: every policy)")
    parser.add_argument("--plots", action="store_true",
                        help="also draw the comparison and sub-score bar charts into <run>/plots/ (eval/plots.py)")
    parser.add_argument("--mode", choices=("closed-loop", "open-loop"), default=defaults.mode,
                        help="closed-loop: drive the episodes; open-loop: score one plan per stored frame of "
                             "PDM-Closed's drives on the split's seeds, non-reactively (NAVSIM's way): NC, DAC, "
                             "TTC, C, EP, PDMS and L2 at 1-4 s (default: %(default)s)")
    parser.add_argument("--open-loop-data", default=defaults.open_loop.data, metavar="DIR",
                        help="open-loop mode: where the stored frames are (made there once if missing; "
                             "default: %(default)s)")
    parser.add_argument("--open-loop-episodes", type=int, default=defaults.open_loop.episodes, metavar="N",
                        help="open-loop mode: stored expert episodes per scenario, the first seeds of the split "
                             "(default: %(default)s)")
    parser.add_argument("overrides", nargs="*", metavar="key.sub=value",
                        help=f"env-config overrides for every scenario, on top of configs/eval.yaml's env section "
                             f"{defaults.env} (e.g. duration=10 reward.form=progress)")
    return parser


def requested_env_overrides(args: argparse.Namespace, defaults: EvalConfig) -> dict:
    """The env overrides of every scenario: configs/eval.yaml's env section, then the command line's; ConfigError
    for a word that is no key=value."""
    return merge(defaults.env, parse_overrides(args.overrides), strict=False)


def checked_policies_and_envs(args: argparse.Namespace, defaults: EvalConfig) -> tuple[dict, dict, dict[str, dict]]:
    """The policies by spec (a checkpoint is loaded, so validated, here), the env overrides and each scenario's
    resolved env config, every policy checked against every scenario's observation; ValueError on bad input."""
    policies = {spec: make_policy(spec) for spec in args.policies}
    env_overrides = requested_env_overrides(args, defaults)
    observation_spaces: dict = {}
    env_configs = resolve_env_configs(args.scenarios, env_overrides, observation_spaces)
    check_policies_fit(policies, observation_spaces, env_configs)
    return policies, env_overrides, env_configs


def write_run(run_dir: Path, results: dict, report: str, title: str, source: str, rows: tuple[str, str]) -> None:
    """``metrics.json`` (``results``), the per-row CSV (``rows``: file name, text) and ``report.md`` (``title``,
    the command, what it ran on: ``source``, and the table) into ``run_dir``; the table is printed too."""
    run_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(run_dir / "metrics.json", json.dumps(results, indent=2))
    write_atomic(run_dir / rows[0], rows[1])
    write_atomic(run_dir / "report.md", f"# {title}\n\n`{' '.join(results['command'])}` at git revision "
                                        f"{results['git_revision']}{source}\n\n{report}\n")
    print(report)
    print(f"\nwrote {run_dir}/metrics.json, report.md, {rows[0]}")


def run_open_loop(args: argparse.Namespace, defaults: EvalConfig, parser: argparse.ArgumentParser,
                  labels: dict[str, str], name: str, command: list[str]) -> None:
    """--mode open-loop, the navtest analogue: every policy plans once per stored frame, each plan is scored
    non-reactively (``envs.open_loop``, EP against PDM-Closed's plan at the frame); results per scenario and
    overall go to ``<out>/<name>/``: ``metrics.json``, ``report.md``, ``frames.csv`` (one row per policy and frame).
    """
    if args.video or args.plots:
        parser.error("--video and --plots show closed-loop episodes; leave them out with --mode open-loop")
    if args.open_loop_episodes < 1:
        parser.error("--open-loop-episodes must be at least 1")
    try:
        for spec in args.policies:  # before any frame is made
            check_open_loop_policy(spec)
        policies, env_overrides, _ = checked_policies_and_envs(args, defaults)
        frames, set_configs, dataset = open_loop_test_set(args.open_loop_data, env_overrides, args.scenarios,
                                                          args.open_loop_episodes, args.split, args.workers,
                                                          worker_timeout_s=args.worker_timeout)
    except ValueError as error:  # ConfigError, DatasetError, CheckpointError, rig mismatch, live-env policy, ...
        parser.error(str(error))
    plans = {labels[spec]: frame_plans(spec, policy, frames) for spec, policy in policies.items()}
    reports = open_loop_benchmark(plans, frames, set_configs)
    summaries = {label: open_loop_summary(report) for label, report in reports.items()}
    report = policy_scenario_table(summaries, OPEN_LOOP_COLUMNS)
    # what a camera planner perceived on the same frames, against their labels, per distance band
    perception = {labels[spec]: perception_metrics(policy.model, frames) for spec, policy in policies.items()
                  if isinstance(getattr(policy, "model", None), VeteranAD)}
    if perception:
        report += ("\n\nPerception on the same frames (whole grid, then per distance band from the ego):\n\n"
                   + policy_scenario_table(perception, PERCEPTION_COLUMNS, header="band"))
    results = {
        "command": command,
        "git_revision": git_revision(),
        "machine": machine_description(),
        "mode": "open-loop",
        "config": {
            "eval": {key: value for key, value in vars(args).items() if key != "overrides"} | {"name": name},
            "env_overrides": env_overrides,
            "open_loop_set": {"data": str(args.open_loop_data), "episodes": args.open_loop_episodes,
                              "frames": len(frames), "env_config_hash": dataset.env_config_hash,
                              "expert": dataset.manifest["expert"], "env": dataset.manifest["env_configs"]},
        },
        "aggregates": summaries,
        "perception": perception,
    }
    write_run(Path(args.out) / name, results, report, f"Open-loop evaluation: {name}",
              f", {len(frames)} frames of {args.open_loop_data}", ("frames.csv", open_loop_csv(reports, frames)))


@exits_on_failed_write
def main(argv: list[str] | None = None) -> int:
    defaults = load_config(EvalConfig, "eval.yaml")
    parser = build_parser(defaults)
    args = parse_arguments(parser, argv)
    if not args.policies:
        parser.error("give at least one --policy NAME or --checkpoint PATH")
    if args.episodes < 1 or args.workers < 1:
        parser.error("--episodes and --workers must be at least 1")
    if args.worker_timeout < 1:
        parser.error(f"--worker-timeout must be at least 1 s, got {args.worker_timeout:g}")
    if not 0 <= args.video <= args.episodes:
        parser.error(f"--video {args.video}: films some of the benchmarked episodes, so it must lie in "
                     f"[0, --episodes={args.episodes}]")
    if len(set(args.policies)) != len(args.policies):
        parser.error(f"a policy is given twice: {[policy_label(p) for p in args.policies]}")
    labels = {spec: policy_label(spec) for spec in args.policies}
    if args.film and not args.video:
        parser.error("--film chooses which policies --video films; give --video N too")
    unknown_films = sorted(set(args.film or []) - set(labels.values()))
    if unknown_films:
        parser.error(f"--film {unknown_films[0]} is not an evaluated policy; name one of {list(labels.values())}")
    name = args.name or run_name(list(labels.values()))
    command = [sys.executable, "-m", "rl_veteranad.eval.evaluate", *(sys.argv[1:] if argv is None else argv)]
    if args.mode == "open-loop":
        run_open_loop(args, defaults, parser, labels, name, command)
        return 0

    # everything that can be wrong with the input is checked before the first episode
    try:
        policies, env_overrides, env_configs = checked_policies_and_envs(args, defaults)
        tasks = episode_tasks(args.policies, env_configs, args.episodes, args.split)
    except ValueError as error:  # ConfigError, CheckpointError, rig mismatch, unknown policy or split, ...
        parser.error(str(error))
    del policies  # the workers build their own

    with StopRequest(saving="the finished episodes") as stop:
        records = [dataclasses.replace(r, policy=labels[r.policy]) for r in run_episodes(
            tasks, env_overrides, make_policy, args.workers, args.worker_timeout, lambda: stop.requested)]
    if stop.requested and not records:
        print("stopped before any episode had finished: nothing written", file=sys.stderr)
        return stop.exit_code
    partial = None if len(records) == len(tasks) else {
        "episodes": len(records), "of": len(tasks), "stopped_by": signal.Signals(stop.signum).name}

    metrics_config = ClosedLoopMetricsConfig()
    summary = summarize(records, metrics_config)
    report = policy_scenario_table(summary, REPORT_COLUMNS) + failures_section(records)
    results = {
        "command": command,
        "git_revision": git_revision(),
        "machine": machine_description(),
        "config": {
            "eval": {key: value for key, value in vars(args).items() if key != "overrides"} | {"name": name},
            "env_overrides": env_overrides,
            "env": env_configs,
            "metrics": dataclasses.asdict(metrics_config),
        },
        "aggregates": summary,
        "failures": [dataclasses.asdict(r) for r in records if r.failure is not None],
        "episodes": [dataclasses.asdict(r) for r in records],
        "partial": partial,
    }
    run_dir = Path(args.out) / name
    title = f"Closed-loop evaluation: {name}" + ("" if partial is None else (
        f" (PARTIAL: {partial['episodes']} of {partial['of']} episodes, the first ones; stopped by "
        f"{partial['stopped_by']})"))
    write_run(run_dir, results, report, title, "", ("episodes.csv", episodes_csv(records)))
    if partial is not None:
        print(f"{title}; the plots and videos were not made", file=sys.stderr)
        return stop.exit_code
    if args.plots:
        print("wrote " + ", ".join(str(path) for path in write_plots(summary, run_dir)))
    if args.video:
        filmed = [spec for spec in args.policies if not args.film or labels[spec] in args.film]
        videos = write_videos(episode_tasks(filmed, env_configs, args.video, args.split), env_overrides,
                              env_configs, run_dir / "videos", args.workers)
        print(f"wrote {len(videos)} videos to {run_dir / 'videos'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

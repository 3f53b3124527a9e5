"""python -m rl_veteranad.demo (``make demo``, ``make reproduce``, ``make demo QUICK=1``): what RL fine-tuning does.

    python -m rl_veteranad.demo               # about 16 min: the shipped checkpoints, then a fine-tuning of its own
    python -m rl_veteranad.demo --reproduce   # the full chain from nothing at the default budgets (~1.5 h)
    python -m rl_veteranad.demo --quick       # the chain from nothing at a toy budget (~6 min)

The demo (runs/demo/report.md) starts from what the repository ships (README "Shipped checkpoints"):

1. ``python -m rl_veteranad.eval.evaluate --policy pdm-closed --checkpoint <imitation> --checkpoint <fine-tuned>
   --episodes 5 --video 1 --film <imitation> --film <fine-tuned> --plots``: the expert, the imitation model and
   its shipped fine-tuning (``FINE_TUNED``, a run of the demo's recipe at the full budget of its results row) on
   the same test seeds, each checkpoint's first seed filmed;
2. ``python -m rl_veteranad.train.ppo --init <imitation> iterations=8 ...`` (``Demo.ppo``, the chosen recipe at the
   demo's budget, ``Demo.label``): a fine-tuning run of its own from the shipped imitation model, validated on
   val seeds before its first update and every 4 iterations;
3. ``veteranad evaluate --checkpoint runs/demo/ppo/best.pt --episodes 5``: that run on the same test seeds.

The report's first line says whether the demo's own run beat the imitation model on the test seeds, with 95 %
intervals; its second, on val; then the test table,
the same seed driven by imitation and by the fine-tuning side by side (GIFs), the plots and each stage's wall
time.
--reproduce and --quick chain ``veteranad pretrain`` -> ``ppo`` -> ``evaluate`` from nothing.
A stage whose outputs exist is reused: a finished run (its ``metrics.json``) is skipped, an interrupted one
(``last.pt`` only) is resumed with ``--resume``, an evaluation whose ``metrics.json`` exists is kept.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from envs.intervals import OVERALL, Estimate, interval_estimates, probability_of_improvement, records_from_json
from envs.metrics import EpisodeRecord
from rl_veteranad.common.cli import StopRequest, exits_on_failed_write
from rl_veteranad.common.files import run_name, write_atomic
from rl_veteranad.common.tables import pipe_table
from rl_veteranad.train.ppo_val import val_rank

IMITATION = Path("results/issue14_default_pretrain/imitation.pt")
FINE_TUNED = Path("results/issue31_dagger_status/dagger_status_s0/last.pt")
EXPERT = "pdm-closed"


@dataclass
class Demo:
    """The shipped-checkpoint demo; the minutes are the measured wall times on this two-core machine."""

    root: str = "runs/demo"
    evaluate: list[str] = field(default_factory=lambda: ["--episodes", "5", "--workers", "2"])
    # what the report calls the fine-tuning (the shipped one and the demo's own run)
    label: str = "imitation + DAgger"
    # the chosen recipe (docs/training.md "DAgger on the heads with a refinement that reads F_BEV", with the ego
    # status beside the window): the heads fitted on DAgger's aggregate of the policy's own states labelled by
    # PDM-Closed, at half its results row's 16 iterations.  best.pt by val PDMS: the default eval.best_by ranks
    # val's at-fault collisions first, which 12 val episodes cannot tell apart from imitation's.  No val
    # perception: the perception is frozen, so it would measure the same at every val
    ppo: list[str] = field(default_factory=lambda: [
        "iterations=8", "eval.every=4", "eval.best_by=pdms", "eval.perception_episodes=0", "actor.init_sigma=0.1",
        "actor.temperature=0.5", "regularization.kind=none", "optim.train=heads", "collector.envs_per_scenario=2",
        "env.reward.form=progress", "actor.delta_max=[2.0,2.0,0.2]", "actor.refinement_bev=64",
        "actor.refinement_status=16", "optim.critic_warmup_iterations=0", "guidance.coef=1",
        "guidance.final_fraction=1", "guidance.ppo=false", "guidance.refined_mode=driven", "guidance.mode_weight=0",
        "guidance.aggregate_frames=30000", "guidance.fit_steps=250"])
    # measured on a fresh clone of a05b4bb (make demo: 2.2 / 6.9 / 0.6 min, 9.8 in all)
    minutes: dict[str, int] = field(default_factory=lambda: {"shipped": 2, "fine-tuning": 7, "fine-tuned": 1})


@dataclass
class Recipe:
    """A chain from nothing: what each stage is told and its measured wall time on this two-core machine."""

    root: str
    pretrain: list[str]
    ppo: list[str]
    evaluate: list[str]
    minutes: dict[str, int]
    builtin_policies: list[str] = field(default_factory=lambda: ["pdm-closed", "idm", "constant-velocity"])


DEMO = Demo()
RECIPES = {
    "reproduce": Recipe(root="runs/reproduce", pretrain=[], ppo=[], evaluate=["--episodes", "20", "--workers", "2"],
                        minutes={"pretrain": 22, "ppo": 55, "evaluate": 8}),
    "quick": Recipe(
        root="runs/demo_quick",
        pretrain=["data.root=data/demos_quick", "data.train_seeds=2", "data.val_seeds=1", "training.epochs=1"],
        ppo=["iterations=2", "collector.frames_per_batch=256", "optim.critic_warmup_iterations=1",
             "eval.every=2", "eval.episodes=1"],
        evaluate=["--episodes", "2"],
        minutes={"pretrain": 3, "ppo": 2, "evaluate": 1},
    ),
}


def run(stage: str, command: list[str]) -> float:
    """One stage as a subprocess of this interpreter; its wall minutes.  The demo's Ctrl-C / SIGTERM go on to the
    stage, which stops at its safe point; the demo then exits with its code (130 / 143).  A failure ends the demo
    with the way on."""
    print(f"\n=== {stage}: {' '.join(command)}", flush=True)
    start = time.perf_counter()
    child = subprocess.Popen([sys.executable, *command])
    previous = {signum: signal.signal(signum, lambda signum, frame: child.send_signal(signum))
                for signum in StopRequest.SIGNALS}
    try:
        code = child.wait()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    stop = next((s for s in StopRequest.SIGNALS if code in (128 + s, -s)), None)  # -s: it died of the signal
    if stop is not None:
        print(f"demo: the {stage} stage stopped on {signal.Signals(stop).name}; run the demo again to go on: "
              "finished stages are reused, an interrupted one is resumed", file=sys.stderr)
        raise SystemExit(128 + stop)
    if code != 0:
        sys.exit(f"demo: the {stage} stage failed (exit {code}); fix the error above and run the demo "
                 "again: finished stages are reused, an interrupted one is resumed")
    minutes = (time.perf_counter() - start) / 60
    print(f"=== {stage} took {minutes:.1f} min", flush=True)
    return minutes


def training_stage(stage: str, module: str, run_dir: Path, arguments: list[str]) -> float | None:
    """A training command, skipped when its run finished, resumed when it was interrupted; its wall minutes."""
    if (run_dir / "metrics.json").exists():
        print(f"\n=== {stage}: reusing {run_dir} (finished; delete it to redo)")
        return None
    resume = ["--resume"] if (run_dir / "last.pt").exists() else []
    return run(stage, ["-m", module, *resume, *arguments, f"run_dir={run_dir}"])


def evaluation_stage(stage: str, out: Path, arguments: list[str]) -> float | None:
    """A veteranad evaluate run into ``out`` (kept when its metrics.json exists and is not partial, from a stop); its
    wall minutes."""
    if (out / "metrics.json").exists() and json.loads((out / "metrics.json").read_text()).get("partial") is None:
        print(f"\n=== {stage}: reusing {out} (delete it to redo)")
        return None
    return run(stage, ["-m", "rl_veteranad.eval.evaluate", *arguments, "--out", str(out.parent), "--name", out.name])


def announce(title: str, minutes: dict[str, int]) -> None:
    plan = ", ".join(f"{stage} ~{m} min" for stage, m in minutes.items())
    print(f"{title}: about {sum(minutes.values())} min on two CPU cores ({plan}); finished stages are reused",
          flush=True)


# ------------------------------------------------------------------ the report
def aggregates_of(metrics_dir: Path) -> dict[str, dict]:
    """An rl_veteranad.eval.evaluate run's aggregates: {policy: {scenario or "overall": scores}}."""
    return json.loads((metrics_dir / "metrics.json").read_text())["aggregates"]


def episodes_of(metrics_dir: Path, policy: str | None = None) -> list[EpisodeRecord]:
    """An evaluate run's episodes of ``policy`` (None: its only policy)."""
    episodes = json.loads((metrics_dir / "metrics.json").read_text())["episodes"]
    policy = policy or episodes[0]["policy"]
    return records_from_json([episode for episode in episodes if episode["policy"] == policy])


def interval(estimate: Estimate, digits: int) -> str:
    return f"{estimate.point:.{digits}f} [{estimate.low:.{digits}f}, {estimate.high:.{digits}f}]"


def verdict_on_test_seeds(imitation: list[EpisodeRecord], fine_tuned: list[EpisodeRecord], steps: int,
                          label: str) -> str:
    """The report's first line: the demo's fine-tuning (``label``) against imitation on the same test episodes, SR
    and DS with their 95 % intervals over those episodes (one training seed each: envs.intervals) and P(SR
    improvement).  It says "beat" only where both of its intervals lie above imitation's, "worse" only where both
    lie below."""
    own, base = (interval_estimates([records])[OVERALL] for records in (fine_tuned, imitation))
    improvement = probability_of_improvement([fine_tuned], [imitation], "sr")
    above = all(own[key].mean.low > base[key].mean.high for key in ("sr", "ds"))
    below = all(own[key].mean.high < base[key].mean.low for key in ("sr", "ds"))
    verdict = ("beat the imitation model" if above else "did worse than the imitation model" if below else
               "is within the spread of the imitation model")
    return (f"On {len(fine_tuned)} test episodes, {label} at the demo's budget ({steps:,} env steps) {verdict}: SR "
            f"{interval(own['sr'].mean, 2)} against {interval(base['sr'].mean, 2)}, DS {interval(own['ds'].mean, 3)} "
            f"against {interval(base['ds'].mean, 3)} (95 % intervals over the test episodes), P(SR improvement) "
            f"{interval(improvement, 2)}.")


def val_verdict(history: dict, steps: int, best_by: str, label: str) -> str:
    """The report's second line: did the run's fine-tuning (``label``) beat its initial (imitation) policy on val
    closed-loop PDMS and at-fault collisions?  Its fine-tuned candidate is the later val ranked first in the run's
    ``eval.best_by`` order, the one its best.pt holds unless the initial policy ranks above it."""
    initial, *later = history["val"]
    if not later:
        return f"The demo's {label} run has no validation after its first update; nothing to compare."
    best = max(later, key=lambda v: val_rank(v, best_by))
    fine_tuned_kept = val_rank(best, best_by) > val_rank(initial, best_by)
    figures = (f"val closed-loop PDMS {initial['pdms']:.3f} -> {best['pdms']:.3f} (iteration {best['iteration']}), "
               f"at-fault {initial['at_fault_collision_rate']:.0%} -> {best['at_fault_collision_rate']:.0%}")
    if best["pdms"] > initial["pdms"] and best["at_fault_collision_rate"] <= initial["at_fault_collision_rate"]:
        return f"{label} at the demo's budget ({steps:,} env steps) beat the imitation model on val: {figures}."
    return (f"{label} at the demo's budget ({steps:,} env steps) did NOT beat the imitation model on val "
            f"({figures}), so its best.pt is {'a fine-tuned' if fine_tuned_kept else 'the imitation'} policy.")


ROWS = (("PDMS", "pdms", "{:.3f}"), ("DS", "ds", "{:.3f}"), ("SR", "sr", "{:.2f}"),
        ("at-fault", "at_fault_collision_rate", "{:.1%}"), ("off-road", "off_road_rate", "{:.1%}"))


def score_table(rows: dict[str, dict], scenarios: list[str]) -> list[str]:
    """Policy rows (name -> aggregates): overall scores, then PDMS / at-fault per scenario."""
    lines = [[name, *(fmt.format(a["overall"][key]) for _, key, fmt in ROWS),
              *(f"{a[s]['pdms']:.3f} / {a[s]['at_fault_collision_rate']:.0%}" for s in scenarios)]
             for name, a in rows.items()]
    return pipe_table(["policy", *(title for title, _, _ in ROWS), *(f"{s} PDMS / at-fault" for s in scenarios)],
                      lines)


def write_report(root: Path, minutes: dict[str, float | None], label: str) -> Path:
    shipped, own = aggregates_of(root / "shipped"), aggregates_of(root / "fine_tuned")
    history = json.loads((root / "ppo" / "history.json").read_text())
    best_by = yaml.safe_load((root / "ppo" / "config.yaml").read_text())["eval"]["best_by"]
    steps = history["train"][-1]["frames"] if history["train"] else 0
    rows = {"PDM-Closed-style expert (privileged)": shipped[EXPERT], f"imitation (`{IMITATION}`)":
            shipped[str(IMITATION)], f"{label}, shipped (`{FINE_TUNED}`)": shipped[str(FINE_TUNED)],
            f"{label}, this demo ({steps:,} steps, `{root / 'ppo' / 'best.pt'}`)":
            next(iter(own.values()))}
    scenarios = [s for s in shipped[EXPERT] if s != "overall"]
    episodes = shipped[EXPERT]["overall"]["episodes"]
    videos = root / "shipped" / "videos"
    gif_rows = []
    for scenario in scenarios:
        # rl_veteranad.eval.video names a film <policy label>_<scenario>_<seed>.gif, the label made safe as a file name
        imitation = sorted(videos.glob(f"{run_name([str(IMITATION)])}_{scenario}_*.gif"))
        fine_tuned = sorted(videos.glob(f"{run_name([str(FINE_TUNED)])}_{scenario}_*.gif"))
        if imitation and fine_tuned:
            gif_rows.append([scenario, f"![]({imitation[0].relative_to(root)})",
                             f"![]({fine_tuned[0].relative_to(root)})"])
    test = verdict_on_test_seeds(episodes_of(root / "shipped", str(IMITATION)), episodes_of(root / "fine_tuned"), steps,
                                 label)
    lines = [test,
             val_verdict(history, steps, best_by, label), "", "# rl-veteranad demo", "",
             f"## Test seeds ({episodes // len(scenarios)} per scenario, the same for every policy)", "",
             *score_table(rows, scenarios), "",
             f"## The same seed, imitation (left) and {label} (right)", "",
             *(pipe_table(["scenario", "imitation", label], gif_rows, left=3) if gif_rows
               else ["(no videos)"]),
             "", "## Plots", "", "![closed-loop comparison](shipped/plots/comparison.png)", "",
             "![the demo's fine-tuning run](ppo/learning_curve.png)", "",
             "## Wall time per stage", "",
             *pipe_table(["stage", "minutes"], [[stage, "reused" if m is None else f"{m:.1f}"]
                                                for stage, m in minutes.items()]), ""]
    report = root / "report.md"
    write_atomic(report, "\n".join(lines))
    return report


def shipped_demo(demo: Demo) -> Path:
    root = Path(demo.root)
    announce(f"rl-veteranad demo under {root}", demo.minutes)
    for checkpoint in (IMITATION, FINE_TUNED):
        if not checkpoint.is_file():
            sys.exit(f"demo: the shipped checkpoint {checkpoint} is missing; run the demo from the repository root "
                     "of a full checkout (or make reproduce, which trains its own)")
    minutes = {
        "evaluate the shipped checkpoints": evaluation_stage(
            "evaluate the shipped checkpoints", root / "shipped",
            ["--policy", EXPERT, "--checkpoint", str(IMITATION), "--checkpoint", str(FINE_TUNED), *demo.evaluate,
             "--video", "1", "--film", str(IMITATION), "--film", str(FINE_TUNED), "--plots"]),
        "fine-tune the imitation model": training_stage("fine-tune the imitation model", "rl_veteranad.train.ppo",
                                                        root / "ppo", ["--init", str(IMITATION), *demo.ppo]),
        "evaluate the demo's run": evaluation_stage("evaluate the demo's run", root / "fine_tuned",
                                                    ["--checkpoint", str(root / "ppo" / "best.pt"), *demo.evaluate]),
    }
    return write_report(root, minutes, demo.label)


def chain_from_nothing(recipe: Recipe) -> Path:
    root = Path(recipe.root)
    announce(f"rl-veteranad pretrain -> PPO -> evaluate under {root}", recipe.minutes)
    pretrained, fine_tuned = root / "pretrain" / "best.pt", root / "ppo" / "best.pt"
    training_stage("pretrain", "rl_veteranad.train.pretrain", root / "pretrain", recipe.pretrain)
    training_stage("ppo", "rl_veteranad.train.ppo", root / "ppo", ["--init", str(pretrained), *recipe.ppo])
    policies = [arg for name in recipe.builtin_policies for arg in ("--policy", name)]
    evaluation_stage("evaluate", root / "evaluate", [*policies, "--checkpoint", str(pretrained), "--checkpoint",
                                                     str(fine_tuned), *recipe.evaluate, "--plots"])
    return root / "evaluate" / "report.md"


@exits_on_failed_write
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="veteranad demo", description=__doc__.split("\n")[0])
    chain = parser.add_mutually_exclusive_group()
    chain.add_argument("--reproduce", action="store_true", help="the full chain from nothing (default budgets)")
    chain.add_argument("--quick", action="store_true", help="the chain from nothing at a toy budget")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.reproduce or args.quick:
        report = chain_from_nothing(RECIPES["reproduce" if args.reproduce else "quick"])
    else:
        report = shipped_demo(DEMO)
    print(f"\n{report.read_text()}\nreport: {report}; wall time {(time.perf_counter() - start) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""End-to-end PPO throughput: env steps per second of collection, of the update and of the whole iteration, from
a short ``python -m rl_veteranad.train.ppo`` run (its own per-iteration timings), beside the collection rate of the
constant-velocity policy on the same collector (this machine's simulator limit); prints figures, asserts nothing.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/ppo_throughput.py \
        [--init results/issue14_default_pretrain/imitation.pt] [--iterations 3] [key=value ...]
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/ppo_throughput.py --iterations 4 optim.train=heads

The run uses configs/ppo.yaml with the overrides given (e.g. ``optim.minibatch_size=256 collector.workers=2``)
in a temporary run directory; its validation episodes are cut to one 2 s episode per scenario and its val perception set
is off, since they are not part of an iteration's time.  Iteration 1 is the critic warm-up (no actor update) when
``optim.critic_warmup_iterations`` > 0, so the table shows every iteration and the mean of the full ones.
The constant-velocity rate is measured first, with the run's collector settings (workers, frames per batch, the
scenario mix, the env overrides): one warm-up batch, then ``--reference-batches`` timed ones.  An env step is one
0.5 s plan step of one env.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collection_fps import ConstantVelocityPlan, frames_per_second  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402

from rl_veteranad import ppo  # noqa: E402
from rl_veteranad.common.config import load_config  # noqa: E402
from rl_veteranad.train.config import PPOConfig  # noqa: E402

FAST_VALIDATION = ["eval.episodes=1", "eval.workers=1", "eval.env={duration: 2}", "eval.perception_episodes=0"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--init", default="results/issue14_default_pretrain/imitation.pt",
                        help="the checkpoint to fine-tune (default: %(default)s)")
    parser.add_argument("--iterations", type=int, default=3, help="PPO iterations (default: %(default)s)")
    parser.add_argument("--reference-batches", type=int, default=2,
                        help="timed batches of the constant-velocity policy (default: %(default)s)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="configs/ppo.yaml overrides")
    args = parser.parse_args()
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=args.overrides)
    constant_velocity = TensorDictModule(ConstantVelocityPlan(), ["ego_status"], ["action"])
    reference = frames_per_second(cfg, constant_velocity, args.reference_batches)
    print(f"constant-velocity collection, {cfg.collector.workers} workers: {reference:.1f} env steps/s", flush=True)
    with tempfile.TemporaryDirectory() as run_dir:
        code = ppo.main(["--init", args.init, f"run_dir={run_dir}", f"iterations={args.iterations}",
                         f"eval.every={args.iterations}", *FAST_VALIDATION, *args.overrides])
        if code != 0:
            sys.exit(f"the PPO run failed (exit {code})")
        history = json.loads((Path(run_dir) / "history.json").read_text())["train"]
    print(f"\nPPO throughput, {' '.join(args.overrides) or 'configs/ppo.yaml'}; env steps per second:")
    print("| iteration | actor updated | frames | collection | update | iteration | GAE + targets s | update s |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    frames_before = 0
    for row in history:
        frames = row["frames"] - frames_before
        frames_before = row["frames"]
        print(f"| {row['iteration']} | {'no' if row['critic_only'] else 'yes'} | {frames} | "
              f"{row['collect_fps']:.1f} | {frames / row['update_s']:.1f} | {row['fps']:.1f} | "
              f"{row['prepare_s']:.1f} | {row['update_s']:.1f} |")
    full = [row for row in history if not row["critic_only"]]
    if full:
        mean = {key: sum(row[key] for row in full) / len(full) for key in ("collect_fps", "fps")}
        print(f"mean of the {len(full)} full iterations: collection {mean['collect_fps']:.1f}, "
              f"iteration {mean['fps']:.1f} env steps/s; constant-velocity collection {reference:.1f}; "
              f"ratio iteration / constant velocity {mean['fps'] / reference:.2f}, collection / constant velocity "
              f"{mean['collect_fps'] / reference:.2f}")


if __name__ == "__main__":
    main()

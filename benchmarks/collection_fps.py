"""Collection throughput of the PPO collector: the VeteranAD actor beside the constant-velocity policy, 1 and 2
workers, on the same envs (configs/ppo.yaml's scenario mix and env overrides, rl_veteranad.train.ppo_collectors's
collector; prints figures, asserts nothing).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/collection_fps.py [--checkpoint runs/pretrain/best.pt]
        [--frames 512] [--batches 2]

Each row: one warm-up batch (worker start-up and the first resets excluded), then ``--batches`` timed batches
of ``--frames`` frames (sampling exploration, as in training).  A frame is one 0.5 s plan step of one env.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rl_veteranad.common.config import load_config  # noqa: E402
from policies.baselines import PLAN_TIMES  # noqa: E402
from policies.veteranad_actor.critic import make_actor_critic  # noqa: E402
from rl_veteranad.model.planners import model_from_checkpoint  # noqa: E402
from rl_veteranad.train.ppo_collectors import make_collector  # noqa: E402
from rl_veteranad.train.config import PPOConfig  # noqa: E402


class ConstantVelocityPlan(nn.Module):
    """policies.baselines.ConstantVelocityPolicy as a batched torch module: the current speed straight ahead."""

    def __init__(self):
        super().__init__()
        self.register_buffer("times", torch.as_tensor(PLAN_TIMES, dtype=torch.float32))

    def forward(self, ego_status: torch.Tensor) -> torch.Tensor:
        x = ego_status[..., :1] * self.times
        return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)


def frames_per_second(cfg: PPOConfig, policy, batches: int) -> float:
    collector = make_collector(cfg, policy)
    try:
        stream = iter(collector)
        next(stream)
        start = time.perf_counter()
        frames = sum(next(stream).numel() for _ in range(batches))
        return frames / (time.perf_counter() - start)
    finally:
        collector.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default="runs/pretrain/best.pt", help="the VeteranAD checkpoint to drive")
    parser.add_argument("--frames", type=int, default=512, help="frames per batch (all workers together)")
    parser.add_argument("--batches", type=int, default=2, help="timed batches per row")
    args = parser.parse_args()
    if not Path(args.checkpoint).is_file():
        parser.error(f"{args.checkpoint} does not exist; make it with python -m rl_veteranad.train.pretrain or pass "
                     "--checkpoint")
    torch.set_num_threads(1)
    base = load_config(PPOConfig, "ppo.yaml")
    actor, _ = make_actor_critic(model_from_checkpoint(args.checkpoint), base)
    policies = {"VeteranAD actor (tiny)": actor,
                "constant velocity": TensorDictModule(ConstantVelocityPlan(), ["ego_status"], ["action"])}
    print(f"scenarios {base.scenarios}, {args.frames} frames per batch, {args.batches} timed batches\n")
    print("| policy | workers | frames/s | speed-up 1 -> 2 workers |\n|---|---:|---:|---:|")
    for name, policy in policies.items():
        fps = {}
        for workers in (1, 2):
            collector = {"workers": workers, "frames_per_batch": args.frames}
            cfg = load_config(PPOConfig, "ppo.yaml", overrides={"collector": collector})
            fps[workers] = frames_per_second(cfg, policy, args.batches)
            speedup = f"{fps[2] / fps[1]:.2f}x" if workers == 2 else ""
            print(f"| {name} | {workers} | {fps[workers]:.1f} | {speedup} |", flush=True)


if __name__ == "__main__":
    main()

"""VeteranAD forward latency and throughput, and parameter counts per module.

    .venv/bin/python benchmarks/model_latency.py                  # tiny and paper on CPU (and GPU if present)
    .venv/bin/python benchmarks/model_latency.py --models tiny --threads 2
    .venv/bin/python benchmarks/model_latency.py --models tiny --tiny-batches 1 --compile   # + compiled planning

Inputs are random images with the matching camera rig's real calibration
(configs/env/cameras/<model>.yaml); the anchors are zeros, as the cost does not
depend on their values.  CPU timings use --threads threads (1 by default: PPO
runs one environment worker per core).  The paper config is a GPU config: on
CPU it is timed at the small batches given by --paper-batches.  ``--compile`` adds, for each row, the forward
with the planning compiled (``VeteranAD.compiled_planning``, as ``actor.compile`` runs it; its compilation is not
timed), and the largest difference of its outputs from eager.  The rows alternate eager and compiled passes
``--rounds`` times, so that a host whose speed drifts (this one's does, by up to 2x) charges both alike.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.sensors import load_rig
from rl_veteranad.model import VeteranAD, load_model_config


def make_batch(rig_name: str, batch: int, device: torch.device) -> dict[str, torch.Tensor]:
    rig = load_rig(rig_name)
    N, _, H, W = rig.image_shape
    return {
        "images": torch.randint(0, 256, (batch, N, 3, H, W), dtype=torch.uint8, device=device),
        "camera_intrinsics": torch.from_numpy(rig.intrinsics()).to(device).expand(batch, -1, -1, -1),
        "camera_to_ego": torch.from_numpy(rig.camera_to_ego()).to(device).expand(batch, -1, -1, -1),
        "ego_status": torch.tensor([20.0, 0.0, 0.0, 0.0, 1.0, 0.0], device=device).expand(batch, -1),
    }


def compiled_forward(model: VeteranAD, batch: dict) -> dict[str, torch.Tensor]:
    scene, perception = model.perceive(batch)
    return {**perception, **model.plan(scene, batch["ego_status"], compiled=True)}


def time_forward(forward, batch: dict, device: torch.device, repeats: int) -> float:
    """Median seconds of one ``forward(batch)`` (after one warm-up pass)."""
    times = []
    with torch.inference_mode():
        for k in range(repeats + 1):
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            forward(batch)
            if device.type == "cuda":
                torch.cuda.synchronize()
            if k:
                times.append(time.perf_counter() - start)
    return statistics.median(times)


def largest_difference(model: VeteranAD, batch: dict) -> float:
    with torch.inference_mode():
        eager, compiled = model(batch), compiled_forward(model, batch)
    return max((compiled[k] - eager[k]).abs().max().item() for k in eager)


def count(*modules: torch.nn.Module) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


def parameter_counts(model: VeteranAD) -> dict[str, int]:
    """Per paper module; the MLP heads (BEV, box, offset, score decoders) counted apart from their modules."""
    planning, agents = model.planning, model.agent_decoder
    heads = count(model.bev_head, agents.box_head, planning.offset_head, planning.score_head)
    return {
        "encoder (ResNet + neck)": count(model.image_encoder),
        "LSS / BEV": count(model.image_to_bev),
        "agent decoder": count(agents) - count(agents.box_head),
        "perception": count(planning.perception),
        "planning (queries, MLN)": count(planning) - count(planning.perception, planning.offset_head,
                                                           planning.score_head),
        "heads": heads,
        "total": count(model),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=["tiny", "paper"])
    parser.add_argument("--tiny-batches", nargs="+", type=int, default=[1, 64])
    parser.add_argument("--paper-batches", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--gpu-batches", nargs="+", type=int, default=[1, 32])
    parser.add_argument("--repeats", type=int, default=20, help="timed passes per row (paper on CPU: 2)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--compile", action="store_true", help="also time the forward with the planning compiled")
    parser.add_argument("--rounds", type=int, default=3, help="alternating eager / compiled rounds (--compile)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])

    rows, counts = [], {}
    for name in args.models:
        config = load_model_config(name)
        model = VeteranAD(config, torch.zeros(config.planning.modes, config.planning.steps, 3)).eval()
        counts[name] = parameter_counts(model)
        for device in devices:
            model.to(device)
            if device.type == "cuda":
                batches, repeats = args.gpu_batches, args.repeats
            else:
                batches = args.tiny_batches if name == "tiny" else args.paper_batches
                repeats = args.repeats if name == "tiny" else 2
            for size in batches:
                batch = make_batch(name, size, device)
                label = f"cpu x{args.threads}" if device.type == "cpu" else torch.cuda.get_device_name(device)
                if not args.compile:
                    seconds = time_forward(model, batch, device, repeats)
                    rows.append((name, label, size, seconds * 1e3, size / seconds, "", ""))
                    print(f"  measured {name} on {label}, batch {size}: {seconds * 1e3:.1f} ms", flush=True)
                    continue
                start = time.perf_counter()
                difference = largest_difference(model, batch)  # compiles
                print(f"  compiled the planning for {name} on {label}, batch {size}: "
                      f"{time.perf_counter() - start:.0f} s", flush=True)
                eager, compiled = [], []
                for _ in range(args.rounds):
                    eager.append(time_forward(model, batch, device, repeats))
                    compiled.append(time_forward(lambda b: compiled_forward(model, b), batch, device, repeats))
                seconds = statistics.median(eager)
                rows.append((name, label, size, seconds * 1e3, size / seconds,
                             f"{statistics.median(compiled) * 1e3:.1f}", f"{difference:.1e}"))
                print(f"  measured {name} on {label}, batch {size}: eager {[f'{t * 1e3:.1f}' for t in eager]} ms, "
                      f"compiled {[f'{t * 1e3:.1f}' for t in compiled]} ms", flush=True)

    print(f"\n{'model':<7} {'device':<24} {'batch':>5} {'forward ms':>11} {'samples/s':>10}"
          + (f" {'compiled ms':>12} {'max |diff|':>10}" if args.compile else ""))
    for name, label, size, ms, rate, compiled_ms, difference in rows:
        print(f"{name:<7} {label:<24} {size:>5} {ms:>11.1f} {rate:>10.1f}"
              + (f" {compiled_ms:>12} {difference:>10}" if args.compile else ""))
    print(f"\n{'parameters':<26}" + "".join(f"{name:>13}" for name in counts))
    for key in next(iter(counts.values())):
        print(f"{key:<26}" + "".join(f"{c[key]:>13,}" for c in counts.values()))


if __name__ == "__main__":
    main()

"""``python -m rl_veteranad.data``: collect expert demonstrations (resumable) into a dataset directory."""

from __future__ import annotations

import argparse
import sys

from envs.recording import FUTURE_AGENTS
from envs.scenarios import SCENARIOS
from rl_veteranad.common.cli import parse_arguments
from rl_veteranad.common.config import load_config, load_yaml, merge, parse_overrides
from rl_veteranad.data.collection import collect
from rl_veteranad.data.config import DataConfig


def main(argv: list[str] | None = None) -> None:
    defaults = load_config(DataConfig, load_yaml("pretrain.yaml")["data"])
    parser = argparse.ArgumentParser(prog="python -m rl_veteranad.data",
                                     description="Collect expert demonstrations (resumable) into a dataset directory.")
    parser.add_argument("--data", default=defaults.root, help="dataset directory (default: %(default)s)")
    parser.add_argument("--split", choices=("train", "val", "both"), default="both")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=defaults.scenarios)
    parser.add_argument("--train-seeds", type=int, help="episodes per scenario (default: configs/pretrain.yaml's "
                        f"{defaults.train_seeds}, or its train_seeds_by_scenario {defaults.train_seeds_by_scenario})")
    parser.add_argument("--val-seeds", type=int, default=defaults.val_seeds, help="episodes per scenario")
    parser.add_argument("--shard-size", type=int, default=defaults.shard_size, help="episodes per shard")
    parser.add_argument("--workers", type=int, default=defaults.workers)
    parser.add_argument("--expert", default=defaults.expert)
    parser.add_argument("--future-agents", type=int, default=FUTURE_AGENTS,
                        help="objects per frame whose logged futures are kept, for open-loop scoring")
    parser.add_argument("overrides", nargs="*", metavar="key.sub=value", help="env-config overrides")
    args = parse_arguments(parser, argv)
    seeds = {"train": (defaults.seeds_per_scenario("train", args.scenarios) if args.train_seeds is None
                       else args.train_seeds), "val": args.val_seeds}
    try:
        env = merge(defaults.env, parse_overrides(args.overrides), strict=False)
        for split in ("train", "val") if args.split == "both" else (args.split,):
            summary = collect(args.data, env, args.scenarios, seeds[split], split, args.workers, args.shard_size,
                              args.expert, future_agents=args.future_agents)
            print(f"{split}: {summary.frames_total} frames in {args.data} ({summary.shards_collected} shards "
                  f"collected, {summary.shards_skipped} already complete; {summary.frames_collected} frames in "
                  f"{summary.seconds:.1f} s = {summary.frames_per_second:.1f} frames/s)")
    except ValueError as error:  # ConfigError, DatasetError
        parser.error(str(error))
    except KeyboardInterrupt:
        print(f"\ninterrupted: the complete shards in {args.data} are kept; rerun the same command to resume",
              file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()

"""veteranad: the one console script (pyproject.toml [project.scripts]); ``veteranad <command> ARGS`` runs
``python -m <that command's module> ARGS``, whose ``--help`` it shows.

    veteranad pretrain training.epochs=2                     # python -m rl_veteranad.train.pretrain
    veteranad ppo --init runs/pretrain/best.pt iterations=3  # python -m rl_veteranad.train.ppo
    veteranad evaluate --policy pdm-closed --scenarios merge duration=20   # python -m rl_veteranad.eval.evaluate
    veteranad demo --quick                                   # python -m rl_veteranad.demo
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

# Each command imports its module when it runs, not before: the four together import torch, torchrl and
# highway-env in about 6 s on two cores, which ``veteranad --help`` would wait for, and a command needs only its own.


def pretrain(argv: list[str]) -> int:
    from rl_veteranad.train.pretrain import main
    return main(argv)


def ppo(argv: list[str]) -> int:
    from rl_veteranad.train.ppo import main
    return main(argv)


def evaluate(argv: list[str]) -> int:
    from rl_veteranad.eval.evaluate import main
    return main(argv)


def demo(argv: list[str]) -> int:
    from rl_veteranad.demo import main
    return main(argv)


COMMANDS: dict[str, tuple[Callable[[list[str]], int], str]] = {
    "pretrain": (pretrain, "expert demonstrations -> K-means anchors -> VeteranAD by imitation "
                           "(configs/pretrain.yaml)"),
    "ppo": (ppo, "PPO fine-tuning of a pretrained planner in closed loop (configs/ppo.yaml)"),
    "evaluate": (evaluate, "closed-loop (or open-loop) benchmark of driving policies on held-out seeds"),
    "demo": (demo, "what RL fine-tuning does: the shipped checkpoints beside the expert, then a fine-tuning "
                   "of its own"),
}


def build_parser() -> argparse.ArgumentParser:
    """The commands with a line each; a command's own parser reads everything after its name."""
    parser = argparse.ArgumentParser(
        prog="veteranad", description="VeteranAD fine-tuned with PPO in closed loop on highway-env: the commands.",
        epilog="veteranad <command> --help: that command's options (and config keys with their defaults).")
    commands = parser.add_subparsers(title="commands", metavar="command", dest="command", required=True)
    for name, (_, summary) in COMMANDS.items():
        commands.add_parser(name, help=summary, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in COMMANDS:
        run, _ = COMMANDS[argv[0]]
        return run(argv[1:])
    parser = build_parser()
    parser.parse_args(argv)  # -h: the help (exit 0); no command, or an unknown one: a usage error (exit 2)
    # reached only where parse_args lets a command through after '--' (argparse's '--' differs between versions)
    parser.error(f"the command comes first: one of {list(COMMANDS)}")

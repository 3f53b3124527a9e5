"""What the training command lines share: config + overrides parsing, Ctrl-C handling, provenance."""

from __future__ import annotations

import argparse
import signal

from tqdm import tqdm

from rl_veteranad.common.config import ConfigError, load_yaml, merge, parse_overrides


def load_config(path: str, overrides: list[str]) -> dict:
    """configs/<path> with ``key.sub=value`` overrides; an unknown key is a ConfigError."""
    return merge(load_yaml(path), parse_overrides(overrides), strict=True)


def config_parser(prog: str, description: str, default_config: str, examples: str) -> argparse.ArgumentParser:
    """``--config``, ``--resume`` and trailing ``key.sub=value`` overrides; add command-specific options after."""
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog=f"key.sub=value overrides any key of the config file, e.g. {examples}; an unknown key is refused.")
    parser.add_argument("--config", default=default_config, help="config file under configs/ (default: %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue from <run_dir>/last.pt")
    parser.add_argument("overrides", nargs="*", metavar="key.sub=value")
    return parser


def parse_config(parser: argparse.ArgumentParser, argv: list[str] | None) -> tuple[argparse.Namespace, dict]:
    """The arguments and the resolved config; a bad override is one parser error (exit 2)."""
    args = parser.parse_args(argv)
    try:
        return args, load_config(args.config, args.overrides)
    except ConfigError as error:
        parser.error(str(error))


class StopRequest:
    """While active, SIGINT sets a flag; the loop saves at its next safe point and exits."""

    def __enter__(self):
        self.requested = False
        self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._previous)

    def _handle(self, signum, frame):
        if self.requested:  # a second Ctrl-C: give up on saving
            raise KeyboardInterrupt
        self.requested = True
        tqdm.write("interrupt: saving last.pt at the next safe point (Ctrl-C again to abort)")

"""What the training command lines share: the typed config with its overrides, the run directory (checkpoints,
config, provenance, logs), and Ctrl-C / SIGTERM handling."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from pathlib import Path
from typing import Any

import torch
import yaml
from torchrl.record.loggers import CSVLogger, TensorboardLogger
from tqdm import tqdm

from rl_veteranad.common.config import ConfigError, as_plain_data, load_config
from rl_veteranad.common.files import git_revision, machine_description


def config_parser(prog: str, description: str, default_config: str, examples: str) -> argparse.ArgumentParser:
    """``--config``, ``--resume`` and trailing ``key.sub=value`` overrides; add command-specific options after."""
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog=f"key.sub=value overrides any key of the config file, e.g. {examples}; an unknown key is refused.")
    parser.add_argument("--config", default=default_config, help="config file under configs/ (default: %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue from <run_dir>/last.pt")
    parser.add_argument("overrides", nargs="*", metavar="key.sub=value")
    return parser


def parse_config(parser: argparse.ArgumentParser, argv: list[str] | None, cls: type) -> tuple[argparse.Namespace, Any]:
    """The arguments and the typed config (``cls``, rl_veteranad.run_configs); a misspelt, mistyped or out-of-range
    key is one parser error (exit 2) before any work."""
    args = parser.parse_args(argv)
    try:
        return args, load_config(cls, args.config, overrides=args.overrides)
    except ConfigError as error:
        parser.error(str(error))


def resolve_device(name: str, key: str, parser: argparse.ArgumentParser) -> torch.device:
    """The device of the config key ``key`` (auto: CUDA when visible, else CPU); CUDA asked for and not visible is
    a parser error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"{key}={name} but no CUDA device is visible; use {key}=cpu or auto")
    return torch.device(name)


class RunDirectory:
    """A training run's directory: ``last.pt`` / ``best.pt``, ``config.yaml``, ``run.json`` (command, git revision,
    provenance), CSV and TensorBoard logs.  A directory that holds a run is refused unless resuming."""

    def __init__(self, path: str | Path, resume: bool, parser: argparse.ArgumentParser):
        self.path = Path(path)
        self.last, self.best = self.path / "last.pt", self.path / "best.pt"
        if not resume and self.last.exists():
            parser.error(f"{self.path} already holds a run (last.pt); pass --resume to continue it, or run_dir=... "
                         "for a new one")
        self.loggers: list = []

    def start(self, config, module: str, argv: list[str] | None, **provenance) -> None:
        """Write the resolved config and the provenance, open the loggers."""
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.path / "config.yaml", "w") as f:
            yaml.safe_dump(as_plain_data(config), f, sort_keys=False)
        with open(self.path / "run.json", "w") as f:
            json.dump({"command": ["python", "-m", module, *(sys.argv[1:] if argv is None else argv)],
                       "git_revision": git_revision(), "machine": machine_description(), **provenance}, f,
                      indent=2, default=str)
        self.loggers = [CSVLogger("logs", log_dir=str(self.path)), TensorboardLogger("tensorboard",
                                                                                      log_dir=str(self.path))]

    def log(self, values: dict[str, Any], step: int) -> None:
        """Every finite number of ``values`` as a scalar at ``step`` (a metric undefined this time is left out)."""
        for logger in self.loggers:
            for name, value in values.items():
                if isinstance(value, (int, float)) and not math.isnan(value):
                    logger.log_scalar(name, float(value), step=step)


class StopRequest:
    """While active, SIGINT (Ctrl-C) and SIGTERM (what Slurm, Kubernetes and ``ray job stop`` send first) set a
    flag; the loop saves at its next safe point and exits with ``exit_code``, 128 + the signal (130, 143), as a
    process killed by it would.  A second signal gives up on saving."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __enter__(self):
        self.requested, self.signum = False, None
        self._previous = {signum: signal.signal(signum, self._handle) for signum in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    @property
    def exit_code(self) -> int:
        return 128 + (self.signum or signal.SIGINT)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested, self.signum = True, signum
        tqdm.write(f"{signal.Signals(signum).name}: saving last.pt at the next safe point (a second one aborts)")


class NonFiniteSteps:
    """Optimizer steps whose loss or gradient norm was NaN or infinite: ``check`` names the bad values of a step
    (the caller skips it), and ``limit`` of them in a row make ``exhausted`` true."""

    def __init__(self, limit: int):
        self.limit, self.in_row = limit, 0

    def check(self, values: dict[str, Any]) -> list[str]:
        bad = [name for name, value in values.items() if not torch.isfinite(torch.as_tensor(value)).all()]
        self.in_row = self.in_row + 1 if bad else 0
        return bad

    @property
    def exhausted(self) -> bool:
        return self.in_row >= self.limit

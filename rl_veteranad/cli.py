"""What the command lines share: the typed config with its overrides, the run directory (checkpoints, config,
provenance, logs), Ctrl-C / SIGTERM handling, non-finite steps and refused writes."""

from __future__ import annotations

import argparse
import errno
import functools
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

import torch
import yaml
from torchrl.record.loggers import CSVLogger, TensorboardLogger
from tqdm import tqdm

from rl_veteranad.common.config import ConfigError, as_plain_data, load_config
from rl_veteranad.common.files import (WRITE_FAILED, WriteError, git_revision, machine_description, write_atomic,
                                       write_failure)

# what a refused write raises from a library's own files (the loggers'), which do not go through common.files
REFUSED_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}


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
        write_atomic(self.path / "config.yaml", yaml.safe_dump(as_plain_data(config), sort_keys=False))
        write_atomic(self.path / "run.json", json.dumps(
            {"command": ["python", "-m", module, *(sys.argv[1:] if argv is None else argv)],
             "git_revision": git_revision(), "machine": machine_description(), **provenance}, indent=2, default=str))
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
    flag; the loop saves ``saving`` at its next safe point and exits with ``exit_code``, 128 + the signal (130,
    143), as a process killed by it would.  A second signal gives up on saving, but the same signal again within
    REPEAT_S of the first is the same request: a parent that forwards a signal its whole process group got (the
    demo does, and Slurm signals every process of a job) must not turn one stop into an abort."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)
    REPEAT_S = 1.0

    def __init__(self, saving: str = "last.pt"):
        self.saving = saving

    def __enter__(self):
        self.requested, self.signum, self._at = False, None, 0.0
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
            if signum == self.signum and time.monotonic() - self._at < self.REPEAT_S:
                return
            raise KeyboardInterrupt
        self.requested, self.signum, self._at = True, signum, time.monotonic()
        tqdm.write(f"{signal.Signals(signum).name}: saving {self.saving} at the next safe point (a second one "
                   "aborts)")


NON_FINITE = 65  # EX_DATAERR: too many optimizer steps in a row had a NaN / inf loss or gradient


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


def exits_on_failed_write(main):
    """``main`` with a refused write turned into one ``error:`` line naming the path and the cause, and the exit
    code WRITE_FAILED (74): a WriteError of ``common.files``, or a library's OSError for no space, no permission,
    a read-only disk or a file-size limit on a named file.  The files written before are intact."""
    @functools.wraps(main)
    def checked(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except OSError as error:
            if not isinstance(error, WriteError) and not (error.errno in REFUSED_WRITE_ERRNOS and error.filename):
                raise
            print(f"error: {write_failure(Path(error.filename or ''), error)}", file=sys.stderr)
            return WRITE_FAILED
    return checked

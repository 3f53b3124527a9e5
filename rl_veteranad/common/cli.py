"""What the command lines share: the typed config with its overrides, the run directory (checkpoints, config,
provenance, logs), Ctrl-C / SIGTERM handling, non-finite steps and refused writes."""

from __future__ import annotations

import argparse
import dataclasses
import errno
import functools
import json
import math
import re
import shutil
import signal
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import torch
import yaml
from torchrl.record.loggers import CSVLogger, TensorboardLogger
from tqdm import tqdm

from rl_veteranad.common.config import ConfigError, as_plain_data, differences, load_config
from rl_veteranad.common.files import (
    WRITE_FAILED,
    WriteError,
    git_revision,
    hold_for_this_process,
    machine_description,
    write_atomic,
    write_failure,
)

# what a refused write raises from a library's own files (the loggers'), which do not go through common.files
REFUSED_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}


# a word that names a config key and sets it (key.sub=value); a flag (--name=a) starts with '-', a path's '/' stops it
OVERRIDE = re.compile(r"[A-Za-z_][\w.]*=")


def fixed_values(parser: argparse.ArgumentParser, word: str) -> int:
    """How many of the words after ``word`` ``parser`` takes as its values, where ``word`` is an option (a unique
    prefix of one included, as argparse reads it) taking a fixed number of them; else 0: a flag, ``--opt=value``, an
    option taking a variable number of values (``--scenarios``), or no option at all."""
    if not word.startswith("-") or "=" in word:
        return 0
    actions = parser._option_string_actions  # argparse has no public map from an option string to its action
    if word not in actions and parser.allow_abbrev:
        matches = [option for option in actions if option.startswith("--") and option.startswith(word)]
        word = matches[0] if len(matches) == 1 else word  # an ambiguous prefix is argparse's to refuse
    nargs = actions[word].nargs if word in actions else 0
    return 1 if nargs is None else nargs if isinstance(nargs, int) else 0


def split_overrides(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[list[str], list[str]]:
    """``argv`` as (the words for ``parser``, the ``key.sub=value`` overrides in their order): a word that looks
    like an override (OVERRIDE) is one wherever it sits, after an option of many values too (``--scenarios merge
    duration=20``), unless it is the value of the option before it (``--name a=b``)."""
    words, overrides, values_owed = [], [], 0
    for word in argv:
        if values_owed:
            words.append(word)
            values_owed -= 1
        elif OVERRIDE.match(word):
            overrides.append(word)
        else:
            words.append(word)
            values_owed = fixed_values(parser, word)
    return words, overrides


def parse_arguments(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parser``'s arguments, with ``overrides`` the key.sub=value words of ``argv`` wherever they sat
    (``split_overrides``).  ``parser``'s positional ``overrides`` (nargs="*") shows them in the usage and takes any
    other word left over, which the config then refuses as no override."""
    words, overrides = split_overrides(parser, sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(words)
    args.overrides = overrides + args.overrides
    return args


def _flow(value: Any) -> str:
    """``value`` as a key=value override would write it (YAML flow style on one line)."""
    return yaml.safe_dump(value, default_flow_style=True, width=math.inf).removesuffix("\n...\n").strip()


def leaf_lines(data: dict, prefix: str = "") -> list[str]:
    """``  key.sub = value`` for every leaf of ``data``; an empty mapping is a leaf (an open one: ``env = {}``)."""
    lines = []
    for key, value in data.items():
        if isinstance(value, dict) and value:
            lines += leaf_lines(value, f"{prefix}{key}.")
        else:
            lines.append(f"  {prefix}{key} = {_flow(value)}")
    return lines


def config_defaults(cls: type, config: str) -> str:
    """Every leaf key of the config file ``config`` typed as ``cls`` with its value (a key the file leaves out at
    its dataclass default), one ``key.sub = value`` line each; a section, or a run of top-level keys, is a block."""
    blocks: list[list[str]] = []
    after_section = True  # the first key, and a top-level key after a section, start a block
    for key, value in as_plain_data(load_config(cls, config)).items():
        section = isinstance(value, dict) and bool(value)
        if section or after_section:
            blocks.append([])
        blocks[-1] += leaf_lines({key: value})
        after_section = section
    return "\n\n".join("\n".join(block) for block in blocks)


def config_parser(prog: str, description: str, default_config: str, cls: type, examples: str
                  ) -> argparse.ArgumentParser:
    """``--config``, ``--resume`` and ``key.sub=value`` overrides anywhere on the line (``parse_config``), the
    config's keys with their defaults in the help; add command-specific options after."""
    width = shutil.get_terminal_size().columns - 2  # as argparse wraps the options; the key lines stay as they are
    overrides = textwrap.fill(f"key.sub=value overrides any key of the config file, wherever it sits on the line, e.g. "
                              f"{examples}; an unknown key is refused.", width)
    parser = argparse.ArgumentParser(
        prog=prog, description=textwrap.fill(description, width), formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"{overrides}\n\nthe config keys and their defaults (configs/{default_config}):\n"
               f"{config_defaults(cls, default_config)}")
    parser.add_argument("--config", default=default_config, help="config file under configs/ (default: %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue from <run_dir>/last.pt")
    parser.add_argument("overrides", nargs="*", metavar="key.sub=value",
                        help="a config key's new value, anywhere on the line (the keys below)")
    return parser


def parse_config(parser: argparse.ArgumentParser, argv: list[str] | None, cls: type) -> tuple[argparse.Namespace, Any]:
    """The arguments and the typed config (``cls``, rl_veteranad.train.config); a misspelt, mistyped or out-of-range
    key is one parser error (exit 2) before any work."""
    args = parse_arguments(parser, argv)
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


def with_added_defaults(saved: dict, config: Any) -> dict:
    """A run's saved config with the keys added to ``config``'s class since the run started at their defaults, as
    loading it gives them (a new key defaults to what the code did before it); as saved when ``config`` is no
    dataclass or the saved config no longer loads (a key since removed: the comparison names it)."""
    if not dataclasses.is_dataclass(config):
        return saved
    try:
        return as_plain_data(load_config(type(config), saved))
    except ConfigError:
        return saved


class RunDirectory:
    """A training run's directory: ``last.pt`` / ``best.pt``, ``config.yaml``, ``run.json`` (command, git revision,
    provenance), CSV and TensorBoard logs.  A directory that holds a run is refused unless resuming, and a resume
    whose config differs from the run's ``config.yaml`` outside ``may_change`` (keys, or key prefixes, that do not
    change the recipe: threads, timeouts, the length of the run; and ``run_dir``, for a moved run) is refused before
    anything is written: a run goes on with the config it started with.  One process at a time writes a run
    directory: it holds the directory's lock (``hold_for_this_process``) from ``claim`` (an existing directory: at
    once) until it exits, and a second command on it, a ``--resume`` started while the run still goes, is
    refused."""

    def __init__(self, path: str | Path, resume: bool, parser: argparse.ArgumentParser, config: Any,
                 may_change: tuple[str, ...] = ()):
        self.path = Path(path)
        self.last, self.best = self.path / "last.pt", self.path / "best.pt"
        self.resume, self.parser = resume, parser
        if self.path.is_dir():
            self.claim()
        if not resume and self.last.exists():
            parser.error(f"{self.path} already holds a run (last.pt); pass --resume to continue it, or run_dir=... "
                         "for a new one")
        saved = self.path / "config.yaml"
        if resume and saved.exists():
            started = with_added_defaults(yaml.safe_load(saved.read_text()), config)
            changed = [f"{key}: {old!r} -> {new!r}"
                       for key, old, new in differences(started, as_plain_data(config))
                       if not any(key == k or key.startswith(k + ".") for k in ("run_dir", *may_change))]
            if changed:
                parser.error(f"--resume with another config than the run in {self.path} started with "
                             f"({'; '.join(changed[:6])}{'; ...' if len(changed) > 6 else ''}): pass the overrides "
                             f"of its command (run.json), or --config {saved}")
        self.loggers: list = []

    def claim(self) -> None:
        """Make the directory if need be and hold its lock; refused (usage error) while another process holds it."""
        self.path.mkdir(parents=True, exist_ok=True)
        if not hold_for_this_process(self.path):
            self.parser.error(f"{self.path} is being written by another running process: wait for it to stop "
                              "(Ctrl-C saves last.pt), or pass run_dir=... for a new run")

    def start(self, config, module: str, argv: list[str] | None, **provenance) -> None:
        """Claim the directory, write the resolved config and the provenance, open the loggers.  A resumed run keeps
        the config and the provenance it started with; its command joins ``resumed`` in run.json."""
        self.claim()
        command = {"command": ["python", "-m", module, *(sys.argv[1:] if argv is None else argv)],
                   "git_revision": git_revision(), "machine": machine_description()}
        record = self.path / "run.json"
        if self.resume and record.exists():
            info = json.loads(record.read_text())
            info["resumed"] = [*info.get("resumed", []), command]
        else:
            write_atomic(self.path / "config.yaml", yaml.safe_dump(as_plain_data(config), sort_keys=False))
            info = {**command, **provenance}
        write_atomic(record, json.dumps(info, indent=2, default=str))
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

"""What the command lines share (rl_veteranad.common.cli): stopping at a safe point on Ctrl-C or SIGTERM, a refused
write as one message and exit code, key.sub=value overrides anywhere on the line, the config keys with their
defaults in --help, and the one console script over them all (rl_veteranad.commands)."""

from __future__ import annotations

import argparse
import dataclasses
import errno
import importlib
import json
import signal
import tomllib
from pathlib import Path

import pytest
from helpers import held_by_another_process

from rl_veteranad import commands
from rl_veteranad.common.cli import (RunDirectory, StopRequest, exits_on_failed_write, parse_arguments, parse_config,
                                     split_overrides)
from rl_veteranad.common.config import load_config, load_yaml
from rl_veteranad.common.files import WRITE_FAILED, WriteError
from rl_veteranad.eval.config import EvalConfig
from rl_veteranad.train.config import PPOConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_and_sigterm_request_a_stop_with_the_shells_exit_code(signum, code, capsys, monkeypatch):
    before = {s: signal.getsignal(s) for s in StopRequest.SIGNALS}
    with StopRequest(saving="the finished episodes") as stop:
        assert not stop.requested
        signal.raise_signal(signum)
        assert stop.requested and stop.exit_code == code
        signal.raise_signal(signum)  # the same signal at once: forwarded by a parent that got it too, one request
        assert stop.requested and stop.exit_code == code
        monkeypatch.setattr(StopRequest, "REPEAT_S", 0.0)
        with pytest.raises(KeyboardInterrupt):  # a second one later gives up on saving
            signal.raise_signal(signum)
    assert {s: signal.getsignal(s) for s in StopRequest.SIGNALS} == before  # both handlers put back
    assert (f"{signal.Signals(signum).name}: saving the finished episodes at the next safe point"
            in capsys.readouterr().out)


def test_another_signal_after_a_stop_request_aborts_at_once():
    with StopRequest() as stop:
        signal.raise_signal(signal.SIGTERM)
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert stop.exit_code == 143


@pytest.mark.parametrize("error, message", [
    (WriteError("cannot write runs/x/last.pt: No space left on device (ENOSPC); the previous last.pt, if any, "
                "is intact"), "error: cannot write runs/x/last.pt: No space left on device (ENOSPC)"),
    # a library's own file (the CSV logger's) refused by the disk: the same message, made from the OSError
    (OSError(errno.EROFS, "Read-only file system", "runs/x/logs/metrics.csv"),
     "error: cannot write runs/x/logs/metrics.csv: Read-only file system (EROFS); the previous metrics.csv, if "
     "any, is intact. Free disk space or make runs/x/logs writable, then run the command again"),
])
def test_a_refused_write_is_one_message_and_exit_code_74(error, message, capsys):
    @exits_on_failed_write
    def main():
        raise error

    assert main() == WRITE_FAILED == 74
    assert message in capsys.readouterr().err


def test_other_os_errors_are_not_taken_for_a_refused_write():
    @exits_on_failed_write
    def main():
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", "data/missing")

    with pytest.raises(FileNotFoundError):
        main()


# ------------------------------------------------------------------ the console script and its commands
def test_the_console_script_is_the_dispatcher_and_its_help_lists_every_command(capsys):
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    module, name = scripts["veteranad"].split(":")
    assert getattr(importlib.import_module(module), name) is commands.main
    with pytest.raises(SystemExit) as exit_:
        commands.main(["--help"])
    assert exit_.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    assert list(commands.COMMANDS) == ["pretrain", "ppo", "evaluate", "demo"]
    for command, (_, summary) in commands.COMMANDS.items():
        assert f"{command} {summary}" in out


@pytest.mark.parametrize("argv, message", [([], "the following arguments are required: command"),
                                           (["train"], "invalid choice: 'train'")])
def test_no_command_or_an_unknown_one_is_a_usage_error(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        commands.main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def command_help(command: str, capsys) -> str:
    """``veteranad <command> --help``'s output; it exits 0."""
    with pytest.raises(SystemExit) as exit_:
        commands.main([command, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command, config, keys", [
    ("pretrain", "pretrain.yaml", ["model", "training.warmup_steps", "data.expert", "data.scenarios"]),
    ("ppo", "ppo.yaml", ["critic.inputs", "iterations", "optim.minibatch_size", "scenarios"]),
])
def test_a_config_command_help_lists_its_config_keys_with_the_files_defaults(command, config, keys, capsys):
    out = command_help(command, capsys)
    assert out.startswith(f"usage: veteranad {command} ") and "--resume" in out
    data = load_yaml(config)
    for key in keys:
        value = data
        for part in key.split("."):
            value = value[part]
        shown = f"[{', '.join(value)}]" if isinstance(value, list) else value
        assert f"\n  {key} = {shown}\n" in out


def test_evaluate_and_demo_help_show_their_flags_and_defaults(capsys):
    out = " ".join(command_help("evaluate", capsys).split())
    episodes = load_config(EvalConfig, "eval.yaml").episodes
    assert out.startswith("usage: veteranad evaluate ") and f"split (default: {episodes})" in out
    assert "wherever it sits on the line (after --scenarios too)" in out
    out = command_help("demo", capsys)
    assert out.startswith("usage: veteranad demo ") and "--quick" in out


# ------------------------------------------------------------------ key.sub=value anywhere on the line
def test_an_override_is_one_wherever_it_sits_unless_it_is_a_flags_value():
    parser = argparse.ArgumentParser()
    parser.add_argument("--name")
    parser.add_argument("--pair", nargs=2)
    parser.add_argument("--many", nargs="+")
    parser.add_argument("--flag", action="store_true")
    parser.add_argument("overrides", nargs="*")
    argv = ["a=1", "--many", "x", "b.c=2", "y", "--pair", "p=1", "q=2", "--flag", "d=3", "--name=n=1", "e=4",
            "--nam", "f=5", "runs/x=1.pt"]
    words, overrides = split_overrides(parser, argv)
    assert overrides == ["a=1", "b.c=2", "d=3", "e=4"]
    args = parse_arguments(parser, argv)
    assert (args.many, args.pair, args.flag, args.name) == (["x", "y"], ["p=1", "q=2"], True, "f=5")
    assert args.overrides == ["a=1", "b.c=2", "d=3", "e=4", "runs/x=1.pt"]  # a path is no override: refused later


def test_evaluate_takes_an_override_after_scenarios_and_keeps_a_flags_value():
    from rl_veteranad.eval.evaluate import build_parser, requested_env_overrides

    defaults = load_config(EvalConfig, "eval.yaml")
    args = parse_arguments(build_parser(defaults), ["--policy", "idm", "--scenarios", "merge", "highway",
                                                    "cameras=paper", "--name", "a=b", "duration=20"])
    assert (args.scenarios, args.name, args.policies) == (["merge", "highway"], "a=b", ["idm"])
    assert requested_env_overrides(args, defaults) == {**defaults.env, "cameras": "paper", "duration": 20}


def test_ppo_applies_overrides_around_its_flags_and_refuses_a_stray_word(capsys):
    from rl_veteranad.train.ppo import build_parser

    args, cfg = parse_config(build_parser(), ["iterations=3", "--init", "a=b.pt", "--resume", "optim.lr=1e-3",
                                              "--config", "ppo.yaml", "critic.inputs=both"], PPOConfig)
    assert (args.init, args.resume, args.overrides) == ("a=b.pt", True, ["iterations=3", "optim.lr=1e-3",
                                                                           "critic.inputs=both"])
    assert (cfg.iterations, cfg.optim.lr, cfg.critic.inputs) == (3, 1e-3, "both")
    with pytest.raises(SystemExit) as exit_:
        parse_config(build_parser(), ["--init", "a.pt", "iterations"], PPOConfig)
    assert exit_.value.code == 2 and "override 'iterations' must look like key.sub=value" in capsys.readouterr().err


def test_one_process_at_a_time_writes_a_run_directory(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="veteranad ppo")
    config = {"iterations": 4, "run_dir": str(tmp_path)}
    with held_by_another_process(tmp_path):  # a --resume started beside a running run: refused, nothing written
        with pytest.raises(SystemExit) as exit_:
            RunDirectory(tmp_path, True, parser, config)
        assert exit_.value.code == 2
        assert (f"{tmp_path} is being written by another running process: wait for it to stop (Ctrl-C saves "
                "last.pt), or pass run_dir=... for a new run") in capsys.readouterr().err
        assert list(tmp_path.iterdir()) == []
    run = RunDirectory(tmp_path, True, parser, config)
    run.start(config, "rl_veteranad.train.ppo", ["--resume"], init="a.pt")
    assert RunDirectory(tmp_path, True, parser, config).path == tmp_path  # this process again: it holds the lock


def test_a_resume_takes_the_keys_added_since_its_run_started_at_their_defaults(tmp_path, capsys):
    """A run whose config.yaml predates a key (a new switch, off by default) resumes; one that would turn it on
    is refused, and so is a saved key the config no longer has."""
    @dataclasses.dataclass
    class Recipe:
        run_dir: str = ""
        lr: float = 1e-4
        new_switch: int = 0

    parser = argparse.ArgumentParser(prog="veteranad ppo")
    (tmp_path / "last.pt").write_bytes(b"a run")
    (tmp_path / "config.yaml").write_text(f"run_dir: {tmp_path}\nlr: 0.0001\n")
    assert RunDirectory(tmp_path, True, parser, Recipe(run_dir=str(tmp_path))).path == tmp_path
    for changed, message in ((Recipe(run_dir=str(tmp_path), new_switch=5), "(new_switch: 0 -> 5)"),
                             (Recipe(run_dir=str(tmp_path)), "(new_switch: <absent> -> 0; old_switch: 1 -> <absent>)")):
        if "old_switch" in message:  # the saved config no longer loads: compared as saved
            (tmp_path / "config.yaml").write_text(f"run_dir: {tmp_path}\nlr: 0.0001\nold_switch: 1\n")
        with pytest.raises(SystemExit):
            RunDirectory(tmp_path, True, parser, changed)
        error = capsys.readouterr().err
        assert f"--resume with another config than the run in {tmp_path} started with {message}" in error


def test_a_resume_goes_on_with_the_config_its_run_started_with(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="veteranad ppo")
    config = {"iterations": 4, "optim": {"lr": 1e-4, "epochs": 2}, "threads": 2, "run_dir": str(tmp_path)}
    first = RunDirectory(tmp_path, False, parser, config)
    first.start(config, "rl_veteranad.train.ppo", ["iterations=4"], init="a.pt")
    (tmp_path / "last.pt").write_bytes(b"a run")
    saved = (tmp_path / "config.yaml").read_text()

    with pytest.raises(SystemExit) as exit_:  # another recipe: refused, the run directory untouched
        RunDirectory(tmp_path, True, parser, {**config, "optim": {"lr": 3e-4, "epochs": 2}}, ("iterations",))
    assert exit_.value.code == 2
    assert (f"--resume with another config than the run in {tmp_path} started with (optim.lr: 0.0001 -> 0.0003): "
            f"pass the overrides of its command (run.json), or --config {tmp_path / 'config.yaml'}"
            ) in capsys.readouterr().err
    assert (tmp_path / "config.yaml").read_text() == saved

    # the length of the run and the machine may change, and where the run directory now is
    longer = {**config, "iterations": 8, "threads": 1, "run_dir": str(tmp_path / "moved")}
    resumed = RunDirectory(tmp_path, True, parser, longer, ("iterations", "threads"))
    resumed.start(longer, "rl_veteranad.train.ppo", ["--resume", "iterations=8"], init="ignored.pt")
    info = json.loads((tmp_path / "run.json").read_text())
    assert info["command"] == ["python", "-m", "rl_veteranad.train.ppo", "iterations=4"] and info["init"] == "a.pt"
    assert [r["command"][3:] for r in info["resumed"]] == [["--resume", "iterations=8"]]
    assert (tmp_path / "config.yaml").read_text() == saved


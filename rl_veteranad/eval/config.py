"""configs/eval.yaml, typed: what ``veteranad evaluate`` runs by default.  Loaded by
``rl_veteranad.common.config.load_config`` with the command line's overrides; a bad key fails before any episode."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from envs.scenarios import Scenario, check_scenarios
from rl_veteranad.common.pools import TIMEOUT_S


@dataclass
class OpenLoopSetConfig:
    data: str                      # where the stored frames are
    episodes: int                  # expert episodes per scenario


@dataclass
class EvalConfig:
    episodes: int                  # per scenario, the first seeds of split
    workers: int
    scenarios: list[Scenario]
    split: str
    out: str
    env: dict
    mode: Literal["closed-loop", "open-loop"]
    open_loop: OpenLoopSetConfig
    worker_timeout_s: float = TIMEOUT_S  # [s] without a finished episode, a worker is taken to have hung

    def __post_init__(self):
        check_scenarios("scenarios", self.scenarios)

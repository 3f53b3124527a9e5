"""The ``data`` section of configs/pretrain.yaml, typed: what demonstrations to collect, and where (``python -m
rl_veteranad.data`` and ``veteranad pretrain``).  Loaded by ``rl_veteranad.common.config.load_config``."""

from __future__ import annotations

from dataclasses import dataclass, field

from envs.scenarios import Scenario, check_scenarios
from rl_veteranad.common.config import ConfigError, at_least
from rl_veteranad.common.pools import TIMEOUT_S


@dataclass
class DataConfig:
    root: str                      # dataset directory
    expert: str                    # the demonstrator, a built-in policy
    scenarios: list[Scenario]
    train_seeds: int               # episodes per scenario
    val_seeds: int
    shard_size: int                # episodes per shard
    workers: int                   # collection processes; 1 runs in-process
    env: dict                      # env-config overrides for collection, part of the dataset's identity
    train_seeds_by_scenario: dict = field(default_factory=dict)  # {scenario: episodes} instead of train_seeds
    train_plan_noise: float = 0.0  # [rad] std of the rotation of each executed expert plan in the train split
    worker_timeout_s: float = TIMEOUT_S  # [s] without a finished shard, a collection worker is taken to have hung

    def __post_init__(self):
        check_scenarios("data.scenarios", self.scenarios)
        at_least(1, **{"data.worker_timeout_s": self.worker_timeout_s})
        at_least(0, **{"data.train_seeds": self.train_seeds, "data.val_seeds": self.val_seeds,
                        "data.train_plan_noise": self.train_plan_noise})
        at_least(1, **{"data.shard_size": self.shard_size, "data.workers": self.workers})
        for scenario, count in self.train_seeds_by_scenario.items():
            if scenario not in self.scenarios:
                raise ConfigError(f"data.train_seeds_by_scenario names {scenario!r}, which is not in data.scenarios "
                                  f"{self.scenarios}")
            if not isinstance(count, int) or count < 0:
                raise ConfigError(f"data.train_seeds_by_scenario.{scenario} must be a whole number of episodes >= 0, "
                                  f"got {count!r}")

    def seeds_per_scenario(self, split: str, scenarios: list[str] | None = None) -> dict[str, int]:
        """Episodes to collect for ``split`` of each of ``scenarios`` (default: ``data.scenarios``)."""
        scenarios = self.scenarios if scenarios is None else scenarios
        if split == "val":
            return dict.fromkeys(scenarios, self.val_seeds)
        return {s: self.train_seeds_by_scenario.get(s, self.train_seeds) for s in scenarios}

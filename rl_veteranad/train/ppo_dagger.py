"""DAgger's aggregate in python -m rl_veteranad.train.ppo (``guidance.aggregate_frames`` > 0, ``optim.train=heads``).

DAgger (Ross, Gordon and Bagnell 2011) trains the policy on every state it has visited so far, each labelled by
the expert, not on the latest batch alone.  Here the training envs label each visited state with PDM-Closed's plan
from it (EXPERT_PLAN_KEY); ``LabelledStates`` keeps every iteration's frames (what the heads read: the frozen
planner's stored outputs, F_BEV's window around the ego among them for a refinement that reads it, with that
label and its validity), the newest ``guidance.aggregate_frames`` of them, one file per iteration under
``<run_dir>/dagger/`` so that ``--resume`` finds the aggregate the run had; and after each PPO update
``fit_heads`` takes ``guidance.fit_steps`` Adam steps of the expert-guidance loss (``ppo_objective.expert_guidance``:
the nearest mode's cross-entropy and the L1 of a mode's refined plan) on minibatches drawn from the whole
aggregate.  The fit's Adam is fresh every iteration (DAgger refits on the
aggregate each round) and its draws are seeded by the run's seed and the iteration, so a resumed run repeats an
uninterrupted one.  With ``guidance.ppo=false`` the loop is DAgger proper on the heads.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from policies.veteranad_actor.keys import PLAN_KEY
from rl_veteranad.common.checkpoint import CheckpointError
from rl_veteranad.common.files import replacing
from rl_veteranad.train.config import PPOConfig
from rl_veteranad.train.ppo_collectors import EXPERT_PLAN_KEY, EXPERT_PLAN_VALID_KEY
from rl_veteranad.train.ppo_objective import expert_guidance, guidance_weight

LABELLED = (PLAN_KEY, EXPERT_PLAN_KEY, EXPERT_PLAN_VALID_KEY)  # what a frame of the aggregate keeps
AGGREGATE_DIR = "dagger"  # under the run directory: iteration_NNNNN.pt, one iteration's labelled frames each
_FILE = re.compile(r"iteration_(\d+)\.pt")


class LabelledStates:
    """The expert-labelled frames of the newest iterations, at most ``capacity`` frames (whole iterations; the
    newest is kept even when it alone holds more), in memory and on disk in ``directory``."""

    def __init__(self, directory: Path, capacity: int):
        self.directory, self.capacity = Path(directory), capacity
        self.parts: dict[int, TensorDict] = {}
        self._joined: TensorDict | None = None  # the parts as one, made at the first draw after a change

    @classmethod
    def open(cls, directory: Path, capacity: int, start_iteration: int) -> LabelledStates:
        """The aggregate of a run that has finished ``start_iteration`` iterations: the files of the iterations
        before it (a file of a later one is from an iteration that did not finish: it is collected again, with
        the same seeds, and overwritten)."""
        states = cls(directory, capacity)
        found = sorted((int(match.group(1)), path) for path in Path(directory).glob("iteration_*.pt")
                       if (match := _FILE.fullmatch(path.name)))
        for iteration, path in found:
            if iteration < start_iteration:
                stored = torch.load(path, map_location="cpu", weights_only=True)
                if missing := [key for key in LABELLED if key not in stored]:
                    raise CheckpointError(f"{path} lacks {missing} (written before the label's validity was "
                                          "kept): start the run afresh in a new run_dir")
                states.parts[iteration] = TensorDict(stored, batch_size=[len(stored[EXPERT_PLAN_KEY])])
        states._drop_oldest()
        return states

    def __len__(self) -> int:
        return sum(part.shape[0] for part in self.parts.values())

    def add(self, iteration: int, batch: TensorDictBase) -> None:
        """A collected batch's frames with their labels, written to disk (atomically) and kept."""
        part = batch.reshape(-1).select(*LABELLED).detach().cpu().clone()
        with replacing(self.directory / f"iteration_{iteration:05d}.pt") as temporary:
            torch.save(part.to_dict(), temporary)
        self.parts[iteration] = part
        self._joined = None
        self._drop_oldest()

    def _drop_oldest(self) -> None:
        while len(self.parts) > 1 and len(self) > self.capacity:
            oldest = min(self.parts)
            del self.parts[oldest]
            (self.directory / f"iteration_{oldest:05d}.pt").unlink(missing_ok=True)

    def sample(self, size: int, generator: torch.Generator) -> TensorDict:
        """``size`` frames drawn uniformly with replacement from the whole aggregate.  The parts are joined once
        per change, not per draw: at 100k frames (700 MB) a join per draw would copy more than the fit computes."""
        if self._joined is None:
            self._joined = torch.cat([self.parts[iteration] for iteration in sorted(self.parts)])
        return self._joined[torch.randint(len(self._joined), (size,), generator=generator)]


def fit_heads(cfg: PPOConfig, learner_actor, parameters: list[torch.nn.Parameter], states: LabelledStates,
              iteration: int, device: torch.device) -> dict[str, float]:
    """``guidance.fit_steps`` Adam steps (fresh, at guidance.fit_lr x the guidance weight) of the guidance loss on
    minibatches of the aggregate; the mean of each loss term over the steps that landed, and the aggregate's size.
    A step with a non-finite loss or gradient is skipped and counted (``dagger_skipped_steps``)."""
    gcfg = cfg.guidance
    lr = gcfg.fit_lr * guidance_weight(gcfg, iteration, cfg.iterations)
    optimizer = torch.optim.Adam(parameters, lr=lr, eps=1e-5)
    generator = torch.Generator().manual_seed(cfg.seed + iteration)
    sums: dict[str, float] = {}
    landed = skipped = 0
    for _ in range(gcfg.fit_steps):
        minibatch = states.sample(gcfg.fit_minibatch_size, generator).to(device)
        terms = expert_guidance(learner_actor.get_dist(minibatch), minibatch[EXPERT_PLAN_KEY],
                                minibatch[EXPERT_PLAN_VALID_KEY], gcfg)
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        norm = torch.nn.utils.clip_grad_norm_(parameters, gcfg.fit_max_grad_norm)
        if not (torch.isfinite(terms["total"]) and torch.isfinite(norm)):
            skipped += 1
            continue
        optimizer.step()
        for name, value in (terms | {"grad_norm": norm}).items():
            sums[name] = sums.get(name, 0.0) + float(value.detach())
        landed += 1
    optimizer.zero_grad(set_to_none=True)
    return ({f"dagger_{name}": value / max(landed, 1) for name, value in sums.items()}
            | {"dagger_frames": len(states), "dagger_lr": lr, "dagger_skipped_steps": skipped})

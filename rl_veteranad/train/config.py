"""The training commands' configs, typed: configs/pretrain.yaml (its ``data`` section is
``rl_veteranad.data.config.DataConfig``) and configs/ppo.yaml; configs/eval.yaml is ``rl_veteranad.eval.config``.

Each file is loaded by ``rl_veteranad.common.config.load_config`` into the dataclass below, with the command
line's ``key.sub=value`` overrides, at start-up: a misspelt key (named with its nearest known key), a value of the
wrong type or outside its range, or an unknown choice fails before any work, with one message.  The model
config (configs/model/*.yaml) is typed the same way by ``rl_veteranad.model.config``, the actor and critic
sections by ``policies.veteranad_actor.config``.  ``env`` sections are open mappings of env-config overrides: the env
checks them against its own config (``envs.scenarios.resolve_env_configs``), also at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from envs.scenarios import Scenario, check_scenarios
from policies.veteranad_actor.config import ActorConfig, CriticConfig
from rl_veteranad.common.config import ConfigError, at_least
from rl_veteranad.common.pools import TIMEOUT_S
from rl_veteranad.data.config import DataConfig

# training.imitation_target -> the frame field the planning losses imitate (envs/recording.py)
IMITATION_TARGETS = {"driven": "future_plan", "planned": "expert_plan"}

PERCEPTION_PARTS = ("image_encoder", "image_to_bev", "agent_decoder")  # what VeteranAD's planning reads
PERCEPTION_MODULES = (*PERCEPTION_PARTS, "bev_head")  # the whole of its perception
FrozenPart = Literal["image_encoder", "image_to_bev", "bev_head", "agent_decoder", "planning"]  # VeteranAD's children


def _check_device(key: str, device: str) -> None:
    if device not in ("auto", "cpu") and not device.startswith("cuda"):
        raise ConfigError(f"{key} must be auto, cpu or cuda[:N], got {device!r}")


# ------------------------------------------------------------------ configs/pretrain.yaml
@dataclass
class AnchorsConfig:
    num_anchors: int               # M
    seed: int                      # KMeans random_state
    n_init: int                    # KMeans restarts

    def __post_init__(self):
        at_least(1, **{"anchors.num_anchors": self.num_anchors, "anchors.n_init": self.n_init})


@dataclass
class TrainingConfig:
    epochs: int
    batch_size: int
    lr: float                      # AdamW, cosine-annealed to 0 after the warmup
    weight_decay: float
    grad_clip: float               # max gradient norm
    seed: int
    threads: int                   # torch CPU threads
    device: str                    # auto | cpu | cuda[:N]
    log_every: int                 # optimizer steps between training-loss log lines
    warmup_steps: int = 100        # optimizer steps of linear learning-rate warmup from 0 before the cosine
    sampling: Literal["shuffle", "balanced"] = "shuffle"  # balanced: each scenario equally often (pretrain.epoch_order)
    imitation_target: Literal["driven", "planned"] = "driven"  # the frame field imitated: IMITATION_TARGETS
    max_non_finite_steps: int = 3  # optimizer steps in a row with a NaN / inf loss or gradient (each skipped) that
                                   # stop the run

    def __post_init__(self):
        at_least(1, **{"training.epochs": self.epochs, "training.batch_size": self.batch_size,
                        "training.threads": self.threads, "training.log_every": self.log_every,
                        "training.max_non_finite_steps": self.max_non_finite_steps})
        at_least(0, **{"training.warmup_steps": self.warmup_steps})
        _check_device("training.device", self.device)


@dataclass
class PretrainConfig:
    run_dir: str
    model: str                     # configs/model/<name>.yaml
    data: DataConfig
    anchors: AnchorsConfig
    training: TrainingConfig

    def __post_init__(self):
        if self.data.train_plan_noise > 0 and self.training.imitation_target == "driven":
            raise ConfigError(f"data.train_plan_noise={self.data.train_plan_noise} perturbs what the expert drives, so "
                              f"its driven future is not a target: set training.imitation_target=planned")


# ------------------------------------------------------------------ configs/ppo.yaml
@dataclass
class RayConfig:
    address: str | None            # null: a local Ray instance; "auto" or "ray://host:10001": a cluster
    num_cpus: int | None           # CPUs of the local instance (null: all)
    cpus_per_worker: float
    memory_gb: float


@dataclass
class CollectorConfig:
    backend: Literal["local", "ray"]
    workers: int
    frames_per_batch: int
    reset_every_iteration: bool
    ray: RayConfig
    timeout_s: float = TIMEOUT_S  # [s] a batch not gathered within this: a worker stopped answering
    restarts: int = 2              # new collectors after a worker died or hung, in a run; past them the run stops
    scenes: bool = True            # with optim.cache_perception: each frame's perceived scene comes with the batch
    envs_per_scenario: int = 1     # envs of each scenario side by side in its worker, planned for in one batch

    def __post_init__(self):
        at_least(1, **{"collector.workers": self.workers, "collector.frames_per_batch": self.frames_per_batch,
                        "collector.timeout_s": self.timeout_s, "collector.envs_per_scenario": self.envs_per_scenario})
        at_least(0, **{"collector.restarts": self.restarts})


@dataclass
class LossConfig:
    gamma: float
    lmbda: float
    clip_epsilon: float
    entropy_coef: float
    critic_coef: float


@dataclass
class OptimConfig:
    lr: float                      # Adam, the actor
    perception_lr: float           # Adam, VeteranAD's perception parts not frozen
    critic_lr: float               # Adam, the critic's value head
    lr_schedule: Literal["linear", "constant"]
    lr_final_fraction: float
    epochs: int                    # passes over each batch
    minibatch_size: int
    max_grad_norm: float           # of each optimizer group's gradient apart (actor, perception, critic)
    critic_warmup_iterations: int  # the first N iterations update only the critic
    critic_warmup_epochs: int      # passes over each batch in those iterations
    frozen: list[FrozenPart]       # VeteranAD's parts that get no gradient (AgentsMLP has none of them)
    cache_perception: bool         # perceive each frame once per batch: the RL gradient stops at the scene
    max_non_finite_steps: int      # optimizer steps in a row with a NaN / inf loss or gradient (each skipped) that
                                   # stop the run
    train: Literal["planning", "heads"] = "planning"  # what the RL gradient trains: the planning and the heads, or
                                   # the heads alone on the frozen planner's stored outputs (ppo_policy.stored_inputs)

    def __post_init__(self):
        at_least(1, **{"optim.epochs": self.epochs, "optim.minibatch_size": self.minibatch_size,
                        "optim.critic_warmup_epochs": self.critic_warmup_epochs,
                        "optim.max_non_finite_steps": self.max_non_finite_steps})
        at_least(0, **{"optim.critic_warmup_iterations": self.critic_warmup_iterations})

    def learning_perception(self) -> list[str]:
        """The parts of VeteranAD's perception (its planning reads them, or the BEV head) that are not frozen."""
        return [part for part in PERCEPTION_MODULES if part not in self.frozen]


@dataclass
class RegularizationConfig:
    kind: Literal["kl", "bc", "none"]  # toward the frozen initial policy
    coef: float


@dataclass
class AuxConfig:
    coef: float                    # weight of the imitation's perception losses on the rollouts' labels (0: off)
    frames: int                    # of each minibatch, the frames the aux losses read

    def __post_init__(self):
        at_least(0, **{"aux.coef": self.coef})
        at_least(1, **{"aux.frames": self.frames})


@dataclass
class GuidanceConfig:
    coef: float                    # weight of the imitation loss toward the expert plan of each visited state (0: off)
    final_fraction: float          # the weight decays linearly to coef * final_fraction over the iterations (DAPG)
    mode_weight: float             # cross-entropy of the mode logits toward the mode that mode_target names
    mode_target: Literal["nearest", "out_of_reach"]  # the mode that cross-entropy credits: the nearest one |
                                   # that one where the driven mode strays across past its refinement's reach, else it
    plan_weight: float             # L1 [m, m, rad] of a mode's mean refined plan to the expert plan
    refined_mode: Literal["nearest", "driven"]  # which mode's plan that L1 pulls: the one nearest the expert plan
                                   # (the imitation's winner-takes-all) | the argmax mode, the one the policy drives
    brake_weight: float            # weight of the frames where the expert brakes beyond that mode's reach (its
                                   # 4 s waypoint under half the mode's, and more than the reach short), the others 1
    ppo: bool                      # false: no clipped surrogate and no entropy bonus: the loop is DAgger
    aggregate_frames: int          # 0: the loss joins each PPO minibatch; > 0: DAgger's aggregate of this many
                                   # newest labelled frames, fitted after each update (ppo_dagger)
    fit_steps: int                 # Adam steps on the aggregate after each update
    fit_minibatch_size: int        # frames drawn from the aggregate per step
    fit_lr: float                  # the fit's Adam step size, times the guidance weight (coef, decaying)
    fit_max_grad_norm: float       # clips the fit's gradient

    def __post_init__(self):
        at_least(0, **{"guidance.coef": self.coef, "guidance.mode_weight": self.mode_weight,
                        "guidance.plan_weight": self.plan_weight, "guidance.aggregate_frames": self.aggregate_frames,
                        "guidance.brake_weight": self.brake_weight})
        at_least(1, **{"guidance.fit_steps": self.fit_steps, "guidance.fit_minibatch_size": self.fit_minibatch_size})
        positive = {"guidance.fit_lr": self.fit_lr, "guidance.fit_max_grad_norm": self.fit_max_grad_norm}
        for name, value in positive.items():
            if value <= 0:
                raise ConfigError(f"{name} must be > 0, got {value}")
        if self.aggregate_frames > 0 and self.coef == 0:
            raise ConfigError(f"guidance.aggregate_frames={self.aggregate_frames} keeps the expert-labelled states, "
                              "but guidance.coef=0 computes no labels: set guidance.coef > 0 (1: the fit at "
                              "guidance.fit_lr), or guidance.aggregate_frames=0")
        if not 0.0 <= self.final_fraction <= 1.0:
            raise ConfigError(f"guidance.final_fraction={self.final_fraction} must lie in [0, 1]")
        if not self.ppo and self.coef == 0:
            raise ConfigError("guidance.ppo=false leaves out the PPO objective, and guidance.coef=0 the expert's: "
                              "nothing would train the actor; set guidance.coef > 0 (DAgger), or guidance.ppo=true")


@dataclass
class PPOEvalConfig:
    every: int                     # iterations between val evaluations (and at the last)
    episodes: int                  # val episodes per scenario
    workers: int                   # processes the val episodes run in (1: in this process)
    perception_episodes: int       # stored expert drives per scenario (val seeds) the perception is measured on
    env: dict                      # env overrides for evaluation only
    best_by: Literal["at_fault_then_pdms", "pdms"]  # the val order best.pt keeps (ppo_val.val_rank)

    def __post_init__(self):
        at_least(1, **{"eval.every": self.every, "eval.episodes": self.episodes, "eval.workers": self.workers})
        at_least(0, **{"eval.perception_episodes": self.perception_episodes})


@dataclass
class PPOConfig:
    actor: ActorConfig
    critic: CriticConfig
    run_dir: str
    model: str                     # configs/model/<name>.yaml
    anchors: str | None            # null: the --init checkpoint's; or a file they must equal
    scenarios: list[Scenario]      # the training mix
    env: dict                      # env-config overrides for training and evaluation
    iterations: int
    seed: int
    threads: int                   # torch CPU threads of the learner
    device: str                    # the learner's: auto | cpu | cuda[:N] (the collectors and val episodes: CPU)
    collector: CollectorConfig
    loss: LossConfig
    optim: OptimConfig
    regularization: RegularizationConfig
    aux: AuxConfig
    guidance: GuidanceConfig
    eval: PPOEvalConfig

    def __post_init__(self):
        check_scenarios("scenarios", self.scenarios)
        at_least(1, iterations=self.iterations, threads=self.threads)
        _check_device("device", self.device)
        learning = self.optim.learning_perception()
        if self.optim.train == "heads" and self.aux.coef > 0:
            raise ConfigError("optim.train=heads freezes the whole planner, its perception included, so the aux "
                              "losses would train nothing: set aux.coef=0, or optim.train=planning")
        if self.aux.coef > 0 and not learning:
            raise ConfigError("aux.coef > 0 trains the perception on the rollouts' labels, but optim.frozen freezes "
                              "all of it: take parts out of optim.frozen (e.g. optim.frozen=[image_encoder]), or "
                              "set aux.coef=0")
        if self.guidance.aggregate_frames > 0 and self.optim.train != "heads":
            raise ConfigError(f"guidance.aggregate_frames={self.guidance.aggregate_frames} keeps each labelled "
                              "frame's stored planner outputs (7 KB of the tiny model's), which only "
                              "optim.train=heads stores; a frame's scene is 640 KB: set optim.train=heads, or "
                              "guidance.aggregate_frames=0 (the guidance in the PPO minibatches)")
        untrained = [part for part in learning if part in PERCEPTION_PARTS]
        if self.optim.train == "planning" and self.optim.cache_perception and untrained and self.aux.coef == 0:
            raise ConfigError(f"optim.cache_perception reuses each frame's perception over the update, so the RL "
                              f"gradient does not reach it and nothing would train {untrained}: add them to "
                              f"optim.frozen, set aux.coef > 0 (the perception then learns from the auxiliary "
                              f"losses alone), or set optim.cache_perception=false")

"""The heads' state in checkpoints: saved without the shared planner, loaded back onto it."""

from __future__ import annotations

from torch import nn
from torchrl.modules import ProbabilisticActor, ValueOperator

from policies.veteranad_actor.actor import actor_params
from policies.veteranad_actor.keys import MODE_RESIDUAL
from rl_veteranad.common.checkpoint import CheckpointError


def heads_state(module: nn.Module) -> dict:
    """A state dict without the shared planner (``model.*``): refinement head, log_std and mode residual, or the
    value head."""
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items() if not k.startswith("model.")}

def policy_state(actor: ProbabilisticActor, critic: ValueOperator) -> dict:
    return {"actor_state": heads_state(actor_params(actor)), "critic_state": heads_state(critic.module)}

def load_heads_state(module: nn.Module, checkpoint: dict, key: str, where: str) -> None:
    """Load a ppo checkpoint's ``actor_state`` (refinement head, log_std, mode residual) or ``critic_state`` (value
    head) into the make_actor / make_critic ``module``; the shared planner (``model.*``) is loaded on its own.  An
    actor_state saved before the mode residual existed loads with the residual at zero."""
    if key not in checkpoint:
        raise CheckpointError(f"{where} lacks {key!r}; it was not written by rl_veteranad.train.ppo")
    try:
        missing, unexpected = module.load_state_dict(checkpoint[key], strict=False)
    except RuntimeError as error:
        raise CheckpointError(f"{where}: its {key} does not fit the actor/critic ({str(error)[:300]}); use the "
                              "actor/critic config it was saved with") from error
    missing = [k for k in missing if not k.startswith("model.")]
    residual = [k for k in missing if k.startswith(MODE_RESIDUAL + ".")]
    if residual and len(residual) == sum(k.startswith(MODE_RESIDUAL + ".") for k in module.state_dict()):
        # saved before the mode residual existed: a zero residual is the policy it saved
        nn.init.zeros_(module.mode_residual.out.weight)
        nn.init.zeros_(module.mode_residual.out.bias)
        missing = [k for k in missing if k not in residual]
    if missing or unexpected:
        raise CheckpointError(f"{where}: its {key} does not fit the actor/critic (missing {missing}, unexpected "
                              f"{unexpected}); use the actor/critic config it was saved with")

def load_policy_state(actor: ProbabilisticActor, critic: ValueOperator, checkpoint: dict,
                      where: str = "the checkpoint") -> None:
    load_heads_state(actor_params(actor), checkpoint, "actor_state", where)
    load_heads_state(critic.module, checkpoint, "critic_state", where)

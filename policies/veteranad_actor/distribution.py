"""AnchoredModeRefinement: one distribution over the packed (mode k, refinement delta) action, and
the mode an expert plan labels (``nearest_modes``)."""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch.distributions import Categorical, Distribution, constraints

from policies.veteranad_actor.keys import PACKED_KEY

_EDGE = 1e-6  # samples are kept |delta| <= (1 - _EDGE) delta_max so atanh stays finite

class ActionError(ValueError):
    """A packed action the distribution cannot evaluate; the message says what is wrong."""

class AnchoredModeRefinement(Distribution):
    """Mode k ~ Categorical(mode_logits), delta = delta_max tanh(u), u ~ N(delta_loc[k], delta_scale).

    mode_logits (..., M); mode_plans P_f (..., M, T, 3); delta_loc mu (..., M, T, 3) in pre-tanh units;
    delta_scale sigma (..., T, 3) or broadcastable; delta_max (3,) or (T, 3).  The event is the packed action
    (1 + T*3,) = [k, delta.flatten()].  With ``with_plan`` the sampling methods return (packed, plan) with
    plan = P_f[k] + delta (..., T, 3), for a torchrl module with two out_keys.
    """

    arg_constraints: ClassVar[dict] = {}
    has_rsample = False

    def __init__(self, mode_logits: torch.Tensor, mode_plans: torch.Tensor, delta_loc: torch.Tensor,
                 delta_scale: torch.Tensor, delta_max: torch.Tensor | list | float = 1.0, with_plan: bool = False,
                 validate_args: bool | None = None):
        M = mode_logits.shape[-1]
        if mode_plans.shape[-3] != M or delta_loc.shape != mode_plans.shape:
            raise ActionError(f"mode_plans {tuple(mode_plans.shape)} and delta_loc {tuple(delta_loc.shape)} must "
                              f"both be (..., M={M}, T, 3) for mode_logits {tuple(mode_logits.shape)}")
        self.mode_logits, self.mode_plans, self.delta_loc = mode_logits, mode_plans, delta_loc
        self.T, self.F = mode_plans.shape[-2:]
        self.delta_scale = delta_scale.expand(mode_logits.shape[:-1] + (self.T, self.F))
        self.delta_max = torch.as_tensor(delta_max, dtype=mode_plans.dtype, device=mode_plans.device).expand(
            self.T, self.F)
        self.with_plan = with_plan
        self.categorical = Categorical(logits=mode_logits)
        super().__init__(batch_shape=mode_logits.shape[:-1], event_shape=torch.Size([1 + self.T * self.F]),
                         validate_args=False)

    @property
    def support(self):
        return constraints.real_vector

    # --- packing
    def pack(self, mode: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        return torch.cat([mode.to(delta.dtype)[..., None], delta.flatten(-2)], dim=-1)

    def unpack(self, packed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """packed (..., 1 + T*3) -> mode (...) long, delta (..., T, 3); refuses a wrong shape, mode or bound."""
        n = 1 + self.T * self.F
        if not isinstance(packed, torch.Tensor) or packed.shape[-1:] != (n,):
            got = tuple(packed.shape) if isinstance(packed, torch.Tensor) else type(packed).__name__
            raise ActionError(f"packed action has shape {got}, expected (..., {n}) = [mode, delta (T={self.T}, "
                              f"{self.F}) flattened]; pass the stored '{PACKED_KEY}', not the executed plan")
        raw_mode, delta = packed[..., 0], packed[..., 1:].unflatten(-1, (self.T, self.F))
        mode = raw_mode.round().long()
        M = self.mode_logits.shape[-1]
        if not torch.equal(mode.to(raw_mode.dtype), raw_mode) or (mode < 0).any() or (mode >= M).any():
            raise ActionError(f"packed action mode index must be an integer in [0, {M}), got values "
                              f"{raw_mode.flatten()[:8].tolist()}")
        if not torch.isfinite(delta).all() or (delta.abs() > self.delta_max).any():
            worst = (delta.abs() / self.delta_max).nan_to_num(float("inf")).max().item()
            raise ActionError(f"packed action delta lies outside the bound +-delta_max={self.delta_max[0].tolist()} "
                              f"(largest |delta| / delta_max = {worst:.3g}); it cannot come from this policy")
        return mode, delta

    def _gather(self, x: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
        """x (..., M, T, 3), mode (...) -> (..., T, 3)."""
        index = mode[..., None, None, None].expand(mode.shape + (1, self.T, self.F))
        return x.expand(mode.shape + x.shape[-3:]).gather(-3, index).squeeze(-3)

    def _output(self, mode: torch.Tensor, delta: torch.Tensor):
        packed = self.pack(mode, delta)
        if not self.with_plan:
            return packed
        return packed, self._gather(self.mode_plans, mode) + delta

    # --- sampling
    def _squash(self, u: torch.Tensor) -> torch.Tensor:
        return self.delta_max * torch.tanh(u).clamp(-1 + _EDGE, 1 - _EDGE)

    @torch.no_grad()
    def sample(self, sample_shape: torch.Size | tuple = ()):
        sample_shape = torch.Size(sample_shape)
        if not (torch.isfinite(self.mode_logits).all() and torch.isfinite(self.delta_loc).all()):
            # a diverged policy: mode 0 unrefined, whose log-prob is NaN, so that the loss reports the divergence
            # (the training loop skips the step) rather than the sampler failing on it; torchrl's PPO loss samples
            # for its entropy exactly when the analytic one is not finite
            mode = torch.zeros(sample_shape + self.batch_shape, dtype=torch.long, device=self.mode_logits.device)
            return self._output(mode, torch.zeros(mode.shape + (self.T, self.F), dtype=self.delta_loc.dtype,
                                                  device=self.delta_loc.device))
        mode = self.categorical.sample(sample_shape)
        loc, scale = self._gather(self.delta_loc, mode), self.delta_scale.expand(mode.shape + (self.T, self.F))
        u = loc + scale * torch.randn_like(loc)
        return self._output(mode, self._squash(u))

    @property
    def deterministic_sample(self):
        """The argmax mode with the mean refinement (delta_max tanh(mu_k))."""
        mode = self.mode_logits.argmax(-1)
        return self._output(mode, self._squash(self._gather(self.delta_loc, mode)).detach())

    @property
    def mode(self):
        return self.deterministic_sample

    def mode_plan(self, mode: torch.Tensor) -> torch.Tensor:
        """Mode k's P_f (..., T, 3), before any refinement."""
        return self._gather(self.mode_plans, mode)

    def reachable(self, mode: torch.Tensor, plan: torch.Tensor, share: float = 1.0) -> torch.Tensor:
        """``plan`` (..., T, 3) moved into the reach of mode k's refinement: within share x delta_max of its P_f
        (detached) on every coordinate; where it already lies within reach, the plan itself."""
        planned = self.mode_plan(mode).detach()
        reach = share * self.delta_max
        return planned + (plan - planned).clamp(-reach, reach)

    def mean_plan(self, mode: torch.Tensor | None = None) -> torch.Tensor:
        """Mode k's plan with the mean refinement, P_f[k] + delta_max tanh(mu_k) (..., T, 3), differentiable in P_f
        and mu (``deterministic_sample`` detaches the refinement): what a BC regularization (the argmax mode, the
        default) and the expert guidance (the mode nearest the expert plan) pull on."""
        mode = self.mode_logits.argmax(-1) if mode is None else mode
        return self._gather(self.mode_plans + self.delta_max * torch.tanh(self.delta_loc), mode)

    @property
    def mean(self):
        return self.deterministic_sample

    # --- densities
    def log_prob(self, value: torch.Tensor, plan: torch.Tensor | None = None) -> torch.Tensor:
        """log p(k) + log p(delta | k) of the STORED packed action; ``plan`` (the executed plan) is ignored."""
        mode, delta = self.unpack(value)
        ratio = (delta / self.delta_max).clamp(-1 + _EDGE, 1 - _EDGE)
        u = torch.atanh(ratio)
        loc = self._gather(self.delta_loc, mode)
        scale = self.delta_scale.expand(mode.shape + (self.T, self.F))
        gaussian = -((u - loc) ** 2) / (2 * scale**2) - scale.log() - 0.5 * math.log(2 * math.pi)
        log_det = torch.log(self.delta_max) + torch.log1p(-ratio**2)  # d delta / du = delta_max (1 - tanh^2)
        return self.categorical.log_prob(mode) + (gaussian - log_det).sum((-2, -1))

    def entropy(self) -> torch.Tensor:
        """H(k) + E_k[H(delta | k)]; the squash term E[log|d delta/du|] is taken at u = mu_k (an estimate)."""
        gaussian = (self.delta_scale.log() + 0.5 * math.log(2 * math.pi * math.e)).sum((-2, -1))
        tanh_mu = torch.tanh(self.delta_loc)
        log_det = (torch.log(self.delta_max) + torch.log1p(-(tanh_mu**2).clamp(max=1 - _EDGE))).sum((-2, -1))
        return self.categorical.entropy() + gaussian + (self.categorical.probs * log_det).sum(-1)

def nearest_modes(mode_plans: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
    """The index (...) of the mode of ``mode_plans`` (..., M, T, 3) whose (x, y) waypoints lie nearest ``plan``'s
    (..., T, 3), on average: the mode an expert plan labels."""
    return torch.linalg.vector_norm(mode_plans[..., :2] - plan[..., None, :, :2], dim=-1).mean(-1).argmin(-1)

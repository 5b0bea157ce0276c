"""Rollouts of a model or a model set over a population of action sequences, in one tensor
loop: one model call per predicted step on ``[K, B*N, 6]``, no loop over candidates or members.

A *model set* is any module with ``num_members = K`` whose ``forward`` maps a shared state
``[N, 6]`` or per-member states ``[K, N, 6]`` and actions ``[N, 2]`` to ``[K, N, 6]`` (the
``Ensemble`` convention); a single model maps ``[N, 6]`` to ``[N, 6]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from torchrl_park import contract as K
from torchrl_park.planning.compiled import eager_step


@dataclass(frozen=True)
class IntervalConfig:
    """Bounded-noise ambiguity for the interval planner (``||delta|| <= epsilon``, l2 or linf)."""

    state_epsilon: float | tuple[float, ...] = 0.0
    """Bound on the additive state noise per step: one number (each box grows by it in every
    dim; sound for l2 and linf) or one per state dim (6; a model's measured error per dim)."""
    action_epsilon: float = 0.0
    """Bound on the additive action noise; the action interval is ``[a - eps, a + eps]``."""

    def __post_init__(self):
        eps = self.state_epsilon
        if isinstance(eps, (list, tuple)):
            if len(eps) != K.STATE_DIM:
                raise ValueError(f"IntervalConfig.state_epsilon needs 1 or {K.STATE_DIM} values, got {len(eps)}")
            object.__setattr__(self, "state_epsilon", tuple(float(e) for e in eps))
        values = self.state_epsilon if isinstance(self.state_epsilon, tuple) else (self.state_epsilon,)
        if not all(math.isfinite(v) and v >= 0 for v in (*values, self.action_epsilon)):
            raise ValueError("IntervalConfig.state_epsilon / action_epsilon must be finite and >= 0")


def num_members(model: nn.Module) -> int:
    """K of a model set (``num_members`` attribute), 0 for a single model."""
    return int(getattr(model, "num_members", 0) or 0)


def rollout_members(model: nn.Module, observation: torch.Tensor, actions: torch.Tensor,
                    step=eager_step) -> torch.Tensor:
    """Predicted states ``[K', B, N, H, 6]`` of ``actions [B, N, H, 2]`` from ``observation [B, 6]``.

    ``K' = num_members`` for a model set (each member rolls out its own trajectory for the
    whole horizon), 1 for a single model. One model call per step on ``[K, B*N, 6]``, made by
    ``step(model, state, action)`` (``planning.compiled``: eager, or the compiled forward), or
    one call for the whole horizon where ``step.rollout`` has one for the model.
    """
    b, n, h, _ = actions.shape
    flat_actions = actions.permute(2, 0, 1, 3).reshape(h, b * n, actions.shape[-1])
    # Step 0 feeds the shared state (a set returns [K, B*N, 6]); later steps feed per-member
    # states [K, B*N, 6] with the shared actions [B*N, 2] (the Ensemble's open-loop convention).
    state = observation[:, None, :].expand(b, n, observation.shape[-1]).reshape(b * n, -1)
    whole = getattr(step, "rollout", None)  # a compiled step may roll a model out in one call
    out = whole(model, state, flat_actions) if whole is not None else None
    if out is None:
        steps = []
        for action_t in flat_actions.unbind(0):
            state = step(model, state, action_t)
            steps.append(state)
        out = torch.stack(steps)  # one copy kernel instead of H indexed writes
    if out.dim() == 3:
        out = out.unsqueeze(1)
    kk = out.shape[1]
    return out.view(h, kk, b, n, -1).permute(1, 2, 3, 0, 4)


def rollout_mean(model: nn.Module, observation: torch.Tensor, actions: torch.Tensor,
                 step=eager_step) -> torch.Tensor:
    """Predicted states ``[1, B, N, H, 6]`` of the *mean model*: for a model set, every step
    feeds the mean of the members' next states back to all of them (one trajectory, the set's
    nominal prediction); a single model rolls out as in ``rollout_members``."""
    if not num_members(model):
        return rollout_members(model, observation, actions, step)
    b, n, h, _ = actions.shape
    flat_actions = actions.permute(2, 0, 1, 3).reshape(h, b * n, actions.shape[-1])
    state = observation[:, None, :].expand(b, n, observation.shape[-1]).reshape(b * n, -1)
    steps = []
    for action_t in flat_actions.unbind(0):
        state = step(model, state, action_t).mean(0)
        steps.append(state)
    return torch.stack(steps).view(h, 1, b, n, -1).permute(1, 2, 3, 0, 4)


def rollout_interval(model: nn.Module, observation: torch.Tensor, actions: torch.Tensor,
                     config: IntervalConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes ``lo, hi [B, N, H, 6]`` containing every member's state under every admissible noise.

    Per step: ``forward_interval`` of the current box and the action interval, hull over
    members, then the box grows by ``state_epsilon``.
    """
    if not hasattr(model, "forward_interval"):
        raise TypeError(f"interval rollouts need a model with forward_interval(); {type(model).__name__} has none")
    b, n, h, _ = actions.shape
    flat_actions = actions.permute(2, 0, 1, 3).reshape(h, b * n, actions.shape[-1])
    lo = observation[:, None, :].expand(b, n, observation.shape[-1]).reshape(b * n, -1)
    hi = lo
    out_lo = observation.new_empty(h, b * n, observation.shape[-1])
    out_hi = torch.empty_like(out_lo)
    members = num_members(model)
    eps = torch.as_tensor(config.state_epsilon, dtype=observation.dtype, device=observation.device)
    for t in range(h):
        a = flat_actions[t]
        nlo, nhi = model.forward_interval(lo, hi, a - config.action_epsilon, a + config.action_epsilon)
        if members and nlo.dim() == lo.dim() + 1:
            nlo, nhi = nlo.amin(dim=0), nhi.amax(dim=0)
        lo = nlo - eps
        hi = nhi + eps
        out_lo[t] = lo
        out_hi[t] = hi
    shape = (h, b, n, -1)
    return out_lo.view(shape).permute(1, 2, 0, 3), out_hi.view(shape).permute(1, 2, 0, 3)


def centre_region(xy: torch.Tensor, dims: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-env ``[B, 2]`` bounds of predicted centres ``xy`` reduced over ``dims``.

    Fast path: plain min/max. A NaN would poison them (and cull every obstacle), so then
    non-finite entries are replaced by 0 first; that only widens the region (still sound).
    """
    lo, hi = _aminmax(xy, dims)
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        lo, hi = _aminmax(xy.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0), dims)
    return lo, hi


def _aminmax(xy: torch.Tensor, dims: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """Min and max of ``xy`` over ``dims`` in one pass over one contiguous block per kept index:
    a reduction over scattered dims (members, candidates and steps of ``[K, B, N, H, 2]``) walks
    the tensor with a stride per dim, ~2x slower for one lot (one such region per CEM iteration)."""
    reduced = sorted(d % xy.dim() for d in dims)
    if xy.dim() - 1 in reduced:
        raise ValueError(f"centre_region keeps the last dim (the coordinates); got dims {dims} of a {xy.dim()}-d tensor")
    kept = [d for d in range(xy.dim()) if d not in reduced]
    flat = xy.permute(*kept[:-1], *reduced, kept[-1]).reshape(*(xy.shape[d] for d in kept[:-1]), -1, xy.shape[kept[-1]])
    return torch.aminmax(flat, dim=-2)



"""What a planner expects to happen, for the logs: predicted states along its chosen plan.

``PlanPreview`` wraps any planner that writes ``plan [*B, H, 2]`` and adds, from the planner's
own model, ``plan_states [*B, H, 6]`` (the nominal, or first member's, prediction),
``candidate_states [*B, K, H, 6]`` (every member of a model set along the same plan: the spread
the robust planners hedge against) and, for the interval planner, the interval hull
``hull_lo``/``hull_hi [*B, H, 6]``. One extra rollout of the chosen plan per decision, outside
the planner's timed call, so ``planning_ms`` still measures planning alone.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_park import contract as K
from torchrl_park.planning.objectives import IntervalLowerBound
from torchrl_park.planning.rollout import (
    IntervalConfig,
    num_members,
    rollout_interval,
    rollout_members,
)


class PlanPreview(TensorDictModuleBase):
    """A planner plus the predictions of its chosen plan (see the module docstring)."""

    def __init__(self, planner: TensorDictModuleBase, hull: bool | None = None):
        super().__init__()
        self.planner = planner
        self.in_keys = list(planner.in_keys)
        objective = getattr(planner, "objective", None)
        self.hull = isinstance(objective, IntervalLowerBound) if hull is None else hull
        self.out_keys = list(planner.out_keys) + [K.PLAN_STATES, K.CANDIDATE_STATES] + (
            [K.HULL_LO, K.HULL_HI] if self.hull else [])

    def keep_rows(self, index):
        self.planner.keep_rows(index)

    def reset(self, *args, **kwargs):
        return self.planner.reset(*args, **kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.planner(tensordict)
        plan = tensordict.get(K.PLAN)
        batch = plan.shape[:-2]
        obs = tensordict.get(K.OBSERVATION).reshape(-1, K.STATE_DIM)
        actions = plan.reshape(obs.shape[0], 1, plan.shape[-2], K.ACTION_DIM).to(obs.dtype)
        model = self.planner.model
        with torch.no_grad():
            states = rollout_members(model, obs, actions)[:, :, 0]  # [K', B, H, 6]
            tensordict.set(K.PLAN_STATES, states[0].reshape(*batch, *states.shape[-2:]))
            members = states.transpose(0, 1)  # [B, K', H, 6]
            tensordict.set(K.CANDIDATE_STATES, members.reshape(*batch, *members.shape[1:]))
            if self.hull:
                config = getattr(getattr(self.planner, "objective", None), "interval", None) or IntervalConfig()
                lo, hi = rollout_interval(model, obs, actions, config)
                tensordict.set(K.HULL_LO, lo[:, 0].reshape(*batch, *lo.shape[-2:]))
                tensordict.set(K.HULL_HI, hi[:, 0].reshape(*batch, *hi.shape[-2:]))
        return tensordict

    @property
    def num_members(self) -> int:
        return num_members(self.planner.model)

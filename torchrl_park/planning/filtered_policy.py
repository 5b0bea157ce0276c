"""Any policy, fed the grey-box car's filtered state where the observations are noisy.

Why: a classical planner that replans when the car leaves its path by more than a threshold
(``rs+tracker``: 0.3 m) replans at every decision once the observation noise is of that size,
and a tracker steering at a noisy pose weaves. The fix a user reaches for first is a state
estimator in front of it. ``FilteredObservationPolicy`` is that estimator, the same one the
robust-adaptive planner plans from (``AdaptiveCarSet``: the car's set learnt online, and where
consecutive innovations show observation noise the extended Kalman filter of
``planning.state_filter``); without observation noise it hands the policy the observation
itself, bit for bit.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_park import contract as K
from torchrl_park.models.greybox import GreyBoxFit
from torchrl_park.planning.adaptive import AdaptiveCarSet
from torchrl_park.planning.base import PlannerBase

__all__ = ["FilteredObservationPolicy"]


class FilteredObservationPolicy(TensorDictModuleBase):
    """``policy`` on ``AdaptiveCarSet.filtered`` observations (rows restart with each episode).

    ``set_options`` go to ``AdaptiveCarSet`` (default: the robust-adaptive planner's estimator,
    ``prior_weight=0``, ``recentre``, ``online_noise`` and ``filter_state`` on). The wrapped
    policy's outputs are written into the input TensorDict; its observation entry stays the one
    the env gave.
    """

    def __init__(self, policy: TensorDictModuleBase, prior: GreyBoxFit, **set_options):
        super().__init__()
        if not isinstance(policy, TensorDictModuleBase):
            raise TypeError(f"policy must be a TensorDictModuleBase, got {type(policy).__name__}")
        if not isinstance(prior, GreyBoxFit):
            raise TypeError(f"prior must be a GreyBoxFit (fit_greybox), got {type(prior).__name__}")
        options = {"prior_weight": 0.0, "recentre": True, "online_noise": True, "filter_state": True}
        options.update(set_options)
        AdaptiveCarSet(prior, 1, **options)  # validates the options now, not at the first step
        self.policy, self.prior, self.set_options = policy, prior, options
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        self.adaptive: AdaptiveCarSet | None = None
        self._clear()

    def _clear(self) -> None:
        self._last_obs = self._last_goal = self._last_action = None

    def reset(self, seed: int | None = None) -> None:
        """Forget every row and reset the wrapped policy (``seed`` is accepted and unused: the
        filter draws nothing)."""
        if hasattr(self.policy, "reset"):
            self.policy.reset()
        self.adaptive = None
        self._clear()

    def keep_rows(self, index) -> None:
        """Keep rows ``index`` only (finished episodes dropped), here and in the wrapped policy."""
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        if hasattr(self.policy, "keep_rows"):
            self.policy.keep_rows(index)
        if self.adaptive is not None:
            self.adaptive.keep_rows(index)
        for name in ("_last_obs", "_last_goal", "_last_action"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, value[index])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs_t, goal_t = K.observation_and_goal(tensordict)
        obs = obs_t.detach().reshape(-1, K.STATE_DIM).cpu().to(torch.float64)
        goal = goal_t.detach().reshape(-1, K.STATE_DIM).cpu().to(torch.float64)
        b = obs.shape[0]
        fresh = self.adaptive is None or self.adaptive.batch_size != b or self._last_obs is None \
            or self._last_obs.shape[0] != b or self._last_action is None
        if fresh:
            self.adaptive = AdaptiveCarSet(self.prior, b, **self.set_options)
        else:
            starts = PlannerBase._episode_starts(tensordict, b) | ((self._last_goal - goal).abs().amax(-1) > 1e-6)
            self.adaptive.advance(self._last_obs, self._last_action, obs, starts)
        self._last_obs, self._last_goal = obs.clone(), goal.clone()
        filtered = self.adaptive.filtered(obs).to(obs_t.dtype).to(obs_t.device).reshape(obs_t.shape)
        inner = tensordict.clone(recurse=False)
        inner.set(K.OBSERVATION, filtered)
        out = self.policy(inner)
        for key in self.out_keys:
            if key in out.keys(include_nested=True):
                tensordict.set(key, out.get(key))
        action = tensordict.get(K.ACTION).detach().reshape(-1, K.ACTION_DIM).cpu().to(torch.float64)
        self._last_action = action.clamp(-1.0, 1.0)
        return tensordict

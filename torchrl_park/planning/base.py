"""What every planner shares: the contract keys in and out, batch flattening, timing, the
per-episode cost-to-go tables, the fallback when no candidate is finite, and new-episode
detection (``is_init`` / ``step_count == 0``).

Every planner reads ``observation, desired_goal, obstacles, obstacles_mask`` (``[*B, ...]``;
``goal_slot`` when present) and writes ``action [*B, 2]``, ``plan [*B, H, 2]``,
``planning_ms [*B, 1]`` and ``planner_fallback [*B, 1]``: a drop-in policy for ``env.rollout``
and TorchRL collectors.
"""

from __future__ import annotations

import math
import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_park import contract as K
from torchrl_park.models.bicycle import speed_from_observation
from torchrl_park.planning.compiled import compile_backend, score_functions, step_function
from torchrl_park.planning.cost import CostConfig
from torchrl_park.planning.cost_to_go import CostToGo
from torchrl_park.planning.fallback import PARKING_ENV_STOP_GAIN, BrakePolicy


class PlannerBase(TensorDictModuleBase):
    """Key handling, batch flattening, timing, the cost-to-go tables and the fallback shared by
    every planner; a subclass implements ``_plan``."""

    def __init__(self, model: nn.Module, cost: CostConfig | None, device, fallback: BrakePolicy | None,
                 compile=False):
        super().__init__()
        self.rollout_compile = compile_backend(compile)
        """``torch.compile`` backend of the rollouts' per-step model call, None = eager (see
        ``planning.compiled``; not ``compile``, which is ``nn.Module``'s method)."""
        self.model_step = step_function(self.rollout_compile)
        scores = score_functions(self.rollout_compile)  # the objectives score through these
        self.trajectory_score, self.safe_nominal_score = scores["trajectory_score"], scores["safe_nominal_score"]
        self.member_crashes = scores["member_crashes"]
        self.in_keys = [K.OBSERVATION, K.DESIRED_GOAL, K.OBSTACLES, K.OBSTACLES_MASK]
        self.out_keys = [K.ACTION, K.PLAN, K.PLANNING_MS, K.PLANNER_FALLBACK, K.PLANNER_NO_SAFE_PLAN]
        self._no_safe_plan: torch.Tensor | None = None  # [B] set by ``_plan`` where it can tell
        self.model = model
        self.cost = cost or CostConfig()
        self.device = torch.device(device)
        self.fallback = fallback or BrakePolicy(PARKING_ENV_STOP_GAIN)
        self.cost_to_go: CostToGo | None = None
        self._cost_to_go_active = False
        if self.cost.cost_to_go_weight > 0:
            self.cost_to_go = CostToGo(self.cost.cost_to_go, car_length=self.cost.car_length,
                                       car_width=self.cost.car_width, device=self.device,
                                       compile=self.rollout_compile)

    def _terminal_cost(self, states: torch.Tensor) -> torch.Tensor | None:
        """Cost-to-go of ``states [..., B, X, 6]`` (env batch at dim -3) -> ``[..., B, X]``; None when off."""
        if self.cost_to_go is None or not self._cost_to_go_active:
            return None
        moved = states.movedim(-3, 0)
        value = self.cost_to_go.lookup(moved, speed_from_observation(moved))
        return value.movedim(0, -2)

    def _lattice_wheelbase(self, obs: torch.Tensor, goal: torch.Tensor, new_episode: torch.Tensor):
        """Per-row wheelbase ``[B]`` of the cost-to-go's lattice car, or None (its config's);
        a planner that learns the car overrides it."""
        return None

    def _lattice_margin_growth(self, obs: torch.Tensor, goal: torch.Tensor, new_episode: torch.Tensor):
        """Per-row metres ``[B]`` added to the lattice footprint's margins, or None (none); a
        planner whose collision margin grows overrides it."""
        return None

    def reset(self) -> None:
        """Forget any state carried between decisions (warm starts)."""

    def keep_rows(self, index: torch.Tensor) -> None:
        """Keep the state carried for batch rows ``index`` only, in that order: the caller will
        pass just those rows from now on (``evaluate_policy`` drops finished episodes)."""
        if self.cost_to_go is not None:
            self.cost_to_go.keep_rows(index)

    def _plan(self, obs, goal, obstacles, mask, new_episode) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``plan [B, H, 2]`` and ``ok [B]`` (False where no finite candidate was found)."""
        raise NotImplementedError

    def _read_inputs(self, tensordict: TensorDictBase):
        """The checked, flattened inputs: ``batch``, ``flat``, ``obs [F, 6]``, ``goal [F, 6]``,
        ``obstacles [F, M, 6]`` and ``mask [F, M]`` (both None on open road)."""
        obs = tensordict.get(K.OBSERVATION)
        if obs.shape[-1] != K.STATE_DIM:
            raise ValueError(f"{K.OBSERVATION!r} must have last dim {K.STATE_DIM}, got {tuple(obs.shape)}")
        batch = obs.shape[:-1]
        flat = int(math.prod(batch))
        obs = obs.reshape(flat, K.STATE_DIM).to(self.device)
        goal = tensordict.get(K.DESIRED_GOAL, None)
        if goal is None:
            raise ValueError(f"planner input is missing {K.DESIRED_GOAL!r}")
        goal = goal.reshape(flat, K.STATE_DIM).to(self.device, obs.dtype)
        obstacles = tensordict.get(K.OBSTACLES, None)
        mask = tensordict.get(K.OBSTACLES_MASK, None)
        if obstacles is not None:
            obstacles = obstacles.reshape(flat, -1, K.BOX_DIM).to(self.device, obs.dtype)
            mask = (torch.ones(obstacles.shape[:2], dtype=torch.bool, device=self.device) if mask is None
                    else mask.reshape(flat, -1).to(self.device, torch.bool))
            bad = mask & ~torch.isfinite(obstacles).all(-1)
            if bool(bad.any()):  # a real obstacle the collision test could not see: refuse, never skip
                row, index = (int(i) for i in bad.nonzero()[0])
                raise ValueError(f"{K.OBSTACLES!r} has {int(bad.sum())} real (masked-in) row(s) with NaN/inf, "
                                 f"the first at batch row {row}, obstacle {index}: {obstacles[row, index].tolist()}")
        return batch, flat, obs, goal, obstacles, mask

    def _update_cost_to_go(self, tensordict, flat, obs, goal, obstacles, mask, new_episode) -> torch.Tensor:
        slot = tensordict.get(K.GOAL_SLOT, None)
        slot = None if slot is None else slot.reshape(flat, K.BOX_DIM).to(self.device, obs.dtype)
        with torch.inference_mode():
            return self.cost_to_go.update(goal, obstacles, mask, slot,
                                          wheelbase=self._lattice_wheelbase(obs, goal, new_episode),
                                          margin_growth=self._lattice_margin_growth(obs, goal, new_episode))

    def prepare(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """Build the cost-to-go tables for ``tensordict``'s goals and obstacles (a reset's
        output) now, as the next decision would, so that decision only plans. Returns the
        ``[B]`` rows whose tables were built, or None where nothing needs a table (no
        cost-to-go, or no obstacles: open road). Plans are unchanged by it (a test says so).
        Why: on ``parallel`` the 0.25 m lattice takes ~2.75 s of one core to build, in the
        episode's first decision, which a car that must not wait pays before it starts."""
        _, flat, obs, goal, obstacles, mask = self._read_inputs(tensordict)
        if self.cost_to_go is None or obstacles is None:
            return None
        return self._update_cost_to_go(tensordict, flat, obs, goal, obstacles, mask,
                                       self._episode_starts(tensordict, flat))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        start = time.perf_counter()
        batch, flat, obs, goal, obstacles, mask = self._read_inputs(tensordict)
        new_episode = self._episode_starts(tensordict, flat)
        # Open road (no obstacles key, as highway-env's parking-v0): the plain goal reward; the
        # lattice's full-lock arcs would only make small lateral corrections look expensive.
        self._cost_to_go_active = self.cost_to_go is not None and obstacles is not None
        if self._cost_to_go_active:
            self._update_cost_to_go(tensordict, flat, obs, goal, obstacles, mask, new_episode)
        # inference_mode skips autograd bookkeeping on the many small ops of a decision; the
        # outputs are cloned out of it so callers may modify them in place.
        self._no_safe_plan = None
        with torch.inference_mode():
            plan, ok = self._plan(obs, goal, obstacles, mask, new_episode)
            action = torch.where(ok[:, None], plan[:, 0], self.fallback.action(obs))
            plan = torch.where(ok[:, None, None], plan, action[:, None, :].expand_as(plan))
        action, plan, ok = action.clone(), plan.clone(), ok.clone()
        elapsed = (time.perf_counter() - start) * 1e3
        out_device = tensordict.device or self.device
        tensordict.set(K.ACTION, action.reshape(*batch, K.ACTION_DIM).to(out_device, torch.float32))
        tensordict.set(K.PLAN, plan.reshape(*batch, plan.shape[-2], K.ACTION_DIM).to(out_device, torch.float32))
        tensordict.set(K.PLANNING_MS, torch.full((*batch, 1), elapsed, device=out_device))
        tensordict.set(K.PLANNER_FALLBACK, (~ok).reshape(*batch, 1).to(out_device))
        no_safe = self._no_safe_plan if self._no_safe_plan is not None else torch.zeros_like(ok)
        tensordict.set(K.PLANNER_NO_SAFE_PLAN, no_safe.reshape(*batch, 1).to(out_device))
        return tensordict

    @staticmethod
    def _episode_starts(tensordict: TensorDictBase, flat: int) -> torch.Tensor:
        starts = torch.zeros(flat, dtype=torch.bool)
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            starts |= is_init.reshape(flat, -1).any(-1).cpu()
        step_count = tensordict.get("step_count", None)
        if step_count is not None:
            starts |= (step_count.reshape(flat, -1) == 0).any(-1).cpu()
        return starts

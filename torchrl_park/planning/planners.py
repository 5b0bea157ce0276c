"""Model-predictive planners as TensorDict modules: nominal / improved CEM, robust CEM over a
model set, the interval-hull lower bound, and DROP (Leurent et al. 2019).

Every planner reads ``observation, desired_goal, obstacles, obstacles_mask`` (``[*B, ...]``)
and writes ``action [*B, 2]``, ``plan [*B, H, 2]`` (the chosen action sequence),
``planning_ms [*B, 1]`` and ``planner_fallback [*B, 1]``, so it is a drop-in policy for
``env.rollout`` and TorchRL collectors.

Cost-to-go: when the cost's ``cost_to_go_weight > 0`` (default) and the input carries
``obstacles``, each planner keeps a :class:`~torchrl_park.planning.cost_to_go.CostToGo` table
per env-batch element (recomputed only when that element's goal / obstacles / ``goal_slot``
change, i.e. once per episode) and scores the last predicted state by it: CEM and robust CEM
per member (the robust score is still the whole-trajectory min), the interval planner at the
centre of the last box (a heuristic steer; the bound itself is unchanged), DROP as a [0, 1]
progress reward mixed into every edge reward (so its optimistic bound stays valid).

Speed: the hot loop calls the model's tensor ``forward`` once per predicted step on the whole
population (``[K, B * N, 6]`` for a K-member set), and scores all candidates, members and steps
with one batched cost call; there is no TensorDict and no Python loop over candidates or
members inside a decision.

Warm start (improved CEM): the shifted previous plan of each env-batch element is the next
initial mean. It is dropped for an element when a new episode is detected, i.e. when the input
carries ``is_init`` (TorchRL's ``InitTracker``) set, or ``step_count`` (``StepCounter``) equal to
0, or a ``desired_goal`` different from the previous call's, or the batch shape changed; call
``reset()`` to drop all of it explicitly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_park import contract as K
from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.bicycle import speed_from_observation
from torchrl_park.planning.cost import (
    CostConfig,
    collides,
    cull_obstacles,
    footprint_reach,
    goal_reward,
    interval_trajectory_return,
    trajectory_return,
)
from torchrl_park.planning.cost_to_go import CostToGo

DROP_COST_TO_GO_SCALE = 40.0
"""DROP maps the cost-to-go to a [0, 1] progress reward ``1 - min(V, scale) / scale`` (metres)."""
DROP_COST_TO_GO_MIX = 0.5
"""Share of that progress reward in DROP's per-step reward (when the cost-to-go is on)."""
PLAN = "plan"
PLANNING_MS = "planning_ms"
PLANNER_FALLBACK = "planner_fallback"


# --------------------------------------------------------------------------------------------
# configs


@dataclass(frozen=True)
class CEMConfig:
    """Cross-entropy method settings. ``notebook()`` is the highway-env baseline, ``improved()`` ours."""

    horizon: int = 10
    """Predicted steps per candidate (H)."""
    population: int = 100
    """Candidates sampled per iteration (N)."""
    top_k: int = 10
    """Elites refitted per iteration; >= 2 so the elite std is defined."""
    iterations: int = 5
    """Sample-score-refit rounds per decision."""
    init_std: float = 1.0
    """Std of the sampling distribution at an episode start (mean 0)."""
    min_std: float = 0.0
    """Floor on the std after each refit (keeps exploring; 0 = none, as in the notebook)."""
    momentum: float = 0.0
    """Weight of the old mean/std in each refit (0 = replace, as in the notebook)."""
    warm_start: bool = False
    """Start from the previous plan shifted by one step instead of mean 0."""
    warm_start_std: float = 0.5
    """Initial std when warm-started."""
    noise_beta: float = 0.0
    """Power-law exponent of the sampling noise over time (iCEM; 0 = white, 2 = smooth)."""
    action_repeat: int = 1
    """Each sampled noise value is held for this many steps (coarser, smoother search)."""
    keep_elites: bool = False
    """Re-inject the current mean and best-so-far plan as candidates each iteration (iCEM)."""
    return_best: bool = False
    """Act on the best candidate seen (True) or on the final mean (False, notebook)."""
    seed: int = 0
    """Seed of the planner's own generator (same seed, same actions)."""

    def __post_init__(self):
        for name in ("horizon", "population", "iterations", "action_repeat"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CEMConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.top_k < 2:
            raise ValueError(
                f"CEMConfig.top_k must be >= 2 (the std of a single elite is undefined / zero), got {self.top_k}"
            )
        if self.top_k > self.population:
            raise ValueError(f"CEMConfig.top_k ({self.top_k}) must be <= population ({self.population})")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"CEMConfig.momentum must be in [0, 1), got {self.momentum}")
        if self.init_std <= 0 or self.warm_start_std <= 0 or self.min_std < 0:
            raise ValueError("CEMConfig.init_std / warm_start_std must be > 0 and min_std >= 0")
        if not math.isfinite(self.noise_beta) or self.noise_beta < 0:
            raise ValueError(f"CEMConfig.noise_beta must be finite and >= 0, got {self.noise_beta}")

    @classmethod
    def notebook(cls, **overrides) -> CEMConfig:
        """highway-env's ``parking_model_based.ipynb`` ``cem_planner`` defaults, exactly:
        horizon 5, population 100, selection (top_k) 10, iterations 5, N(0, 1) restart every
        decision, elite std with ``unbiased=False``, act on the final mean's first action,
        undiscounted sum of rewards."""
        return replace(cls(horizon=5, population=100, top_k=10, iterations=5), **overrides)

    @classmethod
    def improved(cls, **overrides) -> CEMConfig:
        """Our default: a 4 s look-ahead searched in 0.4 s knots (action repeat 4), warm start,
        std floor, momentum, coloured noise, elites kept, act on the best candidate.

        The long horizon matters more than anything else on ParkingEnv: with the notebook's
        0.5 s look-ahead the car lines up with the slot but stalls beside it (a lateral offset
        is a local minimum of the goal reward over a short horizon)."""
        base = cls(horizon=40, population=100, top_k=10, iterations=3, init_std=1.0,
                   min_std=0.05, momentum=0.1, warm_start=True, warm_start_std=0.5,
                   noise_beta=2.0, action_repeat=4, keep_elites=True, return_best=True)
        return replace(base, **overrides)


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


@dataclass(frozen=True)
class DROPConfig:
    """Deterministic robust optimistic planning over a discrete action grid."""

    accelerations: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Acceleration values of the grid (each in [-1, 1])."""
    steerings: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Steering values of the grid (each in [-1, 1])."""
    budget: int = 64
    """Leaf expansions per decision."""
    leaves_per_call: int = 8
    """Leaves expanded together in one batched model call."""
    gamma: float = 0.9
    """Discount; the optimistic bound is ``u + gamma^d / (1 - gamma)``."""
    action_repeat: int = 2
    """Env steps per tree edge (the action is held; the edge reward is the mean over them)."""
    plan_length: int = 10
    """Length of the ``plan`` output (the best path, padded with zeros)."""

    def __post_init__(self):
        values = tuple(self.accelerations) + tuple(self.steerings)
        if not self.accelerations or not self.steerings or any(abs(v) > 1 for v in values):
            raise ValueError("DROPConfig.accelerations / steerings must be non-empty values in [-1, 1]")
        for name in ("budget", "leaves_per_call", "action_repeat", "plan_length"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DROPConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma < 1:
            raise ValueError(f"DROPConfig.gamma must be in (0, 1), got {self.gamma}")


# --------------------------------------------------------------------------------------------
# helpers


def safe_action(observation: torch.Tensor, dynamics: CarDynamics | None = None, dt: float = 0.1) -> torch.Tensor:
    """Brake towards standstill with the wheels straight: the fallback when no plan is finite."""
    dynamics = dynamics or CarDynamics()
    obs = torch.nan_to_num(observation, nan=0.0, posinf=0.0, neginf=0.0)
    speed = speed_from_observation(obs)
    accel = (-speed / (dynamics.max_acceleration * dt)).clamp(-1.0, 1.0)
    return torch.stack([accel, torch.zeros_like(accel)], dim=-1)


def powerlaw_noise(shape: tuple[int, ...], steps: int, beta: float, generator: torch.Generator,
                   device=None, dtype=torch.float32) -> torch.Tensor:
    """Gaussian noise ``[*shape, steps]`` with power spectrum ``1/f^beta``, unit variance (iCEM).

    Same construction as the ``colorednoise`` package used by Pinneri et al. 2020 (shape white
    complex noise in the frequency domain, transform back), normalised by the exact variance.
    """
    if beta == 0:
        return torch.randn(*shape, steps, generator=generator, device=device, dtype=dtype)
    freqs = torch.fft.rfftfreq(steps, device=device, dtype=torch.float64)
    freqs[0] = 1.0 / steps
    scales = freqs.pow(-beta / 2.0)
    # Exact variance of the irfft output (DC and, for even lengths, Nyquist are real, scaled by
    # sqrt 2; every other bin counts twice), so the result has unit variance.
    weight = torch.full_like(scales, 4.0)
    weight[0] = 2.0
    if steps % 2 == 0:
        weight[-1] = 2.0
    sigma = torch.sqrt((weight * scales * scales).sum()) / steps
    real = torch.randn(*shape, freqs.numel(), generator=generator, device=device, dtype=torch.float64)
    imag = torch.randn(*shape, freqs.numel(), generator=generator, device=device, dtype=torch.float64)
    real = real * scales
    imag = imag * scales
    if steps % 2 == 0:
        imag[..., -1] = 0.0
        real[..., -1] = real[..., -1] * math.sqrt(2.0)
    imag[..., 0] = 0.0
    real[..., 0] = real[..., 0] * math.sqrt(2.0)
    noise = torch.fft.irfft(torch.complex(real, imag), n=steps) / sigma
    return noise.to(dtype)


def num_members(model: nn.Module) -> int:
    """K of a model set (``num_members`` attribute), 0 for a single model."""
    return int(getattr(model, "num_members", 0) or 0)


def rollout_members(model: nn.Module, observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Predicted states ``[K', B, N, H, 6]`` of ``actions [B, N, H, 2]`` from ``observation [B, 6]``.

    ``K' = num_members`` for a model set (each member rolls out its own trajectory for the
    whole horizon), 1 for a single model. One model call per step on ``[K, B*N, 6]``.
    """
    b, n, h, _ = actions.shape
    flat_actions = actions.permute(2, 0, 1, 3).reshape(h, b * n, actions.shape[-1])
    # Step 0 feeds the shared state (a set returns [K, B*N, 6]); later steps feed per-member
    # states [K, B*N, 6] with the shared actions [B*N, 2] (the Ensemble's open-loop convention).
    state = observation[:, None, :].expand(b, n, observation.shape[-1]).reshape(b * n, -1)
    steps = []
    for action_t in flat_actions.unbind(0):
        state = model(state, action_t)
        steps.append(state)
    out = torch.stack(steps)  # one copy kernel instead of H indexed writes
    if out.dim() == 3:
        out = out.unsqueeze(1)
    kk = out.shape[1]
    return out.view(h, kk, b, n, -1).permute(1, 2, 3, 0, 4)


def rollout_interval(model: nn.Module, observation: torch.Tensor, actions: torch.Tensor,
                     config: IntervalConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes ``lo, hi [B, N, H, 6]`` containing every member's state under every admissible noise.

    Per step: ``forward_interval`` of the current box and the action interval, hull over
    members, then the box grows by ``state_epsilon``.
    """
    if not hasattr(model, "forward_interval"):
        raise TypeError(f"IntervalPlanner needs a model with forward_interval(); {type(model).__name__} has none")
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


# --------------------------------------------------------------------------------------------
# base module


class _PlannerBase(TensorDictModuleBase):
    """Key handling, batch flattening, timing and the fallback flag shared by all planners."""

    def __init__(self, model: nn.Module, cost: CostConfig | None, device, dynamics: CarDynamics | None):
        super().__init__()
        self.in_keys = [K.OBSERVATION, K.DESIRED_GOAL, K.OBSTACLES, K.OBSTACLES_MASK]
        self.out_keys = [K.ACTION, PLAN, PLANNING_MS, PLANNER_FALLBACK]
        self.model = model
        self.cost = cost or CostConfig()
        self.device = torch.device(device)
        self.dynamics = dynamics or CarDynamics()
        self.cost_to_go: CostToGo | None = None
        self._cost_to_go_active = False
        if self.cost.cost_to_go_weight > 0:
            self.cost_to_go = CostToGo(self.cost.cost_to_go, car_length=self.cost.car_length,
                                       car_width=self.cost.car_width, device=self.device)

    def _terminal_cost(self, states: torch.Tensor) -> torch.Tensor | None:
        """Cost-to-go of ``states [..., B, X, 6]`` (env batch at dim -3) -> ``[..., B, X]``; None when off."""
        if self.cost_to_go is None or not self._cost_to_go_active:
            return None
        moved = states.movedim(-3, 0)
        value = self.cost_to_go.lookup(moved, speed_from_observation(moved))
        return value.movedim(0, -2)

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

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        start = time.perf_counter()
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
        new_episode = self._episode_starts(tensordict, flat)
        # Open road (no obstacles key, as highway-env's parking-v0): the plain goal reward; the
        # lattice's full-lock arcs would only make small lateral corrections look expensive.
        self._cost_to_go_active = self.cost_to_go is not None and obstacles is not None
        if self._cost_to_go_active:
            slot = tensordict.get(K.GOAL_SLOT, None)
            slot = None if slot is None else slot.reshape(flat, K.BOX_DIM).to(self.device, obs.dtype)
            with torch.inference_mode():
                self.cost_to_go.update(goal, obstacles, mask, slot)
        # inference_mode skips autograd bookkeeping on the many small ops of a decision; the
        # outputs are cloned out of it so callers may modify them in place.
        with torch.inference_mode():
            plan, ok = self._plan(obs, goal, obstacles, mask, new_episode)
            action = torch.where(ok[:, None], plan[:, 0], safe_action(obs, self.dynamics))
            plan = torch.where(ok[:, None, None], plan, action[:, None, :].expand_as(plan))
        action, plan, ok = action.clone(), plan.clone(), ok.clone()
        elapsed = (time.perf_counter() - start) * 1e3
        out_device = tensordict.device or self.device
        tensordict.set(K.ACTION, action.reshape(*batch, K.ACTION_DIM).to(out_device, torch.float32))
        tensordict.set(PLAN, plan.reshape(*batch, plan.shape[-2], K.ACTION_DIM).to(out_device, torch.float32))
        tensordict.set(PLANNING_MS, torch.full((*batch, 1), elapsed, device=out_device))
        tensordict.set(PLANNER_FALLBACK, (~ok).reshape(*batch, 1).to(out_device))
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


# --------------------------------------------------------------------------------------------
# CEM family


class CEMPlanner(_PlannerBase):
    """CEM on a single world model (nominal). ``CEMConfig.notebook()`` is the highway-env baseline.

    Args:
        model: ``forward(observation [..., 6], action [..., 2]) -> next observation``.
        config: :class:`CEMConfig`.
        cost: :class:`CostConfig` (reward weights, discount, collision).
        device: where planning runs.
    """

    def __init__(self, model: nn.Module, config: CEMConfig | None = None, cost: CostConfig | None = None,
                 device="cpu", dynamics: CarDynamics | None = None):
        super().__init__(model, cost, device, dynamics)
        self.config = config or CEMConfig.improved()
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(self.config.seed)
        self._prev_plan: torch.Tensor | None = None
        self._prev_goal: torch.Tensor | None = None

    def reset(self, seed: int | None = None) -> None:
        """Drop every warm start; with ``seed``, also re-seed the sampling generator."""
        self._prev_plan = None
        self._prev_goal = None
        if seed is not None:
            self._generator.manual_seed(int(seed))

    def keep_rows(self, index: torch.Tensor) -> None:
        super().keep_rows(index)
        if self._prev_plan is not None:
            self._prev_plan = self._prev_plan[index.to(self._prev_plan.device)]
            self._prev_goal = self._prev_goal[index.to(self._prev_goal.device)]

    # scoring hook: [B, N, H, 2] actions -> [B, N] scores (higher is better)
    def _score(self, obs, goal, obstacles, mask, actions) -> torch.Tensor:
        states = rollout_members(self.model, obs, actions)  # [K', B, N, H, 6]
        if obstacles is not None and self.cost.collision:
            obstacles, mask = cull_obstacles(*centre_region(states[..., :2], (0, 2, 3)),
                                             footprint_reach(self.cost), obstacles, mask)
        terminal = self._terminal_cost(states[..., -1, :])  # [K', B, N]
        returns = trajectory_return(states, goal[:, None, :], _unsq(obstacles), _unsq(mask), self.cost,
                                    terminal_cost=terminal)
        return returns.amin(dim=0)

    def _initial_distribution(self, obs, goal, new_episode):
        cfg = self.config
        b = obs.shape[0]
        mean = obs.new_zeros(b, cfg.horizon, K.ACTION_DIM)
        std = torch.full_like(mean, cfg.init_std)
        if not cfg.warm_start:
            return mean, std
        prev = self._prev_plan
        if prev is None or prev.shape[0] != b or prev.shape[1] != cfg.horizon:
            return mean, std
        same_goal = (self._prev_goal - goal).abs().amax(-1) <= 1e-6
        keep = (~new_episode.to(obs.device)) & same_goal
        shifted = torch.cat([prev[:, 1:], prev[:, -1:]], dim=1)
        mean = torch.where(keep[:, None, None], shifted, mean)
        std = torch.where(keep[:, None, None], torch.full_like(std, cfg.warm_start_std), std)
        return mean, std

    def _noise(self, b: int) -> torch.Tensor:
        cfg = self.config
        knots = -(-cfg.horizon // cfg.action_repeat)
        noise = powerlaw_noise((b, cfg.population, K.ACTION_DIM), knots, cfg.noise_beta,
                               self._generator, device=self.device)
        noise = noise.transpose(-1, -2)  # [B, N, knots, 2]
        if cfg.action_repeat > 1:
            noise = noise.repeat_interleave(cfg.action_repeat, dim=2)[:, :, : cfg.horizon]
        return noise

    def _plan(self, obs, goal, obstacles, mask, new_episode):
        cfg = self.config
        b, h = obs.shape[0], cfg.horizon
        mean, std = self._initial_distribution(obs, goal, new_episode)
        best_plan = mean.clone()
        best_score = obs.new_full((b,), -math.inf)
        idx_shape = (b, cfg.top_k, h, K.ACTION_DIM)
        for iteration in range(cfg.iterations):
            noise = self._noise(b).to(obs.dtype)
            actions = (mean[:, None] + std[:, None] * noise).clamp_(-1.0, 1.0)
            if cfg.keep_elites:
                actions[:, 0] = mean.clamp(-1.0, 1.0)
                if iteration > 0:
                    actions[:, 1] = best_plan
            scores = self._score(obs, goal, obstacles, mask, actions)
            scores = torch.where(torch.isnan(scores), torch.full_like(scores, -math.inf), scores)
            top_scores, top_idx = scores.topk(cfg.top_k, dim=1)
            elites = actions.gather(1, top_idx[:, :, None, None].expand(idx_shape))
            improved = top_scores[:, 0] > best_score
            best_plan = torch.where(improved[:, None, None], elites[:, 0], best_plan)
            best_score = torch.where(improved, top_scores[:, 0], best_score)
            finite = torch.isfinite(top_scores)
            if bool(finite.all()):  # the common case: a plain refit (population std, as the notebook)
                elite_mean = elites.mean(1)
                elite_std = elites.std(1, correction=0)
            else:  # refit on the finite elites only; keep the old distribution where none is finite
                weight = finite.to(obs.dtype)[:, :, None, None]
                count = weight.sum(1)
                safe_count = count.clamp_min(1.0)
                elite_mean = (elites * weight).sum(1) / safe_count
                elite_std = torch.sqrt(((elites - elite_mean[:, None]) ** 2 * weight).sum(1) / safe_count)
                any_finite = count > 0
                elite_mean = torch.where(any_finite, elite_mean, mean)
                elite_std = torch.where(any_finite, elite_std, std)
            if cfg.momentum > 0:
                elite_mean = cfg.momentum * mean + (1.0 - cfg.momentum) * elite_mean
                elite_std = cfg.momentum * std + (1.0 - cfg.momentum) * elite_std
            mean = elite_mean
            std = elite_std.clamp_min_(cfg.min_std) if cfg.min_std > 0 else elite_std
        ok = torch.isfinite(best_score)
        plan = best_plan if cfg.return_best else mean.clamp(-1.0, 1.0)
        if cfg.warm_start:
            self._prev_plan = torch.where(ok[:, None, None], plan, torch.zeros_like(plan))
            self._prev_goal = goal.clone()
        return plan, ok


class RobustCEMPlanner(CEMPlanner):
    """CEM that scores each candidate by its worst return over a finite model set.

    Every candidate is rolled out under every member for the whole horizon (``[K, B*N, 6]`` per
    model call) and scored ``min_k R_k`` (a whole-trajectory minimum: no per-step minimum and no
    member switching), Leurent et al.'s ``max_pi min_theta v``.
    """

    def __init__(self, model_set: nn.Module, config: CEMConfig | None = None, cost: CostConfig | None = None,
                 device="cpu", dynamics: CarDynamics | None = None):
        if num_members(model_set) < 1:
            raise TypeError(
                f"RobustCEMPlanner needs a model set with num_members >= 1, got {type(model_set).__name__}"
            )
        super().__init__(model_set, config, cost, device, dynamics)


class IntervalPlanner(CEMPlanner):
    """CEM on the interval-hull lower bound ``sum_t gamma^t min_{s in box_t} r(s, a_t)``.

    Boxes come from the model's (or model set's) sound ``forward_interval`` plus the bounded
    state / action noise of :class:`IntervalConfig`; collision is tested on the footprint hull
    of each box, so a box that *may* crash counts as a crash.
    """

    def __init__(self, model: nn.Module, config: CEMConfig | None = None,
                 interval: IntervalConfig | None = None, cost: CostConfig | None = None,
                 device="cpu", dynamics: CarDynamics | None = None):
        if not hasattr(model, "forward_interval"):
            raise TypeError(f"IntervalPlanner needs forward_interval(); {type(model).__name__} has none")
        super().__init__(model, config, cost, device, dynamics)
        self.interval = interval or IntervalConfig()

    def _score(self, obs, goal, obstacles, mask, actions):
        lo, hi = rollout_interval(self.model, obs, actions, self.interval)
        if obstacles is not None and self.cost.collision:
            # hull centres lie in [lo, hi]; a hull's half extents are at most R + rx + ry each
            b = lo.shape[0]
            half = 0.5 * (hi[..., :2] - lo[..., :2]).reshape(b, -1, 2)
            reach = math.sqrt(2.0) * (footprint_reach(self.cost) + half.sum(-1).nan_to_num(nan=math.inf).amax(1))
            region_lo, _ = centre_region(lo[..., :2], (1, 2))
            _, region_hi = centre_region(hi[..., :2], (1, 2))
            obstacles, mask = cull_obstacles(region_lo, region_hi, reach.clamp_max(1e9), obstacles, mask)
        # cost-to-go at the centre of the last box: a heuristic steer, not part of the bound
        terminal = self._terminal_cost(0.5 * (lo[..., -1, :] + hi[..., -1, :]))
        return interval_trajectory_return(lo, hi, goal[:, None, :], _unsq(obstacles), _unsq(mask), self.cost,
                                          terminal_cost=terminal)


def centre_region(xy: torch.Tensor, dims: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-env ``[B, 2]`` bounds of predicted centres ``xy`` reduced over ``dims``.

    Fast path: plain min/max. A NaN would poison them (and cull every obstacle), so then
    non-finite entries are replaced by 0 first; that only widens the region (still sound).
    """
    lo, hi = xy.amin(dim=dims), xy.amax(dim=dims)
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        clean = xy.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0)
        lo, hi = clean.amin(dim=dims), clean.amax(dim=dims)
    return lo, hi


def _unsq(x):
    return None if x is None else x[:, None]


# --------------------------------------------------------------------------------------------
# DROP


class DROPPlanner(_PlannerBase):
    """Deterministic robust optimistic planning (Leurent et al. 2019, after Hren & Munos 2008).

    A look-ahead tree over the discrete action grid; each node keeps the state and return of
    every member of the model set. Rewards are mapped to [0, 1] (``1 + r / reward_floor``, and
    0 in the absorbing crash state), so ``u^r = min_k R_k`` is a robust value and
    ``b^r = u^r + gamma^d / (1 - gamma)`` an optimistic bound on any continuation. Each round
    expands the ``leaves_per_call`` leaves of largest ``b^r`` in one model call; after
    ``budget`` expansions the first action of the node with the best ``u^r`` (deepest on ties)
    is taken. Candidates with non-finite predictions get ``u = -inf``.
    """

    def __init__(self, model_set: nn.Module, config: DROPConfig | None = None, cost: CostConfig | None = None,
                 device="cpu", dynamics: CarDynamics | None = None):
        super().__init__(model_set, cost, device, dynamics)
        self.config = config or DROPConfig()
        grid = torch.cartesian_prod(torch.tensor(self.config.accelerations, dtype=torch.float32),
                                    torch.tensor(self.config.steerings, dtype=torch.float32))
        self.register_buffer("action_grid", grid.to(self.device), persistent=False)

    def _step_reward(self, states, goal, obstacles, mask):
        """Per-member reward in [0, 1] and crash flag for ``states [K, B, X, 6]``."""
        reward = (1.0 + goal_reward(states, goal[:, None, :], self.cost) / self.cost.reward_floor).clamp(0.0, 1.0)
        terminal = self._terminal_cost(states)
        if terminal is not None:
            # cost-to-go mixed in as a [0, 1] progress reward, so the optimistic bound stays valid
            scale = DROP_COST_TO_GO_SCALE
            progress = 1.0 - terminal.clamp(0.0, scale) / scale
            reward = (1.0 - DROP_COST_TO_GO_MIX) * reward + DROP_COST_TO_GO_MIX * progress
        crash = collides(states, _unsq(obstacles), _unsq(mask), self.cost)
        return reward, crash

    def _plan(self, obs, goal, obstacles, mask, new_episode):
        cfg = self.config
        b, dev, dtype = obs.shape[0], obs.device, obs.dtype
        grid = self.action_grid.to(dtype)
        n_actions = grid.shape[0]
        members = num_members(self.model)
        kk = max(members, 1)
        capacity = 1 + cfg.budget * n_actions
        states = obs.new_zeros(b, capacity, kk, K.STATE_DIM)
        states[:, 0] = obs[:, None, :]
        returns = obs.new_zeros(b, capacity, kk)
        crashed = torch.zeros(b, capacity, kk, dtype=torch.bool, device=dev)
        bad = torch.zeros(b, capacity, dtype=torch.bool, device=dev)
        depth = torch.zeros(b, capacity, dtype=torch.long, device=dev)
        path = torch.full((b, capacity, cfg.plan_length), -1, dtype=torch.long, device=dev)
        valid = torch.zeros(b, capacity, dtype=torch.bool, device=dev)
        valid[:, 0] = True
        expanded = torch.zeros_like(valid)
        batch_idx = torch.arange(b, device=dev)[:, None]
        n_nodes = 1
        gamma = cfg.gamma
        spent = 0
        while spent < cfg.budget:
            # as many leaves as are open (the root alone at first), never past the budget
            leaves = min(cfg.leaves_per_call, cfg.budget - spent, n_nodes - spent)
            spent += leaves
            u = returns[:, :n_nodes].amin(-1)
            bound = u + gamma ** depth[:, :n_nodes].to(dtype) / (1.0 - gamma)
            open_leaf = valid[:, :n_nodes] & ~expanded[:, :n_nodes] & ~bad[:, :n_nodes]
            bound = torch.where(open_leaf, bound, torch.full_like(bound, -math.inf))
            top_b, top_i = bound.topk(leaves, dim=1)  # [B, L]
            ok_leaf = torch.isfinite(top_b)
            expanded[batch_idx, top_i] |= ok_leaf
            parent_states = states[batch_idx, top_i]  # [B, L, K, 6]
            child = parent_states[:, :, None].expand(b, leaves, n_actions, kk, K.STATE_DIM)
            child = child.permute(3, 0, 1, 2, 4).reshape(kk, b * leaves * n_actions, K.STATE_DIM)
            act = grid[None, None].expand(b, leaves, n_actions, 2).reshape(-1, 2)
            reward_sum = obs.new_zeros(kk, b, leaves * n_actions)
            parent_crash = crashed[batch_idx, top_i]  # [B, L, K]
            crash = parent_crash[:, :, None].expand(b, leaves, n_actions, kk).permute(3, 0, 1, 2)
            crash = crash.reshape(kk, b, leaves * n_actions)
            for _ in range(cfg.action_repeat):
                child = self.model(child, act) if members else self.model(child[0], act)[None]
                view = child.view(kk, b, leaves * n_actions, K.STATE_DIM)
                r, c = self._step_reward(view, goal, obstacles, mask)
                crash = crash | c
                reward_sum = reward_sum + torch.where(crash, torch.zeros_like(r), r)
            child_states = child.view(kk, b, leaves, n_actions, K.STATE_DIM).permute(1, 2, 3, 0, 4)
            edge_reward = (reward_sum / cfg.action_repeat).view(kk, b, leaves, n_actions).permute(1, 2, 3, 0)
            parent_depth = depth[batch_idx, top_i]  # [B, L]
            discount = gamma ** parent_depth.to(dtype)
            child_returns = returns[batch_idx, top_i][:, :, None] + discount[:, :, None, None] * edge_reward
            finite = torch.isfinite(child_states).all(-1).all(-1) & torch.isfinite(child_returns).all(-1)
            sl = slice(n_nodes, n_nodes + leaves * n_actions)
            states[:, sl] = torch.nan_to_num(child_states, nan=0.0, posinf=0.0, neginf=0.0).reshape(b, -1, kk, K.STATE_DIM)
            returns[:, sl] = torch.nan_to_num(child_returns, nan=0.0, posinf=0.0, neginf=0.0).reshape(b, -1, kk)
            crashed[:, sl] = crash.view(kk, b, leaves, n_actions).permute(1, 2, 3, 0).reshape(b, -1, kk)
            bad[:, sl] = (~finite).reshape(b, -1)
            depth[:, sl] = (parent_depth + 1)[:, :, None].expand(b, leaves, n_actions).reshape(b, -1)
            valid[:, sl] = ok_leaf[:, :, None].expand(b, leaves, n_actions).reshape(b, -1)
            child_path = path[batch_idx, top_i][:, :, None].expand(b, leaves, n_actions, cfg.plan_length)
            action_ids = torch.arange(n_actions, device=dev)[None, None, :, None]
            at_depth = torch.arange(cfg.plan_length, device=dev) == parent_depth[:, :, None, None]
            child_path = torch.where(at_depth, action_ids, child_path)
            path[:, sl] = child_path.reshape(b, -1, cfg.plan_length)
            n_nodes += leaves * n_actions
        self.last_expansions = expanded.sum(dim=1)  # [B], for tests and diagnostics
        u = returns[:, :n_nodes].amin(-1)
        usable = valid[:, :n_nodes] & ~bad[:, :n_nodes]
        usable[:, 0] = False
        score = torch.where(usable, u + 1e-9 * depth[:, :n_nodes].to(dtype), torch.full_like(u, -math.inf))
        best_score, best = score.max(dim=1)
        ok = torch.isfinite(best_score)
        best_path = path[torch.arange(b, device=dev), best]  # [B, P]
        plan = torch.where((best_path >= 0)[..., None], grid[best_path.clamp_min(0)], torch.zeros(1, dtype=dtype, device=dev))
        return plan, ok


__all__ = [
    "CEMConfig",
    "CEMPlanner",
    "DROPConfig",
    "DROPPlanner",
    "IntervalConfig",
    "IntervalPlanner",
    "PLAN",
    "PLANNER_FALLBACK",
    "PLANNING_MS",
    "RobustCEMPlanner",
    "centre_region",
    "powerlaw_noise",
    "rollout_interval",
    "rollout_members",
    "safe_action",
]

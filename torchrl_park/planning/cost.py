"""Batched trajectory scores for planners: the env's goal reward plus an absorbing crash.

The goal reward is highway-env's ``-(sum_i w_i |s_i - g_i|)^p`` on the 6-d state. Rewards are
negative, so ending a trajectory early would look *good*; instead a predicted crash is an
absorbing state that earns ``crash_reward`` (computed so that any crashing trajectory scores
below any non-crashing one) at that step and every later step of the horizon.

Optionally (``cost_to_go_weight > 0``, the default) the last predicted state also pays
``cost_to_go_weight * V``, the obstacle-aware non-holonomic cost-to-go of
``torchrl_park.planning.cost_to_go`` (metres of driving still needed), which is what lets a
4 s look-ahead park in a cluttered lot instead of stalling in a local minimum of the reward.

Two flavours: point trajectories ``[..., H, 6]`` (nominal / robust CEM, DROP) and interval
boxes ``lo, hi [..., H, 6]`` (the robust lower bound: exact min of the reward over each box,
collision of the footprint hull of each box).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import torch

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.planning.cost_to_go import CostToGoConfig
from torchrl_park.planning.geometry import (
    boxes_overlap,
    ego_boxes,
    footprint_hull_of_state_box,
    pairwise_overlap,
)

# highway-env parking-v0 weights [1, .3, 0, 0, .02, .02] act on [x/100, y/100, vx/5, vy/5, cos,
# sin]; on our metre / m/s observation the same reward needs these weights.
HIGHWAY_REWARD_WEIGHTS_METRES = (0.01, 0.003, 0.0, 0.0, 0.02, 0.02)


def _env_reward_default(name: str, fallback):
    """The ParkingEnv's own RewardConfig default, so planner and env agree unless told otherwise."""
    try:
        from torchrl_park.envs.simulator import RewardConfig
    except ImportError:  # pragma: no cover - env not installed / importable
        return fallback
    value = getattr(RewardConfig(), name)
    return tuple(float(v) for v in value) if isinstance(value, (tuple, list)) else float(value)


@dataclass(frozen=True)
class CostConfig:
    """How a predicted trajectory is scored (higher is better)."""

    reward_weights: tuple[float, ...] = field(
        default_factory=lambda: _env_reward_default("weights", HIGHWAY_REWARD_WEIGHTS_METRES))
    """Per-dimension weights ``w`` of the goal reward on ``x, y, vx, vy, cos h, sin h`` (metre
    units); default: ParkingEnv's ``RewardConfig.weights``."""
    reward_power: float = field(default_factory=lambda: _env_reward_default("power", 0.5))
    """Exponent ``p`` of the goal reward ``-(sum w|s-g|)^p``; default: ParkingEnv's ``RewardConfig.power``."""
    reward_floor: float = 2.0
    """Goal rewards are clipped at ``-reward_floor`` so the crash reward can be made provably worse."""
    gamma: float = 1.0
    """Discount of the planning return (1.0 = the highway-env notebook's undiscounted sum)."""
    collision: bool = True
    """Whether obstacles are checked at all (False = open road, saves the overlap test)."""
    car_length: float = field(default_factory=lambda: CarDynamics().length)
    """Ego footprint length (m), default from CarDynamics."""
    car_width: float = field(default_factory=lambda: CarDynamics().width)
    """Ego footprint width (m), default from CarDynamics."""
    safety_margin: float = 0.05
    """Extra metres added to the ego half-length and half-width in the collision test (5 cm
    keeps the oracle planner off the parked cars of the tight parallel gap: 2/20 tuning-seed
    episodes collided at 0, none at 0.05)."""
    cost_to_go_weight: float = 1.5
    """Weight (reward per metre) of the obstacle-aware cost-to-go ``V`` of the *last* predicted
    state, subtracted from the return (0 = off: the plain highway-env goal reward)."""
    cost_to_go: CostToGoConfig = field(default_factory=CostToGoConfig)
    """Lattice / primitive settings of the cost-to-go table (used when the weight is > 0)."""
    speed_limit: float = math.inf
    """Predicted speeds (m/s, either gear) above this pay ``speed_penalty`` per m/s at every step
    (inf = no limit). A soft limit inside the reward floor, so a crash still scores below any
    speeding trajectory; the robust-adaptive planner sets it where it plans from a filtered pose."""
    speed_penalty: float = 1.0
    """Reward per m/s over ``speed_limit`` per step. 1 outweighs what the speed buys: 1 m/s more
    covers 0.1 m more per 0.1 s step, worth 0.15 at the default cost-to-go weight of 1.5 per metre."""
    approach_radius: float = 0.0
    """Predicted states closer than this (m) to the goal position pay ``speed_penalty`` per m/s
    over ``approach_speed`` (0 = no such zone): a car slowed before it swings into the slot,
    the way a driver slows near a bay. Scored by ``step_reward`` (the sampled objectives and
    DROP), not by the interval planner's bound."""
    approach_speed: float = math.inf
    """The speed limit (m/s) inside ``approach_radius``."""

    def __post_init__(self):
        if len(self.reward_weights) != 6:
            raise ValueError(f"CostConfig.reward_weights needs 6 entries, got {len(self.reward_weights)}")
        if any((not math.isfinite(w)) or w < 0 for w in self.reward_weights):
            raise ValueError(f"CostConfig.reward_weights must be finite and >= 0, got {self.reward_weights}")
        if not (self.reward_power > 0 and math.isfinite(self.reward_power)):
            raise ValueError(f"CostConfig.reward_power must be > 0, got {self.reward_power}")
        if not self.reward_floor > 0:
            raise ValueError(f"CostConfig.reward_floor must be > 0, got {self.reward_floor}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"CostConfig.gamma must be in (0, 1], got {self.gamma}")
        if self.car_length <= 0 or self.car_width <= 0 or self.safety_margin < 0:
            raise ValueError("CostConfig.car_length / car_width must be > 0 and safety_margin >= 0")
        if not (math.isfinite(self.cost_to_go_weight) and self.cost_to_go_weight >= 0):
            raise ValueError(f"CostConfig.cost_to_go_weight must be finite and >= 0, got {self.cost_to_go_weight}")
        if not isinstance(self.cost_to_go, CostToGoConfig):
            raise TypeError(f"CostConfig.cost_to_go must be a CostToGoConfig, got {type(self.cost_to_go).__name__}")
        if not (isinstance(self.speed_limit, (int, float)) and not isinstance(self.speed_limit, bool)
                and self.speed_limit > 0):
            raise ValueError(f"CostConfig.speed_limit must be a number > 0 (inf = none), got {self.speed_limit!r}")
        if not (isinstance(self.speed_penalty, (int, float)) and not isinstance(self.speed_penalty, bool)
                and math.isfinite(self.speed_penalty) and self.speed_penalty >= 0):
            raise ValueError(f"CostConfig.speed_penalty must be finite and >= 0, got {self.speed_penalty!r}")
        if not (isinstance(self.approach_radius, (int, float)) and not isinstance(self.approach_radius, bool)
                and math.isfinite(self.approach_radius) and self.approach_radius >= 0):
            raise ValueError(f"CostConfig.approach_radius must be a finite number >= 0 (0 = none), got "
                             f"{self.approach_radius!r}")
        if not (isinstance(self.approach_speed, (int, float)) and not isinstance(self.approach_speed, bool)
                and self.approach_speed > 0):
            raise ValueError(f"CostConfig.approach_speed must be a number > 0 (inf = none), got {self.approach_speed!r}")

    @classmethod
    def from_env_config(cls, env_config, **overrides) -> CostConfig:
        """Copy the reward weights / power and car size from a ``ParkingConfig`` (``.reward``, ``.dynamics``)."""
        values = {}
        reward = getattr(env_config, "reward", None)
        if reward is not None and hasattr(reward, "weights"):
            values["reward_weights"] = tuple(float(v) for v in reward.weights)
            values["reward_power"] = float(reward.power)
        dynamics = getattr(env_config, "dynamics", None)
        if isinstance(dynamics, CarDynamics):
            values["car_length"], values["car_width"] = dynamics.length, dynamics.width
        values.update(overrides)
        allowed = {f.name for f in fields(cls)}
        unknown = set(values) - allowed
        if unknown:
            raise ValueError(f"unknown CostConfig field(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        return cls(**values)

    @classmethod
    def for_env(cls, spec, **overrides) -> CostConfig:
        """The cost of a registry env (``torchrl_park.envs.registry.EnvSpec``): ParkingEnv's own
        reward weights and car, or highway-env's goal weights in metres and its car's footprint."""
        if spec.kind == "parking":
            return cls.from_env_config(spec.config, **overrides)
        length, width = spec.car_size
        values = {"reward_weights": HIGHWAY_REWARD_WEIGHTS_METRES, "car_length": length, "car_width": width}
        return cls(**{**values, **overrides})

    def crash_threshold(self, horizon: int) -> float:
        """The lowest return a non-crashing trajectory of ``horizon`` steps can score (every step
        at the reward floor, the worst cost-to-go): a best candidate below it crashes."""
        discount_sum = sum(self.gamma ** t for t in range(horizon))
        terminal = self.cost_to_go_weight * self.gamma ** horizon * self.cost_to_go.unreachable
        return -self.reward_floor * discount_sum - terminal

    def crash_reward(self, horizon: int) -> float:
        """Per-step reward of the absorbing crash state.

        Worst case: a crash at the last step (-P * gamma^(H-1)) must still lose to a trajectory
        that sits at the reward floor the whole horizon (-F * sum_t gamma^t); P is 10 % above that.
        """
        discount_sum = sum(self.gamma ** t for t in range(horizon))
        return -1.1 * self.reward_floor * discount_sum / self.gamma ** (horizon - 1) - 1.0


def _weights(config: CostConfig, like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(config.reward_weights, dtype=like.dtype, device=like.device)


def _power_reward(distance: torch.Tensor, config: CostConfig) -> torch.Tensor:
    """``-distance^p`` clipped at ``-reward_floor``; ``-inf`` where the distance is not finite.

    In place on ``distance`` (a fresh temporary) to keep the hot path at a few kernels.
    """
    finite = torch.isfinite(distance)
    reward = distance.sqrt_() if config.reward_power == 0.5 else distance.pow_(config.reward_power)
    reward = reward.clamp_max_(config.reward_floor).neg_()
    return reward.masked_fill_(~finite, -math.inf)


def goal_distance(states: torch.Tensor, goal: torch.Tensor, config: CostConfig) -> torch.Tensor:
    """Weighted L1 distance ``sum_i w_i |s_i - g_i|`` (``goal`` broadcasts to ``states``)."""
    return (states - goal).abs_() @ _weights(config, states)


def goal_reward(states: torch.Tensor, goal: torch.Tensor, config: CostConfig) -> torch.Tensor:
    """``-(sum_i w_i |s_i - g_i|)^p`` clipped at ``-reward_floor``; ``goal`` broadcasts to ``states``.

    A non-finite state (a model that blew up) gets ``-inf``.
    """
    return _power_reward(goal_distance(states, goal, config), config)


def _with_speed_limit(reward: torch.Tensor, speed: torch.Tensor, config: CostConfig,
                      limit: torch.Tensor | float | None = None) -> torch.Tensor:
    """``reward - speed_penalty * max(0, speed - limit)`` (``limit`` default ``config.speed_limit``;
    a tensor broadcasting against ``reward`` holds a limit per row, inf where a row has none),
    kept at or above the reward floor (so the crash reward stays below every non-crashing
    return); ``-inf`` stays ``-inf``, and a step under no finite limit keeps its reward exactly.
    Callers skip it (and computing ``speed``) when there is no limit."""
    limit = config.speed_limit if limit is None else limit
    penalised = (reward - config.speed_penalty * (speed - limit).clamp_min(0.0)).clamp_min(-config.reward_floor)
    keep = reward == -math.inf
    if isinstance(limit, torch.Tensor):
        keep = keep | ~torch.isfinite(limit)
    return torch.where(keep, reward, penalised)


def step_reward(states: torch.Tensor, goal: torch.Tensor, config: CostConfig,
                row_speed_limit: torch.Tensor | None = None) -> torch.Tensor:
    """Per-step planning reward: :func:`goal_reward` and, with a finite ``speed_limit``, its
    penalty on the predicted speed. ``row_speed_limit`` (a tensor broadcasting against
    ``states[..., 0]``, inf where none): a further limit per row, the lower of the two applying;
    why per row: lots planned side by side are different cars (``RobustAdaptivePlanner``).
    Inside ``config.approach_radius`` of the goal position, ``config.approach_speed`` too."""
    reward = goal_reward(states, goal, config)
    approach = config.approach_radius > 0 and math.isfinite(config.approach_speed)
    if row_speed_limit is None and not math.isfinite(config.speed_limit) and not approach:  # the default
        return reward
    limit = None if row_speed_limit is None else row_speed_limit.to(reward.dtype).clamp_max(config.speed_limit)
    if approach:
        near = torch.hypot(states[..., 0] - goal[..., 0], states[..., 1] - goal[..., 1]) < config.approach_radius
        zone = torch.where(near, config.approach_speed, math.inf).to(reward.dtype)
        limit = zone.clamp_max(config.speed_limit) if limit is None else torch.minimum(limit, zone)
    return _with_speed_limit(reward, torch.hypot(states[..., 2], states[..., 3]), config, limit)


def goal_reward_lower_bound(lo: torch.Tensor, hi: torch.Tensor, goal: torch.Tensor,
                            config: CostConfig) -> torch.Tensor:
    """Exact ``min_{s in [lo, hi]}`` of :func:`goal_reward`.

    The weighted L1 distance is separable and each term ``|s_i - g_i|`` is maximised at an end
    of its interval, so the largest distance (hence the smallest reward) is at the farther end
    of every dimension.
    """
    far = torch.maximum((lo - goal).abs(), (hi - goal).abs())
    return _power_reward(far @ _weights(config, lo), config)


def footprint(config: CostConfig, like: torch.Tensor | None = None):
    """(length, width) of the margin-grown footprint the collision test uses: floats, or 0-dim
    tensors like ``like`` (what the compiled scores take, so a planner that grows its margin
    every decision does not recompile)."""
    length, width = config.car_length + 2 * config.safety_margin, config.car_width + 2 * config.safety_margin
    if like is None:
        return length, width
    return like.new_tensor(length), like.new_tensor(width)


def collides(states: torch.Tensor, obstacles: torch.Tensor | None, obstacles_mask: torch.Tensor | None,
             config: CostConfig, dense: bool = False, size=None) -> torch.Tensor:
    """Footprint at each state ``[..., 6]`` overlaps a real obstacle; obstacles broadcast as ``[..., M, 6]``.

    ``dense``: every (state, obstacle) pair through the exact separating-axis test, no broad
    phase picking the near pairs first (the same answer without data-dependent shapes: the form
    ``torch.compile`` fuses). ``size``: the footprint's (length, width), default
    :func:`footprint` of ``config``.
    """
    if obstacles is None or not config.collision or obstacles.shape[-2] == 0:
        return torch.zeros(states.shape[:-1], dtype=torch.bool, device=states.device)
    length, width = size if size is not None else footprint(config)
    boxes = ego_boxes(states, length=length, width=width)
    if dense:
        return pairwise_overlap(boxes, obstacles, obstacles_mask).any(-1)
    return boxes_overlap(boxes, obstacles, obstacles_mask)


def poses_between(start: torch.Tensor, states: torch.Tensor, substeps: int) -> torch.Tensor:
    """``[..., H, substeps - 1, 6]``: poses at fractions ``j / substeps`` (j = 1 .. substeps - 1)
    of each predicted step of ``states [K, B, N, H, 6]``, the first step's from ``start [B, 6]``.

    Linear in position and in ``cos h, sin h`` (the footprint re-normalises the heading): over
    a 0.1 s step the chord is within millimetres of the arc. Why: the collision test sees only
    the checked poses, and at 3 m/s two poses 0.3 m apart can both clear an obstacle's corner
    that the car's corner cuts between them (two parking contacts on clean observations did).
    """
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 2:
        raise ValueError(f"substeps must be an int >= 2, got {substeps!r}")
    if states.dim() != 5 or start.shape != (states.shape[1], states.shape[-1]):
        raise ValueError(f"poses_between needs start [B, 6] and states [K, B, N, H, 6], got "
                         f"{tuple(start.shape)} and {tuple(states.shape)}")
    first = start.to(states.dtype)[None, :, None, None, :].expand(*states.shape[:3], 1, states.shape[-1])
    before = torch.cat([first, states[..., :-1, :]], dim=-2)
    fractions = torch.arange(1, substeps, dtype=states.dtype, device=states.device) / substeps
    return before[..., None, :] + fractions[:, None] * (states - before)[..., None, :]


def collides_box(lo: torch.Tensor, hi: torch.Tensor, obstacles: torch.Tensor | None,
                 obstacles_mask: torch.Tensor | None, config: CostConfig) -> torch.Tensor:
    """Some state of the box ``[lo, hi]`` may put the footprint on an obstacle (sound, conservative)."""
    if obstacles is None or not config.collision or obstacles.shape[-2] == 0:
        return torch.zeros(lo.shape[:-1], dtype=torch.bool, device=lo.device)
    length, width = footprint(config)
    hull = footprint_hull_of_state_box(lo, hi, length=length, width=width)
    return boxes_overlap(hull, obstacles, obstacles_mask)


def discounted_return(rewards: torch.Tensor, crashed: torch.Tensor | None, config: CostConfig,
                      terminal_cost: torch.Tensor | None = None, branch_free: bool = False) -> torch.Tensor:
    """``sum_t gamma^t r_t`` over the last dim, with every step from the first crash on set to the crash reward.

    Any non-finite reward (a model that blew up), even after a crash, gives ``-inf`` so that
    candidate loses every ranking, crashes included. ``terminal_cost [...]`` (metres, the
    cost-to-go of the last state) adds ``-cost_to_go_weight * gamma^H * min(V, V_max)``; a
    crashed trajectory gets the worst value ``V_max``, so crashes still lose to any non-crash
    (both sides carry the same worst-case terminal term in the crash-reward bound).
    ``branch_free``: apply the crash mask even when nothing crashed (the same values, no
    data-dependent branch: the form ``torch.compile`` keeps in one graph).
    """
    horizon = rewards.shape[-1]
    discount = config.gamma ** torch.arange(horizon, dtype=rewards.dtype, device=rewards.device)
    terminal = None
    if terminal_cost is not None and config.cost_to_go_weight > 0:
        worst = config.cost_to_go.unreachable
        terminal = terminal_cost.to(rewards.dtype).nan_to_num(nan=worst, posinf=worst, neginf=worst)
        terminal = terminal.clamp(0.0, worst)
        if crashed is not None:
            terminal = torch.where(crashed.any(-1), torch.full_like(terminal, worst), terminal)
        terminal = terminal * (-config.cost_to_go_weight * config.gamma ** horizon)
    if crashed is not None and (branch_free or bool(crashed.any())):
        absorbed = crashed.to(torch.bool).cummax(dim=-1).values
        nan_seen = torch.isnan(rewards) | (rewards == -math.inf)
        rewards = rewards.masked_fill(absorbed, config.crash_reward(horizon))
        # a blown-up prediction stays -inf even after a crash
        rewards = rewards.masked_fill_(nan_seen, -math.inf)
    total = rewards @ discount
    if terminal is not None:
        total = total + terminal
    return total.nan_to_num_(nan=-math.inf, posinf=-math.inf, neginf=-math.inf)


def trajectory_return(states: torch.Tensor, goal: torch.Tensor, obstacles: torch.Tensor | None = None,
                      obstacles_mask: torch.Tensor | None = None,
                      config: CostConfig | None = None,
                      terminal_cost: torch.Tensor | None = None, dense: bool = False, size=None) -> torch.Tensor:
    """Score of predicted trajectories ``states [..., H, 6]`` (the states *after* each action).

    ``goal`` broadcasts against ``states[..., 0, :]`` (it is unsqueezed over H here);
    ``obstacles [..., M, 6]`` / ``obstacles_mask [..., M]`` broadcast against ``states[..., 0, :]``
    in the same way. ``terminal_cost [...]``: optional cost-to-go of ``states[..., -1, :]``
    (see :func:`discounted_return`). ``dense``: the collision test of every pair and no
    data-dependent branch (the same values; see :func:`collides`), with footprint ``size``.
    Returns ``[...]``.
    """
    config = config or CostConfig()
    rewards = step_reward(states, goal.unsqueeze(-2), config)
    crashed = None
    if obstacles is not None and config.collision:
        obstacles, obstacles_mask = _over_time(obstacles, obstacles_mask)
        crashed = collides(states, obstacles, obstacles_mask, config, dense=dense, size=size)
    return discounted_return(rewards, crashed, config, terminal_cost, branch_free=dense)


def trajectory_return_dense(states, goal, obstacles=None, obstacles_mask=None, config=None,
                            terminal_cost=None, size=None) -> torch.Tensor:
    """``trajectory_return(..., dense=True)``: what the compiled path compiles (its own
    function, so its own graph cache)."""
    return trajectory_return(states, goal, obstacles, obstacles_mask, config, terminal_cost, dense=True, size=size)


def interval_trajectory_return(lo: torch.Tensor, hi: torch.Tensor, goal: torch.Tensor,
                               obstacles: torch.Tensor | None = None,
                               obstacles_mask: torch.Tensor | None = None,
                               config: CostConfig | None = None,
                               terminal_cost: torch.Tensor | None = None) -> torch.Tensor:
    """Robust lower-bound surrogate ``sum_t gamma^t min_{s in box_t} r(s)`` for boxes ``[..., H, 6]``.

    A box whose footprint hull touches an obstacle counts as a crash (it *may* crash).
    ``terminal_cost``: the cost-to-go of the last box (the planner passes its centre's value,
    a heuristic, not a bound).
    """
    config = config or CostConfig()
    rewards = goal_reward_lower_bound(lo, hi, goal.unsqueeze(-2), config)
    if math.isfinite(config.speed_limit):  # charged at the box's fastest state: still a bound
        top_speed = torch.hypot(torch.maximum(lo[..., 2].abs(), hi[..., 2].abs()),
                                torch.maximum(lo[..., 3].abs(), hi[..., 3].abs()))
        rewards = _with_speed_limit(rewards, top_speed, config)
    crashed = None
    if obstacles is not None and config.collision:
        obstacles, obstacles_mask = _over_time(obstacles, obstacles_mask)
        crashed = collides_box(lo, hi, obstacles, obstacles_mask, config)
    return discounted_return(rewards, crashed, config, terminal_cost)


def _over_time(obstacles, obstacles_mask):
    """Insert the horizon dim so ``[..., M, 6]`` obstacles broadcast against ``[..., H, 6]`` states."""
    if obstacles is None:
        return None, None
    obstacles = obstacles.unsqueeze(-3)
    if obstacles_mask is not None:
        obstacles_mask = obstacles_mask.unsqueeze(-2)
    return obstacles, obstacles_mask


def cull_obstacles(region_lo: torch.Tensor, region_hi: torch.Tensor, reach: torch.Tensor | float,
                   obstacles: torch.Tensor | None, obstacles_mask: torch.Tensor | None):
    """Keep, per env, only the obstacles that can touch a footprint centred in the region.

    ``region_lo, region_hi [B, 2]`` bound every predicted centre (x, y); ``reach`` bounds the
    distance from a centre to any point of its footprint. An obstacle whose axis-aligned
    bounding box misses the grown region cannot be hit, so it is dropped; the survivors are
    packed to the front (``[B, M', 6]`` with ``M' = max kept``). In a parking lot most of the
    walls and parked cars are out of reach of a 1-2 s look-ahead, which makes the exact
    overlap test several times cheaper. Returns ``(None, None)`` when nothing is in reach.
    """
    if obstacles is None:
        return None, None
    mask = (torch.ones(obstacles.shape[:-1], dtype=torch.bool, device=obstacles.device)
            if obstacles_mask is None else obstacles_mask.to(torch.bool))
    cx, cy, hl, hw, c, s = obstacles.unbind(-1)
    half_x = hl * c.abs() + hw * s.abs()
    half_y = hl * s.abs() + hw * c.abs()
    reach = torch.as_tensor(reach, dtype=obstacles.dtype, device=obstacles.device)
    reach = reach.reshape(-1, 1) if reach.dim() else reach
    lo = region_lo[:, None, :] - reach[..., None]
    hi = region_hi[:, None, :] + reach[..., None]
    keep = mask & (cx + half_x >= lo[..., 0]) & (cx - half_x <= hi[..., 0])
    keep = keep & (cy + half_y >= lo[..., 1]) & (cy - half_y <= hi[..., 1])
    kept = int(keep.sum(-1).max()) if keep.numel() else 0
    if kept == 0:
        return None, None
    order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)[:, :kept]
    packed = obstacles.gather(1, order[..., None].expand(*order.shape, obstacles.shape[-1]))
    return packed, keep.gather(1, order)


def footprint_reach(config: CostConfig) -> float:
    """Largest distance from the car's centre to a point of its (margin-grown) footprint."""
    half_l = 0.5 * config.car_length + config.safety_margin
    half_w = 0.5 * config.car_width + config.safety_margin
    return math.hypot(half_l, half_w)

"""What a sampling planner maximises: an objective scores candidate action sequences.

``CEMPlanner`` is one optimiser; its objective is named, never implied by the model:

- ``Nominal`` — the return of one predicted trajectory: the model's, or for a model set the
  *mean model*'s (every step feeds the members' mean prediction back; ``rollout_mean``). An
  ensemble under ``Nominal`` is a better single model, not a robust planner.
- ``WorstCase`` — Leurent et al.'s ``max_pi min_theta v``: every candidate rolled out under
  every member for the whole horizon, scored by the minimum return over members
  (whole-trajectory minimum: no per-step minimum, no member switching).
- ``IntervalLowerBound`` — the interval-hull surrogate ``sum_t gamma^t min_{s in box_t} r(s, a_t)``:
  boxes from the model's sound ``forward_interval`` (hull over a set's members) plus the bounded
  noise of :class:`IntervalConfig`; a box that *may* touch an obstacle counts as a crash.

The cost-to-go (when the cost has it and the input carries ``obstacles``) is a terminal cost
on the last predicted state, per member for ``Nominal``/``WorstCase`` and at the centre of the
last box for ``IntervalLowerBound`` (a heuristic steer outside the bound's guarantee).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from torchrl_park.planning.cost import (
    collides,
    collides_box,
    cull_obstacles,
    discounted_return,
    footprint_reach,
    interval_trajectory_return,
    poses_between,
    step_reward,
    trajectory_return,
)
from torchrl_park.planning.geometry import ego_boxes, pairwise_overlap
from torchrl_park.planning.rollout import (
    IntervalConfig,
    centre_region,
    num_members,
    rollout_interval,
    rollout_mean,
    rollout_members,
)


def _unsq(x):
    return None if x is None else x[:, None]


class Objective:
    """``score(planner, obs [B, 6], goal [B, 6], obstacles, mask, actions [B, N, H, 2]) -> [B, N]``
    (higher is better); the planner supplies its model, cost and terminal cost."""

    name = "objective"

    def check_model(self, model) -> None:
        """Raise TypeError if ``model`` cannot serve this objective."""

    def score(self, planner, obs, goal, obstacles, mask, actions) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def _trajectory_scores(planner, states, goal, obstacles, mask) -> torch.Tensor:
    """Returns ``[K', B, N]`` of predicted states ``[K', B, N, H, 6]`` under the planner's cost."""
    cost = planner.cost
    if obstacles is not None and cost.collision:
        obstacles, mask = cull_obstacles(*centre_region(states[..., :2], (0, 2, 3)),
                                         footprint_reach(cost), obstacles, mask)
    terminal = planner._terminal_cost(states[..., -1, :])  # [K', B, N]
    score = getattr(planner, "trajectory_score", trajectory_return)  # a PlannerBase's, eager or compiled
    return score(states, goal[:, None, :], _unsq(obstacles), _unsq(mask), cost, terminal_cost=terminal)


class Nominal(Objective):
    """Return of the model's (or the model set's mean model's) prediction."""

    name = "nominal"

    def score(self, planner, obs, goal, obstacles, mask, actions):
        states = rollout_mean(planner.model, obs, actions, planner.model_step)  # [1, B, N, H, 6]
        return _trajectory_scores(planner, states, goal, obstacles, mask)[0]


class WorstCase(Objective):
    """Minimum over the members of a model set of each candidate's whole-trajectory return."""

    name = "worst_case"

    def check_model(self, model) -> None:
        if num_members(model) < 1:
            raise TypeError(f"the worst-case objective needs a model set (num_members >= 1), "
                            f"got {type(model).__name__}")

    def score(self, planner, obs, goal, obstacles, mask, actions):
        states = rollout_members(planner.model, obs, actions, planner.model_step)  # [K, B, N, H, 6]
        return _trajectory_scores(planner, states, goal, obstacles, mask).amin(dim=0)


class IntervalLowerBound(Objective):
    """The interval-hull lower bound of the return (see the module docstring)."""

    name = "interval"

    def __init__(self, interval: IntervalConfig | None = None):
        self.interval = interval or IntervalConfig()

    def check_model(self, model) -> None:
        if not hasattr(model, "forward_interval"):
            raise TypeError(f"the interval objective needs a model with forward_interval(); "
                            f"{type(model).__name__} has none")

    def score(self, planner, obs, goal, obstacles, mask, actions):
        cost = planner.cost
        lo, hi = rollout_interval(planner.model, obs, actions, self.interval)
        if obstacles is not None and cost.collision:
            # hull centres lie in [lo, hi]; a hull's half extents are at most R + rx + ry each
            b = lo.shape[0]
            half = 0.5 * (hi[..., :2] - lo[..., :2]).reshape(b, -1, 2)
            reach = math.sqrt(2.0) * (footprint_reach(cost) + half.sum(-1).nan_to_num(nan=math.inf).amax(1))
            region_lo, _ = centre_region(lo[..., :2], (1, 2))
            _, region_hi = centre_region(hi[..., :2], (1, 2))
            obstacles, mask = cull_obstacles(region_lo, region_hi, reach.clamp_max(1e9), obstacles, mask)
        terminal = planner._terminal_cost(0.5 * (lo[..., -1, :] + hi[..., -1, :]))
        return interval_trajectory_return(lo, hi, goal[:, None, :], _unsq(obstacles), _unsq(mask), cost,
                                          terminal_cost=terminal)

    def __repr__(self) -> str:
        return f"IntervalLowerBound({self.interval!r})"


OBJECTIVES = {"nominal": Nominal, "worst_case": WorstCase, "interval": IntervalLowerBound}
"""Objective names (as the planner factory and the README use them) -> classes."""


class SafeNominal(Objective):
    """Safety over the whole set, progress on the nominal member (issue 13, item 5).

    Every candidate is rolled out under every member of the model set for the whole horizon
    (``rollout_members``); a step counts as a crash when *any* member's footprint touches an
    obstacle there (the absorbing crash of ``discounted_return`` from the first such step on),
    while the goal reward and the terminal cost-to-go are those of member 0, the set's nominal
    member (the estimate, first in every ``AdaptiveCarSet`` kind). Caution then buys safety
    (no member may touch anything) without the stalling of ``WorstCase``, whose worst member
    also scores the progress.

    ``hull_steps = m > 0`` also counts as a crash any of the first m steps whose sound box
    (``planner.interval_model()``: every car of the parameter box, widened by the calibrated
    one-step error) may put the footprint on an obstacle: a finite member set does not cover the
    set (their hull holds the true next state in ~8% of held-out steps, the box in 99.9%), and
    the first steps are where a touch is decided; the box grows too fast to plan a 4 s horizon
    on it (median 1.6 s position box: 2.3 m after 1 s of data, 0.8 m after 13 s).

    ``collision_substeps = k > 1`` also checks every member's footprint at k - 1 poses
    interpolated within each predicted step (the first from the planning state): at 3 m/s a
    step moves the car 0.3 m, and a footprint corner can pass an obstacle's corner between two
    checked poses that both clear it (``cost.poses_between``).
    """

    name = "safe_nominal"

    def __init__(self, hull_steps: int = 0, collision_substeps: int = 1):
        if isinstance(hull_steps, bool) or not isinstance(hull_steps, int) or hull_steps < 0:
            raise ValueError(f"hull_steps must be an int >= 0, got {hull_steps!r}")
        if isinstance(collision_substeps, bool) or not isinstance(collision_substeps, int) or collision_substeps < 1:
            raise ValueError(f"collision_substeps must be an int >= 1, got {collision_substeps!r}")
        self.hull_steps = hull_steps
        self.collision_substeps = collision_substeps

    def check_model(self, model) -> None:
        if num_members(model) < 1:
            raise TypeError(f"the safe-nominal objective needs a model set (num_members >= 1, member 0 "
                            f"nominal), got {type(model).__name__}")

    def score(self, planner, obs, goal, obstacles, mask, actions):
        states = rollout_members(planner.model, obs, actions, planner.model_step)  # [K, B, N, H, 6]
        planner.scored_states = states  # a CEMPlanner keeps its plan's prediction from these
        hull_crash = None
        if obstacles is not None and planner.cost.collision and self.hull_steps:
            hull_crash = _hull_crashes(planner, obs, actions, obstacles, mask, self.hull_steps)
        return safe_nominal_scores(planner, states, goal, obstacles, mask, hull_crash, start=obs,
                                   substeps=self.collision_substeps)

    def __repr__(self) -> str:
        return f"SafeNominal(hull_steps={self.hull_steps}, collision_substeps={self.collision_substeps})"


def _hull_crashes(planner, obs, actions, obstacles, mask, steps: int) -> torch.Tensor:
    """``[B, N, m]``: the sound box of step t < m may touch an obstacle (``planner.interval_model()``)."""
    make = getattr(planner, "interval_model", None)
    if not callable(make):
        raise TypeError(f"SafeNominal(hull_steps > 0) needs a planner with interval_model(), "
                        f"got {type(planner).__name__}")
    b, n, _, _ = actions.shape
    m = min(steps, actions.shape[2])
    lo, hi = make().rollout(obs.repeat_interleave(n, 0), actions[:, :, :m].reshape(b * n, m, actions.shape[-1]))
    lo, hi = lo.reshape(b, n, m, -1).to(obs.dtype), hi.reshape(b, n, m, -1).to(obs.dtype)
    return collides_box(lo, hi, obstacles[:, None, None], None if mask is None else mask[:, None, None],
                        planner.cost)


def safe_nominal_scores(planner, states, goal, obstacles, mask, hull_crash=None, start=None,
                        substeps: int = 1) -> torch.Tensor:
    """``[B, N]`` scores of member trajectories ``states [K, B, N, H, 6]``: goal reward and
    cost-to-go of member 0, a crash wherever any member collides (see ``SafeNominal``), or
    where ``hull_crash [B, N, m]`` says the first m steps' box may; ``substeps = k > 1``: the
    poses within each step (``cost.poses_between`` from the planning state ``start [B, 6]``)
    checked too (``SafeNominal(collision_substeps=k)``)."""
    cost = planner.cost
    speed_margin = getattr(planner, "row_speed_margin", None)
    if substeps > 1 and start is None:
        raise ValueError("safe_nominal_scores(substeps > 1) needs start, the planning state [B, 6]")
    if obstacles is not None and cost.collision:
        lo, hi = centre_region(states[..., :2], (0, 2, 3))
        if substeps > 1:  # a pose within a later step lies between two predicted states, already in
            first = poses_between(start, states[..., :1, :], substeps)  # the first step's, as in the full set
            first_lo, first_hi = centre_region(first[..., 0, :, :2], (0, 2, 3))
            lo, hi = torch.minimum(lo, first_lo), torch.maximum(hi, first_hi)
        reach = footprint_reach(cost)
        if speed_margin is not None:  # the largest margin a predicted speed gives (poses within a step interpolate)
            top = float(states[..., 2:4].norm(dim=-1).nan_to_num(nan=0.0, posinf=0.0).max())
            reach = footprint_reach(dataclasses.replace(cost, safety_margin=cost.safety_margin
                                                        + float(speed_margin.max()) * top))
        obstacles, mask = cull_obstacles(lo, hi, reach, obstacles, mask)
    terminal = planner._terminal_cost(states[0, ..., -1, :])  # [B, N]
    score = getattr(planner, "safe_nominal_score", safe_nominal_return)  # a PlannerBase's
    return score(states, goal, obstacles, mask, cost, terminal, hull_crash,
                 row_speed_limit=getattr(planner, "row_speed_limit", None),
                 row_margin=getattr(planner, "row_margin", None), start=start, substeps=substeps,
                 row_speed_margin=speed_margin, crashes=getattr(planner, "member_crashes", member_crashes))


def grown_footprint(poses: torch.Tensor, car_length, car_width, margin, speed_margin=None, batch_dim: int = 1):
    """The footprint ``(length, width)`` at each pose of ``poses [K, B, N, H, (k-1,) 6]`` (the
    rows at ``batch_dim``): the car grown by ``margin`` (a float, or ``[B]`` per row), plus
    ``speed_margin [B]`` (None: none) metres per m/s of the pose's own speed. ``car_length,
    car_width``: floats, or 0-dim tensors of the poses' dtype (what the compiled crash test
    takes; the same values)."""
    rows = (-1, *([1] * (poses.dim() - 2 - batch_dim)))  # [B] -> [B, 1, ...]: broadcast over the dims after it
    if torch.is_tensor(margin) and margin.dim():
        margin = margin.to(poses.dtype).reshape(rows)
    if speed_margin is not None:
        margin = margin + speed_margin.to(poses.dtype).reshape(rows) * poses[..., 2:4].norm(dim=-1)
    return car_length + 2 * margin, car_width + 2 * margin


def _footprint_size(cost, row_margin, row_speed_margin, poses: torch.Tensor):
    """``grown_footprint`` for each row's ``row_margin [B]`` (None: the cost's) and
    ``row_speed_margin [B]``; None where neither is given (the cost's own footprint)."""
    if row_margin is None and row_speed_margin is None:
        return None
    margin = cost.safety_margin if row_margin is None else row_margin
    return grown_footprint(poses, cost.car_length, cost.car_width, margin, row_speed_margin)


def member_crashes(states, obstacles, mask, cost, row_margin=None, row_speed_margin=None, start=None,
                   substeps: int = 1) -> torch.Tensor:
    """``[B, N, H]`` bool: some member's footprint at ``states [K, B, N, H, 6]`` (or, with
    ``substeps = k > 1``, at a pose within the step: ``cost.poses_between`` from ``start``)
    touches one of the culled ``obstacles [B, M, 6]``; the footprint of ``_footprint_size``.
    Eager, with ``collides``' broad phase; ``member_crashes_dense`` is the compiled path's form
    (``planning.compiled.score_functions``)."""
    mask_ = None if mask is None else mask[:, None, None]
    hit = collides(states, obstacles[:, None, None], mask_, cost,
                   size=_footprint_size(cost, row_margin, row_speed_margin, states))
    if substeps > 1:  # [K, B, N, H, k-1]: a step crashes where a pose within it touches
        between = poses_between(start, states, substeps)
        hit = hit | collides(between, obstacles[:, None, None, None], None if mask_ is None else mask_[..., None, :],
                             cost, size=_footprint_size(cost, row_margin, row_speed_margin, between)).any(-1)
    return hit.any(0)  # any member touching is a crash


def member_crashes_dense(states, obstacles, mask, size, car, margin, speed_margin, start, substeps: int):
    """``member_crashes`` with every pose-obstacle pair through the exact overlap test (no broad
    phase, no data-dependent shape: the form ``torch.compile`` fuses into one loop, the poses
    within a step computed there, never stored) on tensors only: ``size`` (length, width) of
    the cost's own footprint, used where ``margin`` and ``speed_margin`` are None; ``car``
    (length, width) of the bare car, grown by ``margin`` (0-dim or ``[B]``) and ``speed_margin
    [B]`` otherwise (``grown_footprint``); all in the states' dtype. The same crashes as eager:
    the same operations in the same order, and Inductor's C++ does not contract them (no FMA;
    ``torch._inductor.config.cpp.enable_floating_point_contract_flag`` is off), tested equal.

    Laid out steps first, as a compiled rollout is in memory (``[H, K, B, N, 6]``), so the
    fused loop runs along contiguous candidates. The culled obstacle count stays symbolic: one
    graph for every count. A static count was ~1.7x faster per call on 10 lots, but each count
    is a graph to build, and over a suite cell's batched episodes the builds ate the gain."""
    def hits(poses, obstacles_, mask_):  # poses [H, K, B, N, (k-1,) 6]
        length, width = size if margin is None and speed_margin is None else \
            grown_footprint(poses, car[0], car[1], margin, speed_margin, batch_dim=2)
        return pairwise_overlap(ego_boxes(poses, length=length, width=width), obstacles_, mask_).any(-1)

    hit = hits(states.movedim(3, 0), obstacles[:, None], mask[:, None])  # [H, K, B, N]
    if substeps > 1:
        between = poses_between(start, states, substeps).movedim(3, 0)  # [H, K, B, N, k-1, 6]
        hit = hit | hits(between, obstacles[:, None, None], mask[:, None, None]).any(-1)
    return hit.any(1).permute(1, 2, 0)  # [B, N, H]: any member touching is a crash


def safe_nominal_return(states, goal, obstacles, mask, cost, terminal=None, hull_crash=None,
                        row_speed_limit=None, row_margin=None, start=None, substeps: int = 1,
                        row_speed_margin=None, crashes=None) -> torch.Tensor:
    """The arithmetic of :func:`safe_nominal_scores` on already culled ``obstacles`` and the
    nominal member's cost-to-go ``terminal [B, N]``; ``row_speed_limit [B]`` (inf where none):
    each row's own speed limit besides the cost's (``step_reward``); ``row_margin [B]``: each
    row's footprint margin (m) instead of ``cost.safety_margin`` (culled at that one, so it
    must be the largest); ``substeps = k > 1``: poses within each step (from ``start [B, 6]``),
    a step crashing where one of them touches too; ``row_speed_margin [B]``: metres of margin each row
    adds per m/s of a pose's own predicted speed (``RobustAdaptivePlanner(step_noise_margin)``;
    the obstacles culled for the largest). ``crashes``: the crash test (default
    ``member_crashes``; a planner's compiled one from ``planning.compiled.score_functions``).
    The rewards stay eager on the compiled path: compiled, their rounding reordered the CEM's
    ranking where many candidates score alike."""
    nominal = states[0]  # [B, N, H, 6]
    rows = None if row_speed_limit is None else row_speed_limit[:, None, None]
    rewards = step_reward(nominal, goal[:, None, None, :], cost, rows)  # [B, N, H]
    crashed = None
    if obstacles is not None and cost.collision:
        crashed = (crashes or member_crashes)(states, obstacles, mask, cost, row_margin, row_speed_margin,
                                              start, substeps)  # [B, N, H]
    if hull_crash is not None:
        m = hull_crash.shape[-1]
        if crashed is None:
            crashed = torch.zeros(rewards.shape, dtype=torch.bool, device=rewards.device)
        crashed = torch.cat([crashed[..., :m] | hull_crash, crashed[..., m:]], -1)
    return discounted_return(rewards, crashed, cost, terminal_cost=terminal)


OBJECTIVES["safe_nominal"] = SafeNominal

"""Cost and geometry: overlap vs a brute-force polygon test, crash ordering, exact box minimum."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch

from torchrl_park.planning.cost import (
    CostConfig,
    collides_box,
    goal_reward,
    goal_reward_lower_bound,
    interval_trajectory_return,
    step_reward,
    trajectory_return,
)
from torchrl_park.planning.geometry import (
    box_corners,
    boxes_overlap,
    ego_boxes,
    footprint_hull_of_state_box,
    inflate_boxes,
    pairwise_overlap,
)


def random_boxes(n: int, generator: torch.Generator, spread: float = 6.0) -> torch.Tensor:
    centre = (torch.rand(n, 2, generator=generator) - 0.5) * spread
    half = 0.2 + 2.0 * torch.rand(n, 2, generator=generator)
    heading = (torch.rand(n, generator=generator) - 0.5) * 2 * math.pi
    return torch.cat([centre, half, torch.cos(heading)[:, None], torch.sin(heading)[:, None]], -1)


def _segments_intersect(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 <= 0) and (d3 * d4 <= 0)


def _point_in_convex(point, polygon) -> bool:
    signs = []
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        signs.append((b[0] - a[0]) * (point[1] - a[1]) - (b[1] - a[1]) * (point[0] - a[0]))
    return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)


def brute_force_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Two convex polygons meet iff an edge pair crosses or one holds a vertex of the other."""
    for i, j in itertools.product(range(4), range(4)):
        if _segments_intersect(a[i], a[(i + 1) % 4], b[j], b[(j + 1) % 4]):
            return True
    return _point_in_convex(a[0], b) or _point_in_convex(b[0], a)


def test_box_overlap_matches_brute_force():
    gen = torch.Generator().manual_seed(0)
    a, b = random_boxes(400, gen).double(), random_boxes(400, gen).double()
    fast = pairwise_overlap(a, b[:, None, :])[:, 0]
    ca, cb = box_corners(a).numpy(), box_corners(b).numpy()
    slow = np.array([brute_force_overlap(ca[i], cb[i]) for i in range(len(a))])
    assert 0.2 < slow.mean() < 0.8  # both outcomes well represented
    assert np.array_equal(fast.numpy(), slow)
    # The broad-phase path (used in the planners) agrees too, including long thin walls.
    walls = b.clone()
    walls[::3, 2] = 15.0
    walls[::3, 3] = 0.1
    cw = box_corners(walls).numpy()
    slow_walls = np.array([brute_force_overlap(ca[i], cw[i]) for i in range(len(a))])
    assert np.array_equal(boxes_overlap(a, b[:, None, :]).numpy(), slow)
    assert np.array_equal(boxes_overlap(a, walls[:, None, :]).numpy(), slow_walls)


def test_overlap_mask_and_broadcast():
    ego = torch.tensor([[0.0, 0.0, 2.35, 0.95, 1.0, 0.0]])
    obstacles = torch.tensor([[[0.5, 0.0, 1.0, 1.0, 1.0, 0.0], [20.0, 0.0, 1.0, 1.0, 1.0, 0.0]]])
    assert boxes_overlap(ego, obstacles).tolist() == [True]
    assert boxes_overlap(ego, obstacles, torch.tensor([[False, True]])).tolist() == [False]
    # [B=1, N=3, H=4] egos against [B=1, M=2] obstacles broadcast to [1, 3, 4].
    egos = ego.expand(3, 4, 6)[None]
    assert boxes_overlap(egos, obstacles[:, None, None]).shape == (1, 3, 4)


def test_inflate_and_corners():
    box = torch.tensor([1.0, 2.0, 2.0, 1.0, 0.0, 1.0])  # heading 90 deg: length along y
    corners = box_corners(box)
    assert torch.allclose(corners[:, 1].max(), torch.tensor(4.0))
    assert torch.allclose(corners[:, 0].max(), torch.tensor(2.0))
    grown = inflate_boxes(box, 0.5)
    assert grown[2] == 2.5 and grown[3] == 1.5 and box[2] == 2.0


def test_crash_scores_below_every_non_crash():
    config = CostConfig(gamma=0.95)
    horizon = 8
    goal = torch.zeros(6)
    goal[4] = 1.0
    obstacle = torch.tensor([[50.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    # Crashing trajectories: at the goal except for a crash (onto the obstacle) at step k.
    at_goal = goal.expand(horizon, 6).clone()
    crashing = []
    for k in range(horizon):
        traj = at_goal.clone()
        traj[k, 0] = 50.0
        crashing.append(traj)
    crashing = torch.stack(crashing)
    # Non-crashing trajectories, including the worst possible one (always at the reward floor).
    far = goal.expand(horizon, 6).clone()
    far[:, 1] = 1e4
    gen = torch.Generator().manual_seed(1)
    randoms = goal + torch.randn(32, horizon, 6, generator=gen) * 30.0
    randoms[..., 1] = randoms[..., 1].abs() + 5.0  # stay clear of the obstacle (y >= 5)
    safe = torch.cat([far[None], randoms])
    crash_scores = trajectory_return(crashing, goal, obstacle, None, config)
    safe_scores = trajectory_return(safe, goal, obstacle, None, config)
    assert torch.isfinite(crash_scores).all() and torch.isfinite(safe_scores).all()
    assert crash_scores.max() < safe_scores.min()
    # An early crash is worse than a late one (no "early exit" bonus).
    assert (crash_scores[:-1] < crash_scores[1:]).all()


def test_non_finite_states_lose_even_to_crashes():
    config = CostConfig()
    goal = torch.tensor([0.0, 0, 0, 0, 1, 0])
    obstacle = torch.tensor([[0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    crash = goal.expand(3, 6).clone()
    nan = crash.clone()
    nan[1, 0] = float("nan")
    scores = trajectory_return(torch.stack([crash, nan]), goal, obstacle, None, config)
    assert torch.isfinite(scores[0]) and scores[1] == -math.inf


def test_goal_reward_matches_env_formula():
    config = CostConfig(reward_weights=(1.0, 0.3, 0.1, 0.1, 0.02, 0.02), reward_power=0.5, reward_floor=1e9)
    gen = torch.Generator().manual_seed(2)
    s, g = torch.randn(10, 6, generator=gen), torch.randn(10, 6, generator=gen)
    w = torch.tensor(config.reward_weights)
    expected = -(((s - g).abs() * w).sum(-1)) ** 0.5
    assert torch.allclose(goal_reward(s, g, config), expected)


def test_box_minimum_is_exact():
    config = CostConfig(reward_weights=(0.5, 0.3, 0.1, 0.2, 0.05, 0.07), reward_power=0.5, reward_floor=1e9)
    gen = torch.Generator().manual_seed(3)
    centre = torch.randn(5, 6, generator=gen)
    radius = torch.rand(5, 6, generator=gen)
    lo, hi = centre - radius, centre + radius
    goal = torch.randn(5, 6, generator=gen) * 0.5  # inside some intervals, outside others
    bound = goal_reward_lower_bound(lo, hi, goal, config)
    # Dense samples never go below the bound ...
    u = torch.rand(5, 20000, 6, generator=gen)
    samples = lo[:, None] + u * (hi - lo)[:, None]
    sampled = goal_reward(samples, goal[:, None], config)
    assert (sampled >= bound[:, None] - 1e-6).all()
    # ... and the bound is attained at a corner of the box (so it is the exact minimum).
    corners = torch.tensor(list(itertools.product([0.0, 1.0], repeat=6)))
    corner_states = lo[:, None] + corners * (hi - lo)[:, None]
    corner_min = goal_reward(corner_states, goal[:, None], config).amin(1)
    assert torch.allclose(corner_min, bound, atol=1e-6)
    # A degenerate box gives the point reward back.
    assert torch.allclose(goal_reward_lower_bound(centre, centre, goal, config), goal_reward(centre, goal, config))


def test_footprint_hull_contains_every_sampled_footprint():
    gen = torch.Generator().manual_seed(4)
    n = 64
    heading = (torch.rand(n, generator=gen) - 0.5) * 2 * math.pi
    centre = torch.cat([torch.randn(n, 4, generator=gen), torch.cos(heading)[:, None], torch.sin(heading)[:, None]], -1)
    radius = torch.rand(n, 6, generator=gen) * torch.tensor([1.0, 1.0, 0.5, 0.5, 0.3, 0.3])
    radius[: n // 4, 4:] = 2.0  # some heading boxes contain the origin: heading unknown
    lo, hi = centre - radius, centre + radius
    hull = footprint_hull_of_state_box(lo, hi)
    u = torch.rand(n, 500, 6, generator=gen)
    states = lo[:, None] + u * (hi - lo)[:, None]
    corners = box_corners(ego_boxes(states))  # [n, 500, 4, 2]
    # Express the corners in each hull's frame and check they are inside its half extents.
    hx, hy, hl, hw, hc, hs = (v[:, None, None] for v in hull.unbind(-1))
    dx, dy = corners[..., 0] - hx, corners[..., 1] - hy
    along, across = dx * hc + dy * hs, -dx * hs + dy * hc
    assert (along.abs() <= hl + 1e-5).all() and (across.abs() <= hw + 1e-5).all()


def test_collides_box_is_sound():
    config = CostConfig()
    gen = torch.Generator().manual_seed(5)
    obstacles = random_boxes(6, gen, spread=14.0)
    centre = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 0.0]).expand(200, 6).clone()
    centre[:, :2] = (torch.rand(200, 2, generator=gen) - 0.5) * 12
    radius = torch.tensor([0.4, 0.4, 0.1, 0.1, 0.1, 0.1])
    lo, hi = centre - radius, centre + radius
    box_hit = collides_box(lo, hi, obstacles, None, config)
    states = lo[:, None] + torch.rand(200, 300, 6, generator=gen) * (hi - lo)[:, None]
    point_hit = boxes_overlap(ego_boxes(states), obstacles).any(-1)
    assert point_hit.any() and (~box_hit).any()
    assert not (point_hit & ~box_hit).any()  # a sampled crash is always flagged by the box


def test_interval_return_is_a_lower_bound_and_exact_for_points():
    config = CostConfig(gamma=0.9)
    gen = torch.Generator().manual_seed(6)
    goal = torch.tensor([3.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    traj = goal + torch.randn(4, 5, 6, generator=gen)
    point = trajectory_return(traj, goal, None, None, config)
    assert torch.allclose(interval_trajectory_return(traj, traj, goal, None, None, config), point)
    wider = interval_trajectory_return(traj - 0.3, traj + 0.3, goal, None, None, config)
    assert (wider < point).all()


def test_config_validation_and_env_defaults():
    with pytest.raises(ValueError, match="reward_weights"):
        CostConfig(reward_weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="gamma"):
        CostConfig(gamma=0.0)
    from torchrl_park.envs.simulator import ParkingConfig, RewardConfig

    env_cfg = ParkingConfig(reward=RewardConfig(weights=(1, 1, 0, 0, 0, 0), power=1.0))
    cost = CostConfig.from_env_config(env_cfg, gamma=0.5)
    assert cost.reward_weights == (1, 1, 0, 0, 0, 0) and cost.reward_power == 1.0 and cost.gamma == 0.5
    assert CostConfig().reward_weights == tuple(float(w) for w in RewardConfig().weights)


def test_culling_far_obstacles_changes_no_score():
    from torchrl_park.planning.cost import cull_obstacles, footprint_reach

    config = CostConfig(gamma=0.9, safety_margin=0.2)
    gen = torch.Generator().manual_seed(7)
    b, n, h, m = 3, 64, 6, 10
    start = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    steps = torch.randn(b, n, h, 6, generator=gen) * torch.tensor([0.8, 0.8, 0.1, 0.1, 0.2, 0.2])
    traj = start + steps.cumsum(2)
    obstacles = random_boxes(b * m, gen, spread=30.0).view(b, m, 6)
    obstacles[:, 0] = torch.tensor([0.0, 14.0, 20.0, 0.1, 1.0, 0.0])  # a long wall: far centre, near edge
    mask = torch.rand(b, m, generator=gen) > 0.2
    goal = torch.zeros(b, 6)
    full = trajectory_return(traj, goal[:, None], obstacles[:, None], mask[:, None], config)
    centres = traj[..., :2].reshape(b, -1, 2)
    kept, kept_mask = cull_obstacles(centres.amin(1), centres.amax(1), footprint_reach(config), obstacles, mask)
    assert kept.shape[1] < m  # something was culled ...
    culled = trajectory_return(traj, goal[:, None], kept[:, None], kept_mask[:, None], config)
    assert torch.equal(full, culled)  # ... and no score changed
    assert (full < -10).any()  # the scene does produce crashes


def test_centre_region_is_the_plain_min_and_max_and_covers_the_poses_within_steps():
    """The one-pass region equals ``amin`` / ``amax`` over the same dims (non-finite entries
    read as 0), and the region of the predicted states plus the first step's in-between poses
    bounds every in-between pose (the safe-nominal culling reads only those)."""
    from torchrl_park.planning.cost import poses_between
    from torchrl_park.planning.rollout import centre_region

    gen = torch.Generator().manual_seed(3)
    xy = torch.randn(5, 3, 7, 4, 2, generator=gen, dtype=torch.float64)
    for dims in [(0, 2, 3), (2, 3), (0, -3)]:
        lo, hi = centre_region(xy, dims)
        assert torch.equal(lo, xy.amin(dim=dims)) and torch.equal(hi, xy.amax(dim=dims))
    broken = xy.clone()
    broken[1, 0, 2, 3, 0], broken[0, 2, 0, 0, 1] = float("nan"), float("inf")
    lo, hi = centre_region(broken, (0, 2, 3))
    clean = broken.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0)
    assert torch.equal(lo, clean.amin(dim=(0, 2, 3))) and torch.equal(hi, clean.amax(dim=(0, 2, 3)))
    states = torch.randn(5, 3, 7, 4, 6, generator=gen, dtype=torch.float64).cumsum(3)
    start = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    start[:, :2] = 20.0  # far outside the predicted states: its step's in-between poses reach out
    between = poses_between(start, states, 3)
    every_lo, every_hi = centre_region(torch.cat([states[..., :2], between[..., :2].flatten(3, 4)], 3), (0, 2, 3))
    lo, hi = centre_region(states[..., :2], (0, 2, 3))
    first_lo, first_hi = centre_region(between[..., 0, :, :2], (0, 2, 3))
    assert torch.allclose(torch.minimum(lo, first_lo), every_lo) and torch.allclose(torch.maximum(hi, first_hi), every_hi)
    assert (hi < every_hi).all()  # the first step's poses do widen it


def test_numpy_and_torch_box_corners_agree_in_order():
    """One corner order (counter-clockwise from front-left) in the simulator's NumPy geometry
    and the planners' torch geometry."""
    import numpy as np

    from torchrl_park.envs.geometry import box_corners as numpy_corners

    boxes = np.array([[1.0, -2.0, 2.35, 0.95, np.cos(0.7), np.sin(0.7)],
                      [0.0, 0.0, 1.0, 0.5, 1.0, 0.0]])
    ours = box_corners(torch.as_tensor(boxes)).numpy()
    assert np.allclose(ours, numpy_corners(boxes), atol=1e-12)
    assert np.allclose(ours[1], [[1.0, 0.5], [-1.0, 0.5], [-1.0, -0.5], [1.0, -0.5]])


def test_speed_limit_penalises_fast_plans_and_crashes_still_lose():
    """A finite ``speed_limit`` ranks a slower plan along the same path above a faster one, costs
    nothing below the limit, keeps every crash below every speeding non-crash (the penalty stays
    inside the reward floor), keeps blown-up states at -inf, and holds as a bound on boxes."""
    limited = CostConfig(speed_limit=1.5)
    free = CostConfig()
    goal = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    horizon = 6
    slow = goal.expand(horizon, 6).clone()
    slow[:, 0] = -4.0
    slow[:, 2] = 1.0  # 1 m/s: under the limit
    fast = slow.clone()
    fast[:, 0], fast[:, 2] = -2.0, 2.5  # further along: what the speed bought
    assert torch.equal(trajectory_return(slow, goal, None, None, limited), trajectory_return(slow, goal, None, None, free))
    # the faster plan wins without the limit, the slower one with it
    assert trajectory_return(fast, goal, None, None, free) > trajectory_return(slow, goal, None, None, free)
    assert trajectory_return(fast, goal, None, None, limited) < trajectory_return(slow, goal, None, None, limited)
    penalty = trajectory_return(fast, goal, None, None, free) - trajectory_return(fast, goal, None, None, limited)
    assert torch.allclose(penalty, torch.tensor(horizon * 1.0 * (2.5 - 1.5)))
    # the worst speeding trajectory (far away, flat out) still beats any crash
    obstacle = torch.tensor([[50.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    worst = fast.clone()
    worst[:, 1], worst[:, 2] = 1e4, 40.0
    crash = slow.clone()
    crash[-1, 0] = 50.0
    scores = trajectory_return(torch.stack([worst, crash]), goal, obstacle, None, limited)
    assert scores[1] < scores[0]
    nan = fast.clone()
    nan[2, 3] = float("nan")
    assert trajectory_return(nan, goal, None, None, limited) == -math.inf
    # boxes: the fastest corner pays, so the box's return stays below each of its points'
    box = interval_trajectory_return(fast - 0.2, fast + 0.2, goal, None, None, limited)
    assert box < trajectory_return(fast, goal, None, None, limited)
    for bad in (0.0, -1.0, True, "fast"):
        with pytest.raises(ValueError, match="speed_limit"):
            CostConfig(speed_limit=bad)
    with pytest.raises(ValueError, match="speed_penalty"):
        CostConfig(speed_penalty=-1.0)


def test_row_speed_limit_applies_to_its_own_rows_only():
    """A per-row limit (``step_reward(..., row_speed_limit)``, what the robust-adaptive planner's
    lag limit passes) scores a limited row as the scalar limit does and leaves an unlimited row
    (inf) exactly as without any limit; the cost's own limit still applies where it is lower."""
    goal = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    states = goal.expand(2, 3, 5, 6).clone()  # [B, N, H, 6]
    states[..., 0] = torch.linspace(-6.0, -1.0, 5)
    states[..., 2] = torch.linspace(0.5, 3.0, 3)[:, None]  # candidates at 0.5, 1.75, 3 m/s
    rows = torch.tensor([1.5, math.inf])[:, None, None]
    free, limited = CostConfig(), CostConfig(speed_limit=1.5)
    per_row = step_reward(states, goal, free, rows)
    assert torch.equal(per_row[0], step_reward(states, goal, limited)[0])
    assert torch.equal(per_row[1], step_reward(states, goal, free)[1])
    assert (per_row[0, 2] < per_row[1, 2]).all() and torch.equal(per_row[0, 0], per_row[1, 0])
    lower = step_reward(states, goal, CostConfig(speed_limit=1.0), rows)
    assert torch.equal(lower, step_reward(states, goal, CostConfig(speed_limit=1.0)))
    # ... and the set planner's score passes it through: each row as under its own scalar limit
    from torchrl_park.planning.objectives import safe_nominal_return

    members = states[None].expand(3, -1, -1, -1, -1)  # [K, B, N, H, 6]
    goals = goal.expand(2, 6)
    scores = safe_nominal_return(members, goals, None, None, free, row_speed_limit=rows[:, 0, 0])
    assert torch.equal(scores[0], safe_nominal_return(members, goals, None, None, limited)[0])
    assert torch.equal(scores[1], safe_nominal_return(members, goals, None, None, free)[1])


def test_approach_zone_slows_only_the_states_near_the_goal():
    """``CostConfig(approach_radius, approach_speed)``: a state closer than the radius to the goal
    pays the speed penalty above the zone's speed; one outside, or slower, keeps its reward
    bit for bit; the lower of a row's limit, the cost's and the zone's applies."""
    goal = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    states = goal.expand(2, 4, 6).clone()  # [B, H, 6]
    states[..., 0] = torch.tensor([-12.0, -9.0, -6.0, -3.0])  # the first outside a 10 m zone
    states[..., 2] = 2.5
    free, zone = CostConfig(), CostConfig(approach_radius=10.0, approach_speed=1.5)
    plain, slowed = step_reward(states, goal, free), step_reward(states, goal, zone)
    assert torch.equal(slowed[..., 0], plain[..., 0])
    assert torch.allclose(plain[..., 1:] - slowed[..., 1:], torch.tensor(1.0))  # 1 m/s over, penalty 1
    crawl = states.clone()
    crawl[..., 2] = 1.0
    assert torch.equal(step_reward(crawl, goal, zone), step_reward(crawl, goal, free))
    rows = torch.tensor([1.0, math.inf])[:, None]
    both = step_reward(states, goal, zone, rows)
    assert torch.equal(both[0], step_reward(states, goal, CostConfig(speed_limit=1.0))[0])  # the row's lower limit
    assert torch.equal(both[1], slowed[1])
    capped = step_reward(states, goal, dataclasses.replace(zone, speed_limit=2.0))
    assert torch.allclose(plain[..., 0] - capped[..., 0], torch.tensor(0.5))  # outside the zone: the cost's own
    assert torch.equal(capped[..., 1:], slowed[..., 1:])
    for name, bad in (("approach_radius", -1.0), ("approach_radius", math.inf), ("approach_radius", True),
                      ("approach_speed", 0.0), ("approach_speed", "slow")):
        with pytest.raises(ValueError, match=name):
            CostConfig(**{name: bad})


def test_row_margin_checks_each_rows_footprint_at_its_own_margin():
    """``safe_nominal_return(..., row_margin)`` (the robust-adaptive planner's ``noise_per_row``):
    the same trajectory 0.25 m clear of a wall is safe in the row whose margin is 0.1 m and a
    crash in the row whose margin is 0.3 m; margins all equal to the cost's score as without
    the option, bit for bit."""
    from torchrl_park.planning.objectives import safe_nominal_return

    cost = CostConfig(safety_margin=0.05)
    goal = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    states = goal.expand(2, 1, 4, 6).clone()  # [B, N, H, 6]: parked 0.25 m below a wall
    states[..., 1] = -(0.5 * cost.car_width + 0.25)
    wall = torch.tensor([0.0, 0.5, 10.0, 0.5, 1.0, 0.0]).expand(2, 1, 6)  # [B, M, 6]: lower face at y = 0
    members = states[None].expand(3, -1, -1, -1, -1)  # [K, B, N, H, 6]
    goals = goal.expand(2, 6)
    scores = safe_nominal_return(members, goals, wall, None, cost, row_margin=torch.tensor([0.1, 0.3]))
    plain = safe_nominal_return(members, goals, wall, None, cost)
    wide = safe_nominal_return(members, goals, wall, None, dataclasses.replace(cost, safety_margin=0.3))
    assert wide[0, 0] < plain[0, 0]  # 0.3 m reaches the wall: a crash
    assert torch.equal(scores[0], plain[0]) and torch.equal(scores[1], wide[1])
    same = safe_nominal_return(members, goals, wall, None, cost, row_margin=torch.full((2,), 0.05))
    assert torch.equal(same, plain)

"""Cost-to-go lattice: goal region, monotonicity, obstacles, walls, heading, lookup, caching."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchrl_park.planning.cost import CostConfig, trajectory_return
from torchrl_park.planning.cost_to_go import CostToGo, CostToGoConfig, motion_primitives

# A small lattice keeps every test well under a second.
SMALL = CostToGoConfig(cell_size=0.5, headings=16, extent=10.0)


def pose(x, y, heading, speed=0.0):
    return torch.tensor([x, y, speed * math.cos(heading), speed * math.sin(heading),
                         math.cos(heading), math.sin(heading)])


def box(cx, cy, length, width, heading=0.0):
    return torch.tensor([cx, cy, 0.5 * length, 0.5 * width, math.cos(heading), math.sin(heading)])


def table(goal, obstacles=None, config=SMALL):
    ctg = CostToGo(config)
    obs = None if obstacles is None else torch.stack(obstacles)[None]
    ctg.update(goal[None], obs, None if obs is None else torch.ones(obs.shape[:2], dtype=torch.bool))
    return ctg


def value(ctg, *states):
    return ctg.lookup(torch.stack(states)[None]).squeeze(0)


def test_primitives_turn_one_lattice_step_and_go_both_ways():
    prims = motion_primitives(SMALL)
    assert {p[0] for p in prims} == {1, -1}
    assert {p[1] for p in prims} == {-1, 0, 1}
    for direction, _, dx, _, length in prims:
        assert math.copysign(1.0, dx) == direction  # forward arcs move ahead, reverse arcs back
        assert 0 < abs(dx) <= length + 1e-9


def test_goal_is_zero_and_value_grows_with_distance():
    goal = pose(0.0, 0.0, 0.0)
    ctg = table(goal)
    v = value(ctg, pose(0, 0, 0), pose(-2, 0, 0), pose(-5, 0, 0), pose(-8, 0, 0))
    assert v[0] == pytest.approx(0.0, abs=1e-6)
    assert bool((v[1:] > v[:-1]).all()), v
    # straight ahead onto the goal costs about the distance (cell rounding aside)
    assert v[2] == pytest.approx(5.0, abs=1.0)


def test_obstacle_cells_are_unreachable_and_a_wall_forces_a_detour():
    goal = pose(0.0, 0.0, 0.0)
    free = table(goal)
    wall = box(-4.0, 1.0, 1.0, 12.0)  # a wall across the approach, open below y = -5
    walled = table(goal, [wall])
    assert value(walled, pose(-4.0, 1.0, 0.0)) >= SMALL.unreachable - 1e-3
    assert not bool(walled.feasible[0, 0, SMALL.size // 2 + 2, SMALL.size // 2 - 8])
    start = pose(-8.0, 0.0, 0.0)
    v_free, v_walled = value(free, start), value(walled, start)
    assert v_walled < SMALL.unreachable
    assert v_walled > v_free + 2.0
    assert v_walled > 8.0  # more than the straight-line distance


def test_facing_away_from_a_bay_costs_more_than_facing_into_it():
    goal = pose(0.0, 0.0, 0.0)
    ctg = table(goal)
    into = value(ctg, pose(-6.0, 0.0, 0.0))
    away = value(ctg, pose(-6.0, 0.0, math.pi))
    assert away > into + 1.0
    # in the bay but nose-out (the reverse-in local minimum) is far from the goal
    assert value(ctg, pose(0.0, 0.0, math.pi)) > 5.0


def test_gear_switch_is_penalised():
    goal = pose(0.0, 0.0, 0.0)
    ctg = table(goal)
    ahead = pose(-4.0, 0.0, 0.0)
    fwd = ctg.lookup(ahead[None, None], speed=torch.tensor([[1.0]]))
    rev = ctg.lookup(ahead[None, None], speed=torch.tensor([[-1.0]]))
    assert rev == pytest.approx(fwd + SMALL.switch_penalty, abs=1e-4)


def test_lookup_matches_the_table_at_cell_centres():
    goal = pose(1.0, -2.0, 0.7)
    ctg = table(goal, [box(-3.0, 2.0, 4.7, 1.9, 0.3)])
    gen = torch.Generator().manual_seed(0)
    n, nh = SMALL.size, SMALL.headings
    idx_h = torch.randint(nh, (50,), generator=gen)
    idx_y = torch.randint(n, (50,), generator=gen)
    idx_x = torch.randint(n, (50,), generator=gen)
    keep = ctg.feasible[0, idx_h, idx_y, idx_x]
    idx_h, idx_y, idx_x = idx_h[keep], idx_y[keep], idx_x[keep]
    lx = (idx_x - n // 2) * SMALL.cell_size
    ly = (idx_y - n // 2) * SMALL.cell_size
    lh = idx_h * 2 * math.pi / nh
    c, s = math.cos(0.7), math.sin(0.7)
    wx, wy, wh = 1.0 + c * lx - s * ly, -2.0 + s * lx + c * ly, lh + 0.7
    states = torch.stack([wx, wy, torch.zeros_like(wx), torch.zeros_like(wx), torch.cos(wh), torch.sin(wh)], -1)
    got = ctg.lookup(states[None], speed=torch.ones(1, len(wx)))[0]
    expected = ctg.values[0, 0, idx_h, idx_y, idx_x]
    assert torch.allclose(got, expected, atol=1e-3)


def test_cache_recomputes_only_on_a_new_goal_or_layout():
    ctg = CostToGo(SMALL)
    goals = torch.stack([pose(0, 0, 0), pose(1, 1, 1.0)])
    assert bool(ctg.update(goals).all())
    assert ctg.recomputed == 2
    assert not bool(ctg.update(goals.clone()).any())
    moved = goals.clone()
    moved[1, 0] += 1.0
    stale = ctg.update(moved)
    assert stale.tolist() == [False, True]
    assert ctg.recomputed == 3
    # the recomputed element now reads its own goal as zero
    assert ctg.lookup(moved[:, None])[1, 0] == pytest.approx(0.0, abs=1e-6)
    obstacles = box(5.0, 5.0, 1.0, 1.0)[None, None].expand(2, 1, 6)
    assert bool(ctg.update(moved, obstacles, torch.ones(2, 1, dtype=torch.bool)).all())


def test_per_row_lattice_car_equals_its_own_table_and_recomputes_only_that_row():
    # A planner that learns the car's turning circle gives each row its own lattice car: the
    # row's table is the one of a CostToGo built for that wheelbase, and moving one row's car
    # recomputes that row only.
    goals = torch.stack([pose(0, 0, 0), pose(1, 1, 1.0)])
    wall = box(-4.0, 1.0, 1.0, 12.0)[None, None].expand(2, 1, 6)
    mask = torch.ones(2, 1, dtype=torch.bool)
    ctg = CostToGo(SMALL)
    cars = torch.tensor([SMALL.wheelbase, 4.0], dtype=torch.float64)
    assert bool(ctg.update(goals, wall, mask, wheelbase=cars).all())
    for row, car in enumerate(cars.tolist()):
        own = CostToGo(dataclasses.replace(SMALL, wheelbase=car))
        own.update(goals[row:row + 1], wall[row:row + 1], mask[row:row + 1])
        assert torch.equal(ctg.values[row], own.values[0]), row
    assert not torch.equal(ctg.values[0], ctg.values[1])  # a wider turning car: another table
    assert not bool(ctg.update(goals, wall, mask, wheelbase=cars.clone()).any())
    assert ctg.update(goals, wall, mask, wheelbase=torch.tensor([SMALL.wheelbase, 3.0])).tolist() == [False, True]
    assert ctg.update(goals, wall, mask).tolist() == [False, True]  # None = the config's car
    with torch.inference_mode():  # planners update their tables in inference mode ...
        ctg.update(goals, wall, mask, wheelbase=cars)
    assert ctg.update(goals, wall, mask).tolist() == [False, True]  # ... and a caller may outside it
    for bad in (torch.ones(3), torch.tensor([1.0, float("nan")]), torch.tensor([1.0, -2.0]), [2.8, 2.8]):
        with pytest.raises(ValueError, match="wheelbase"):
            ctg.update(goals, wall, mask, wheelbase=bad)


def test_margin_growth_is_the_table_of_the_grown_footprint_and_recomputes_only_that_row():
    # A planner whose collision margin grows (observation noise) grows the lattice car too: the
    # row's table is the one of a config with those margins, it marks more poses beside an
    # obstacle infeasible (never fewer), and changing one row's growth recomputes that row only.
    goals = torch.stack([pose(0, 0, 0), pose(0, 0, 0)])
    wall = box(0.0, 2.4, 8.0, 1.0)[None, None].expand(2, 1, 6)  # a long obstacle beside the goal
    mask = torch.ones(2, 1, dtype=torch.bool)
    ctg = CostToGo(SMALL)
    growth = torch.tensor([0.0, 0.3], dtype=torch.float64)
    assert bool(ctg.update(goals, wall, mask, margin_growth=growth).all())
    for row, grow in enumerate(growth.tolist()):
        own = CostToGo(dataclasses.replace(SMALL, margin=SMALL.margin + grow))
        own.update(goals[row:row + 1], wall[row:row + 1], mask[row:row + 1])
        assert torch.equal(ctg.values[row], own.values[0]) and torch.equal(ctg.feasible[row], own.feasible[0]), row
    slim, grown = ctg.feasible[0], ctg.feasible[1]
    assert bool((grown <= slim).all()) and int(slim.sum()) > int(grown.sum())
    near = pose(0.0, 1.0, 0.0)  # 0.9 m from the obstacle's edge: free for the slim car only
    slim_value, grown_value = ctg.lookup(torch.stack([near, near])[:, None])[:, 0].tolist()
    assert slim_value < grown_value
    assert not bool(ctg.update(goals, wall, mask, margin_growth=growth.clone()).any())
    assert ctg.update(goals, wall, mask, margin_growth=torch.tensor([0.0, 0.1])).tolist() == [False, True]
    assert ctg.update(goals, wall, mask).tolist() == [False, True]  # None = no growth
    for bad in (torch.ones(3), torch.tensor([0.1, float("nan")]), torch.tensor([0.1, -0.2]), [0.1, 0.1]):
        with pytest.raises(ValueError, match="margin_growth"):
            ctg.update(goals, wall, mask, margin_growth=bad)


def test_non_finite_states_get_the_worst_value_and_outside_grows():
    ctg = table(pose(0, 0, 0))
    bad = pose(0, 0, 0)
    bad[0] = float("nan")
    assert value(ctg, bad) == pytest.approx(SMALL.unreachable)
    near, far = value(ctg, pose(-9.0, 0, 0)), value(ctg, pose(-14.0, 0, 0))
    assert far > near + 4.0


def test_terminal_cost_keeps_crash_below_non_crash():
    cfg = CostConfig(cost_to_go_weight=2.0)
    goal = pose(0, 0, 0)
    states = goal.expand(2, 5, 6).clone()
    obstacles = box(0.0, 0.0, 1.0, 1.0)[None, None].expand(2, 1, 6)
    states[1, :, 0] = 50.0  # far from everything, no crash, worst terminal cost
    ret = trajectory_return(states, goal.expand(2, 6), obstacles, torch.ones(2, 1, dtype=torch.bool), cfg,
                            terminal_cost=torch.tensor([0.0, cfg.cost_to_go.unreachable]))
    assert ret[0] < ret[1]  # the first one sits on the obstacle: crash, even with V = 0
    plain = trajectory_return(states, goal.expand(2, 6), config=cfg)
    with_v = trajectory_return(states, goal.expand(2, 6), config=cfg, terminal_cost=torch.tensor([0.0, 10.0]))
    assert with_v[0] == pytest.approx(plain[0])
    assert with_v[1] == pytest.approx(plain[1] - 20.0)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="cell_size"):
        CostToGoConfig(cell_size=0.0)
    with pytest.raises(ValueError, match="headings"):
        CostToGoConfig(headings=2)
    with pytest.raises(ValueError, match="cost_to_go_weight"):
        CostConfig(cost_to_go_weight=-1.0)
    with pytest.raises(TypeError, match="cost_to_go"):
        CostConfig(cost_to_go=3)


def test_non_finite_states_are_unreachable_not_an_error():
    ctg = table(pose(0.0, 0.0, 0.0))
    bad = torch.stack([pose(1.0, 0.0, 0.0), torch.full((6,), float("nan")),
                       torch.tensor([float("inf"), 0.0, 0.0, 0.0, 1.0, 0.0])])[None]
    v = ctg.lookup(bad).squeeze(0)
    assert v[0] < SMALL.unreachable
    assert v[1] == SMALL.unreachable and v[2] == SMALL.unreachable


def test_fine_lattice_resolves_a_parallel_gap_for_a_wide_turning_car():
    """Why ``FINE_LATTICE`` exists (``evaluation.adaptive_methods``): for a car turning like one
    with 30% less steering (lattice wheelbase 4.3 m), the default lattice values the pose 6 m
    ahead of a 6.3 m kerbside gap, where a reverse-in starts, above the pose beside it (the
    planner then waits beside the gap); at 0.25 m and 32 headings that pose is the cheaper one."""
    length, width, gap = 4.7, 1.9, 6.3
    parked = [box(side * (gap + length) / 2, 0.0, length, width) for side in (-1, 1)]
    kerb = box(0.0, -width / 2 - 0.8, 30.0, 1.0)
    obstacles = torch.stack([*parked, kerb])[None]
    values = []
    for fine in ({}, {"cell_size": 0.25, "headings": 32}):
        ctg = CostToGo(CostToGoConfig(extent=10.0, wheelbase=4.3, **fine))
        ctg.update(pose(0, 0, 0)[None], obstacles, torch.ones(1, 3, dtype=torch.bool),
                   box(0.0, 0.0, gap, width + 0.6)[None])
        values.append(value(ctg, pose(0.0, 2.4, 0.0), pose(6.0, 2.4, 0.0)))
    (coarse_beside, coarse_ahead), (fine_beside, fine_ahead) = values
    assert coarse_ahead > coarse_beside
    assert fine_ahead < fine_beside - 6.0

"""The classical baselines: ``rs+tracker`` (OMPL) and ``nmpc`` (CasADi / IPOPT).

Each test is skipped with a reason when its optional package is missing
(``pip install "ompl>=2.0,<3" "casadi>=3.6,<4"``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_park import contract as K
from torchrl_park.envs import ParkingEnv
from torchrl_park.envs.geometry import boxes_overlap
from torchrl_park.evaluation.episodes import evaluate_policy


def _lot(seed: int = 0):
    env = ParkingEnv("perpendicular", seed=seed)
    td = env.reset()
    return env, td


def _obstacles(td) -> np.ndarray:
    return td[K.OBSTACLES][td[K.OBSTACLES_MASK]].double().numpy()


def _pose(row) -> tuple[float, float, float]:
    row = row.double().numpy()
    return float(row[0]), float(row[1]), math.atan2(row[5], row[4])


# --------------------------------------------------------------------------------------------
# rs+tracker


@pytest.fixture(scope="module")
def rs():
    pytest.importorskip("ompl", reason='rs+tracker needs OMPL: pip install "ompl>=2.0,<3"')
    from torchrl_park.baselines import reeds_shepp

    return reeds_shepp


def test_footprint_checker_matches_project_geometry(rs):
    env, td = _lot()
    spec = rs.VehicleSpec.from_car(env.config.dynamics, env.config.dt)
    obstacles = _obstacles(td)
    checker = rs.FootprintChecker(spec, obstacles, margin=0.1)
    poses = np.random.default_rng(0).uniform([-20, -15, -math.pi], [20, 15, math.pi], (1500, 3))
    fast = np.array([checker.free_rear(*p) for p in poses])
    boxes = spec.footprint(poses[:, 0], poses[:, 1], poses[:, 2], centre=False)
    reference = ~boxes_overlap(boxes[:, None], obstacles[None], 0.1).any(-1)
    assert 0.2 < reference.mean() < 0.9  # both outcomes are exercised
    np.testing.assert_array_equal(fast, reference)


def test_turning_radius_is_the_rear_axle_of_the_centre_referenced_bicycle(rs):
    from torchrl_park.envs.dynamics import CarDynamics
    from torchrl_park.models.bicycle import KinematicBicycleModel

    car = CarDynamics()
    spec = rs.VehicleSpec.from_car(car, 0.1)
    model = KinematicBicycleModel(car, dt=0.1)
    obs = torch.tensor([[0.0, 0.0, 1.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    keep = torch.tensor([[car.drag * 1.0 / car.max_acceleration, 1.0]], dtype=torch.float64)
    centres = []
    for _ in range(100):  # full lock at a constant 1 m/s
        obs = model(obs, keep)
        x, y, h = float(obs[0, 0]), float(obs[0, 1]), math.atan2(float(obs[0, 5]), float(obs[0, 4]))
        rx, ry = spec.rear_from_centre(x, y, h)
        # the rear axle moves along the heading on a circle of radius L / tan(delta) to its left
        centres.append((rx - spec.min_turning_radius * math.sin(h), ry + spec.min_turning_radius * math.cos(h)))
    centres = np.array(centres)
    assert np.abs(centres - centres[0]).max() < 0.02


def test_reeds_shepp_path_is_collision_free_on_a_fixed_lot(rs):
    env, td = _lot(seed=0)
    spec = rs.VehicleSpec.from_car(env.config.dynamics, env.config.dt)
    planner = rs.ReedsSheppPlanner(spec, rs.ReedsSheppConfig(planning_time=0.5, seed=0))
    obstacles = _obstacles(td)
    start, goal = _pose(td[K.OBSERVATION]), _pose(td[K.DESIRED_GOAL])
    path = planner.plan(start, goal, obstacles)
    assert path is not None, "no path within the budget on the fixed lot"
    centre = path.centre(spec)
    np.testing.assert_allclose(centre[0, :2], start[:2], atol=1e-6)
    np.testing.assert_allclose(centre[-1, :2], goal[:2], atol=1e-6)
    assert abs(math.remainder(centre[-1, 2] - goal[2], 2 * math.pi)) < 1e-6
    # dense enough that checking every sample checks the path
    assert np.hypot(*np.diff(path.rear[:, :2], axis=0).T).max() <= 2.5 * planner.config.dense_step
    boxes = spec.footprint(centre[:, 0], centre[:, 1], centre[:, 2])
    hits = boxes_overlap(boxes[:, None, :], obstacles[None, :, :])
    assert not hits.any(), f"{int(hits.any(-1).sum())} sampled poses overlap an obstacle"
    # the segments cover the path and alternate direction at cusps
    assert path.segments[0][0] == 0 and path.segments[-1][1] == len(path.rear) - 1
    for (_, end), (first, _) in zip(path.segments[:-1], path.segments[1:], strict=True):
        assert end == first
    # the car ends nose-in, driving forward into the bay
    assert path.direction[-1] == 1.0


def test_reeds_shepp_planner_refuses_a_blocked_goal(rs):
    env, td = _lot(seed=0)
    spec = rs.VehicleSpec.from_car(env.config.dynamics, env.config.dt)
    planner = rs.ReedsSheppPlanner(spec, rs.ReedsSheppConfig(planning_time=0.2))
    goal = _pose(td[K.DESIRED_GOAL])
    blocker = np.array([goal[0], goal[1], 1.0, 1.0, 1.0, 0.0])
    assert planner.plan(_pose(td[K.OBSERVATION]), goal, np.vstack([_obstacles(td), blocker])) is None


def test_rs_tracker_short_episode_through_the_harness(rs):
    car = ParkingEnv("perpendicular").config
    policy = rs.ReedsSheppTrackerPolicy(car.dynamics, car.dt, rs.ReedsSheppConfig(planning_time=0.5))
    metrics, rollouts = evaluate_policy(lambda: ParkingEnv("perpendicular"), policy, 1,
                                        seed=1_000_000, max_steps=60, progress=False)
    actions = rollouts[0][K.ACTION]
    assert torch.isfinite(actions).all() and actions.abs().max() <= 1.0
    assert actions.abs().sum() > 0  # it moved
    assert not rollouts[0][K.PLANNER_FALLBACK].any()
    assert torch.isfinite(rollouts[0][K.PLANNING_MS]).all()
    assert not metrics[0].collision


def test_rs_tracker_rows_follow_keep_rows_and_reset(rs):
    env = ParkingEnv("perpendicular", batch_size=(2,), seed=3)
    td = env.reset()
    car = env.config
    policy = rs.ReedsSheppTrackerPolicy(car.dynamics, car.dt, rs.ReedsSheppConfig(planning_time=0.3))
    out = policy(td.clone())
    assert out[K.ACTION].shape == (2, 2) and out[K.PLANNER_FALLBACK].shape == (2, 1)
    second = policy._rows[1].path
    assert second is not None
    policy.keep_rows(torch.tensor([1]))
    policy(td[1:].clone())
    assert policy._rows[0].path is second  # row 1's path carried over, not replanned
    unbatched = policy(td[1].clone())
    assert unbatched[K.ACTION].shape == (2,) and unbatched[K.PLANNING_MS].shape == (1,)
    policy.reset()
    assert policy._rows == []


# --------------------------------------------------------------------------------------------
# nmpc


@pytest.fixture(scope="module")
def nmpc():
    pytest.importorskip("casadi", reason='nmpc needs CasADi: pip install "casadi>=3.6,<4"')
    from torchrl_park.baselines import nmpc as module

    car = ParkingEnv("perpendicular").config
    return module, module.NonlinearMPCPolicy(car.dynamics, car.dt)


def test_nmpc_feasible_action_on_a_fixed_state(nmpc):
    module, policy = nmpc
    policy.reset()
    _, td = _lot(seed=0)
    out = policy(td.clone())
    action = out[K.ACTION]
    assert torch.isfinite(action).all() and action.abs().max() <= 1.0
    assert not bool(out[K.PLANNER_FALLBACK])
    # the plan it acts on respects the obstacle constraints: every circle of every knot is
    # outside every box it was given (the circles cover the footprint)
    state = policy._rows[0]
    obstacles = _obstacles(td)
    spec = policy.spec
    boxes = spec.footprint(state.x[0], state.x[1], state.x[2])
    assert not boxes_overlap(boxes[:, None], obstacles[None]).any()


def _boxed_in(td, speed: float = 1.0):
    td = td.clone()
    obs = td[K.OBSERVATION].clone()
    obs[2], obs[3] = speed * obs[4], speed * obs[5]
    td[K.OBSERVATION] = obs
    boxes = td[K.OBSTACLES].clone()
    mask = td[K.OBSTACLES_MASK].clone()
    free = (~mask).nonzero().squeeze(-1)[:2]
    # two boxes over the car's footprint, ahead and behind: no motion escapes them
    for row, sign in zip(free.tolist(), (1.0, -1.0), strict=True):
        boxes[row] = torch.tensor([obs[0] + sign * 1.0 * obs[4], obs[1] + sign * 1.0 * obs[5], 1.5, 1.5, 1.0, 0.0])
        mask[row] = True
    td[K.OBSTACLES], td[K.OBSTACLES_MASK] = boxes, mask
    return td


def test_nmpc_falls_back_cleanly_when_infeasible(nmpc):
    module, policy = nmpc
    policy.reset()
    _, td = _lot(seed=0)
    out = policy(_boxed_in(td, speed=1.0))
    assert bool(out[K.PLANNER_FALLBACK])
    dt, a_max = policy.spec.dt, policy.spec.max_acceleration
    expected = torch.tensor([max(-1.0, -1.0 / (a_max * dt)), 0.0])
    torch.testing.assert_close(out[K.ACTION], expected)
    row = policy._rows[0]
    assert row.u is None or row.unfinished  # no solution kept as a warm start (at most an unfinished iterate)
    # and recovers on a feasible state
    assert not bool(policy(td.clone())[K.PLANNER_FALLBACK])


def test_nmpc_falls_back_on_a_tiny_time_budget(nmpc):
    """A solve that the CPU budget stopped before IPOPT moved (iteration 0) is no plan: the car
    brakes and says so. Whether IPOPT's timer stops a 10 us budget at iteration 0 or only after
    one iteration depends on the machine's speed (a fast, idle one finishes an iteration first),
    so the real tiny-budget solve is checked for either documented outcome, and the iteration-0
    stop is then handed to the policy as IPOPT reports it (the real solve runs; its stats say
    the time ran out before the first iteration)."""
    module, _ = nmpc
    car = ParkingEnv("perpendicular").config
    config = module.NMPCConfig(horizon=6, max_obstacles=2, max_cpu_time=1e-5, cold_cpu_time=1e-5)
    _, td = _lot(seed=0)
    inputs = TensorDict({k: td[k] for k in (K.OBSERVATION, K.DESIRED_GOAL, K.GOAL_SLOT, K.OBSTACLES,
                                            K.OBSTACLES_MASK)}, batch_size=[])
    policy = module.NonlinearMPCPolicy(car.dynamics, car.dt, config)
    out = policy(inputs.clone())
    stats = policy.last_stats
    if bool(out[K.PLANNER_FALLBACK]):
        torch.testing.assert_close(out[K.ACTION], torch.zeros(2))
    else:  # stopped after IPOPT moved, at a feasible iterate: acted on
        assert stats["return_status"] in ("Maximum_CpuTime_Exceeded", "Maximum_Iterations_Exceeded",
                                          "Solve_Succeeded", "Solved_To_Acceptable_Level")
        assert int(stats["iter_count"]) > 0

    class StoppedAtIterationZero:
        def __init__(self, solver):
            self.solver = solver

        def __call__(self, **kwargs):
            return self.solver(**kwargs)

        def stats(self):
            return {**self.solver.stats(), "success": False, "return_status": "Maximum_CpuTime_Exceeded",
                    "iter_count": 0}

    policy = module.NonlinearMPCPolicy(car.dynamics, car.dt, config)
    policy._cold_solver = StoppedAtIterationZero(policy._cold_solver)
    out = policy(inputs.clone())
    assert bool(out[K.PLANNER_FALLBACK])
    torch.testing.assert_close(out[K.ACTION], torch.zeros(2))  # at rest: brake = hold, wheels straight


def test_nmpc_goes_on_from_an_unfinished_cold_start(nmpc):
    """A cold start cut short by its limit (8 IPOPT iterations here, a deterministic stand-in for
    the CPU budget) brakes, and the next decisions continue from its iterate until solved, where
    starting over from rest (``carry_iterate=False``) never gets there."""
    module, _ = nmpc
    car = ParkingEnv("perpendicular").config
    _, td = _lot(seed=0)
    td = TensorDict({k: td[k] for k in (K.OBSERVATION, K.DESIRED_GOAL, K.GOAL_SLOT, K.OBSTACLES, K.OBSTACLES_MASK)},
                    batch_size=[])
    fallbacks = {}
    for carry in (True, False):
        config = module.NMPCConfig(max_iter=8, max_cpu_time=100.0, cold_cpu_time=100.0, carry_iterate=carry)
        policy = module.NonlinearMPCPolicy(car.dynamics, car.dt, config)
        fallbacks[carry] = [bool(policy(td.clone())[K.PLANNER_FALLBACK]) for _ in range(5)]
    assert fallbacks[True][0] and not any(fallbacks[True][-2:]), fallbacks[True]
    assert fallbacks[False] == [True] * 5
    with pytest.raises(TypeError, match="carry_iterate"):
        module.NMPCConfig(carry_iterate=1)
    # the catalogue's ablation row is the restart, its main row the carry
    import torchrl_park.evaluation.catalogue as catalogue
    from torchrl_park.envs.registry import env_spec
    from torchrl_park.evaluation.methods import MethodContext

    context = MethodContext(env=env_spec("perpendicular"), seed=0)
    assert catalogue.build_nmpc(context).config.carry_iterate
    assert not catalogue.build_nmpc_restart(context).config.carry_iterate


def test_nmpc_short_episode_through_the_harness(nmpc):
    """Twelve decisions through evaluate_policy: finite bounded actions, no contact, mostly
    solved. The CPU budgets are generous here: the default 1 s cold start needs ~1.25 s on a
    slow day (then every decision falls back); speed belongs to the benchmarks."""
    module, _ = nmpc
    car = ParkingEnv("perpendicular").config
    policy = module.NonlinearMPCPolicy(car.dynamics, car.dt, module.NMPCConfig(max_cpu_time=2.0, cold_cpu_time=10.0))
    metrics, rollouts = evaluate_policy(lambda: ParkingEnv("perpendicular"), policy, 1,
                                        seed=1_000_000, max_steps=12, progress=False)
    actions = rollouts[0][K.ACTION]
    assert torch.isfinite(actions).all() and actions.abs().max() <= 1.0
    assert not metrics[0].collision
    assert rollouts[0][K.PLANNER_FALLBACK].float().mean() < 0.5


# --------------------------------------------------------------------------------------------
# highway-env parking-v0 (its own car: 5 x 2 m, 5 Hz, +-5 m/s^2, +-45 deg)


def _highway():
    pytest.importorskip("highway_env", reason="highway-env is not installed")
    from torchrl_park.envs import HighwayParkingEnv
    from torchrl_park.models.highway_vehicle import HighwayVehicleParams

    config = {"vehicles_count": 6}
    env = HighwayParkingEnv(config, seed=0)
    params = HighwayVehicleParams.from_config(env.config)
    env.close()
    return (lambda: HighwayParkingEnv(config)), params


@pytest.mark.parametrize("which", ["rs", "nmpc"])
def test_baselines_short_episode_on_highway_parking(which):
    factory, params = _highway()
    if which == "rs":
        pytest.importorskip("ompl", reason='rs+tracker needs OMPL: pip install "ompl>=2.0,<3"')
        from torchrl_park.baselines.reeds_shepp import ReedsSheppConfig, ReedsSheppTrackerPolicy

        policy = ReedsSheppTrackerPolicy(params, config=ReedsSheppConfig(planning_time=0.5))
        assert policy.spec.wheelbase == params.length and policy.spec.dt == pytest.approx(0.2)
    else:
        pytest.importorskip("casadi", reason='nmpc needs CasADi: pip install "casadi>=3.6,<4"')
        from torchrl_park.baselines.nmpc import NMPCConfig, NonlinearMPCPolicy

        policy = NonlinearMPCPolicy(params, config=NMPCConfig(horizon=15))
    metrics, rollouts = evaluate_policy(factory, policy, 1, seed=1_000_000, max_steps=8, progress=False)
    actions = rollouts[0][K.ACTION]
    assert torch.isfinite(actions).all() and actions.abs().max() <= 1.0
    assert actions.abs().sum() > 0
    assert not metrics[0].collision
    assert rollouts[0][K.PLANNER_FALLBACK].float().mean() < 0.5

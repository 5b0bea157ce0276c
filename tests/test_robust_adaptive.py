"""The robust-adaptive planner (issue 13): online set in the loop, any-member safety, the
privileged true-car key, the exact lag-aware car, the methods' prepare/build/pickle."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_park import contract as K
from torchrl_park.envs.dynamics import CarDynamics, DynamicsRandomization
from torchrl_park.envs.parking import ParkingEnv
from torchrl_park.envs.registry import env_spec
from torchrl_park.envs.simulator import PARAM_NAMES, ParkingConfig
from torchrl_park.evaluation.episodes import TUNING_SEED_BASE, evaluate_policy
from torchrl_park.evaluation.mismatch import unknown_car
from torchrl_park.models.greybox import (
    PACKED_COEFFICIENTS,
    ExactCarSet,
    GenericCar,
    dataset_from_rollouts,
    fit_from_dict,
    fit_greybox,
    fit_to_dict,
    greybox_step,
    greybox_step_packed,
    greybox_step_unrolled,
    simulate_free_motion,
    step_coefficients,
)
from torchrl_park.models.greybox import (
    PARAM_NAMES as GREYBOX_PARAMS,
)
from torchrl_park.planning.cem import CEMConfig
from torchrl_park.planning.cost import (
    CostConfig,
    collides,
    discounted_return,
    goal_reward,
    trajectory_return,
)
from torchrl_park.planning.objectives import SafeNominal, WorstCase
from torchrl_park.planning.robust_adaptive import (
    LAG_LIMIT_ABOVE,
    MARGIN_SIGMAS,
    NOISY_POSITION_STD,
    OraclePlanner,
    RobustAdaptivePlanner,
)
from torchrl_park.planning.rollout import rollout_members

SMALL_CEM = CEMConfig.improved(population=16, top_k=4, iterations=1, horizon=8)
LAGGED = CarDynamics(actuation_lag=0.2, steering_gain=0.8, wheelbase=3.1, max_acceleration=2.2, drag=0.4,
                     rolling_resistance=0.05)


def _drive(cars, e, t, seed):
    g = torch.Generator().manual_seed(seed)
    actions = (torch.rand(e, -(-t // 3), 2, generator=g, dtype=torch.float64) * 2 - 1).repeat_interleave(3, 1)[:, :t]
    return simulate_free_motion(cars, torch.zeros(e, 3, dtype=torch.float64), actions), actions


@pytest.fixture(scope="module")
def prior(_one_thread):
    obs, actions = _drive(CarDynamics(), 12, 40, seed=0)
    return fit_greybox(dataset_from_rollouts(obs, actions))


def _planner(prior, **kw):
    spec = env_spec("perpendicular")
    return RobustAdaptivePlanner(prior, SMALL_CEM, CostConfig.for_env(spec, cost_to_go_weight=0.0), **kw)


def test_planner_runs_batched_episodes_and_the_set_shrinks(prior):
    planner = _planner(prior)
    spec = env_spec("perpendicular")
    factory = spec.factory(unknown_car(), seed=TUNING_SEED_BASE, batch_size=2)
    metrics, rollouts = evaluate_policy(factory, planner, 3, TUNING_SEED_BASE + 7, max_steps=14, progress=False)
    assert len(metrics) == 3 and all(m.steps >= 1 for m in metrics)
    for rollout in rollouts:
        for key in (K.SET_THETA, K.SET_THETA_LO, K.SET_THETA_HI, K.HULL_LO, K.HULL_HI, K.PLAN_STATES):
            assert key in rollout.keys(), key
        width = (rollout[K.SET_THETA_HI] - rollout[K.SET_THETA_LO]).sum(-1)
        assert torch.all(width >= 0)
        if rollout.batch_size[0] >= 10:
            # each episode restarts from the wide prior and its own data shrinks the set
            assert float(width[-1]) < 0.8 * float(width[0])
            assert torch.allclose(width[0], rollouts[0][K.SET_THETA_HI][0].sub(rollouts[0][K.SET_THETA_LO][0]).sum())
        assert torch.all(rollout[K.HULL_HI] >= rollout[K.HULL_LO])
        assert rollout[K.PLANNING_MS].gt(0).all()


def test_written_plan_states_are_the_plans_own_rollout(prior):
    """The prediction the planner writes along its plan (kept from the CEM's scoring, no second
    rollout) is the model set's rollout of the plan it returns, from the state it planned from."""
    planner = _planner(prior, filter_state=False)
    env = ParkingEnv("perpendicular", batch_size=(2,), seed=5)
    td = env.reset()
    for _ in range(3):
        out = planner(td.clone())
        assert planner.plan_states is not None
        obs = td[K.OBSERVATION].reshape(2, 6).to(torch.float64)
        again = rollout_members(planner.model, obs, out[K.PLAN].reshape(2, 1, -1, 2).to(torch.float64))[:, :, 0]
        torch.testing.assert_close(out[K.PLAN_STATES].to(torch.float64), again[0], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(out[K.HULL_LO].to(torch.float64), again.amin(0), atol=1e-5, rtol=1e-5)
        td = env.step(out)["next"].clone()


def test_keep_rows_follows_the_remaining_rows(prior):
    planner = _planner(prior)
    env = ParkingEnv("perpendicular", batch_size=(3,), seed=3,
                     config=ParkingConfig(scenario="perpendicular",
                                          randomization=DynamicsRandomization(dict(unknown_car().randomization))))
    td = env.reset()
    for _ in range(6):
        td = env.step(planner(td))["next"].clone()
    counts = planner.adaptive.estimator.count.clone()
    theta = planner.adaptive.theta.clone()
    last = planner._last_obs.clone()
    assert counts.gt(0).all()
    planner.keep_rows(torch.tensor([0, 2]))
    assert torch.equal(planner.adaptive.theta, theta[[0, 2]])
    assert torch.equal(planner._last_obs, last[[0, 2]])
    assert planner.adaptive.batch_size == 2
    out = planner(td[torch.tensor([0, 2])])
    assert out[K.ACTION].shape == (2, 2)
    assert torch.all(planner.adaptive.estimator.count >= counts[[0, 2]])  # went on learning, not restarted
    planner.reset()
    planner(td[torch.tensor([0])])
    assert int(planner.adaptive.estimator.count[0]) == 0  # a fresh set (prior_weight 0 counts no data)


def test_new_goal_restarts_only_that_row(prior):
    planner = _planner(prior)
    env = ParkingEnv("perpendicular", batch_size=(2,), seed=5)
    td = env.reset()
    for _ in range(5):
        td = env.step(planner(td))["next"].clone()
    before = planner.adaptive.estimator.count.clone()
    td[K.DESIRED_GOAL][1] += 1.0  # row 1 starts another episode
    planner(td)
    count = planner.adaptive.estimator.count
    assert int(count[1]) == 0 and int(count[0]) >= int(before[0])
    assert torch.equal(planner.adaptive.actuator[1], torch.zeros(2, dtype=planner.adaptive.actuator.dtype))


class _FakePlanner:
    def __init__(self, cost):
        self.cost = cost

    def _terminal_cost(self, states):
        return None


def test_safe_nominal_counts_a_crash_of_any_member():
    cost = CostConfig(cost_to_go_weight=0.0)
    planner = _FakePlanner(cost)
    h = 4
    xs = torch.linspace(0.0, 1.0, h)
    path = torch.stack([xs, torch.zeros(h), torch.ones(h), torch.zeros(h), torch.ones(h), torch.zeros(h)], -1)
    states = path.expand(3, 1, 2, h, 6).clone()  # K=3 members, B=1, N=2 candidates
    states[2, 0, 1, 2:, 1] = 10.0  # candidate 1: member 2 (not the nominal) drives into the obstacle
    states[1, 0, 0, :, 0] = 9.0  # candidate 0: member 1 far away (no obstacle there): progress ignores it
    goal = torch.tensor([[5.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    obstacles = torch.tensor([[[0.0, 10.0, 1.0, 1.0, 1.0, 0.0]]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    from torchrl_park.planning.objectives import safe_nominal_scores

    scores = safe_nominal_scores(planner, states, goal, obstacles, mask)
    nominal_only = trajectory_return(path, goal[0], obstacles[0], mask[0], cost)
    assert scores.shape == (1, 2)
    assert math.isclose(float(scores[0, 0]), float(nominal_only), rel_tol=1e-6)  # no crash: nominal's return
    assert float(scores[0, 1]) < float(scores[0, 0]) - 1.0  # the member crash counts
    rewards = goal_reward(path, goal[0], cost)
    crash_from_2 = torch.arange(h) >= 2
    expected = discounted_return(rewards, crash_from_2, cost)  # the nominal's rewards, absorbed from step 2
    assert math.isclose(float(scores[0, 1]), float(expected), rel_tol=1e-6)
    with pytest.raises(TypeError, match="model set"):
        SafeNominal().check_model(torch.nn.Linear(2, 2))


def test_privileged_key_is_the_true_car_and_specs_hold():
    ranges = dict(unknown_car().randomization)
    config = ParkingConfig(scenario="perpendicular", randomization=DynamicsRandomization(ranges), expose_car=True)
    env = ParkingEnv(batch_size=(3,), seed=11, config=config)
    check_env_specs(env, seed=0)
    td = env.reset()
    truth = env.dynamics_parameters
    car = td[K.CAR_PARAMS]
    assert car.shape == (3, len(PARAM_NAMES))
    for i, name in enumerate(PARAM_NAMES):
        assert torch.allclose(car[:, i].double(), truth[name].double(), rtol=1e-6), name
    assert len({float(v) for v in car[:, PARAM_NAMES.index("wheelbase")]}) == 3  # three different cars
    td = env.step(td.set(K.ACTION, torch.zeros(3, 2)))
    assert torch.equal(td["next", K.CAR_PARAMS], car)
    plain = ParkingEnv(batch_size=(3,), seed=11, config=dataclasses.replace(config, expose_car=False))
    assert K.CAR_PARAMS not in plain.reset().keys()
    with pytest.raises(TypeError, match="expose_car"):
        ParkingConfig(expose_car=1)


def test_exact_car_set_is_the_simulators_lagged_car():
    obs, actions = _drive(LAGGED, 2, 25, seed=4)
    params = {k: torch.full((2,), float(getattr(LAGGED, k))) for k in PARAM_NAMES}
    model = ExactCarSet(params)
    state = obs[:, 0]
    preds = []
    for t in range(25):
        state = model(state if t == 0 else state[None], actions[:, t])[0]
        preds.append(state)
    assert torch.allclose(torch.stack(preds, 1), obs[:, 1:], atol=1e-9)
    with pytest.raises(ValueError, match="params lacks"):
        ExactCarSet({"wheelbase": torch.ones(1)})


def test_told_oracle_needs_the_key():
    planner = OraclePlanner(SMALL_CEM, CostConfig.for_env(env_spec("perpendicular")))
    env = ParkingEnv("perpendicular", seed=0)
    with pytest.raises(ValueError, match=K.CAR_PARAMS):
        planner(env.reset())
    with pytest.raises(TypeError, match="adapt_cost_to_go"):
        OraclePlanner(SMALL_CEM, adapt_cost_to_go="yes")


def test_vectorised_greybox_step_equals_the_sub_step_loop():
    g = torch.Generator().manual_seed(0)
    theta = GenericCar().theta()[None].repeat(32, 1) * (1 + 0.5 * torch.rand(32, 7, generator=g, dtype=torch.float64))
    theta[:4, 3] = 0.0
    obs = torch.randn(32, 6, generator=g, dtype=torch.float64)
    obs[:, 4:] /= obs[:, 4:].norm(dim=-1, keepdim=True)
    act = torch.rand(32, 2, generator=g, dtype=torch.float64) * 2 - 1
    s = torch.rand(32, 2, generator=g, dtype=torch.float64) * 2 - 1
    fast, fast_s = greybox_step(theta, obs, act, s)
    slow, slow_s = greybox_step_unrolled(theta, obs, act, s)
    assert torch.allclose(fast, slow, atol=1e-12) and torch.allclose(fast_s, slow_s, atol=1e-12)
    # the compiled rollouts' form: precomputed coefficients packed in one tensor
    co = step_coefficients(theta)
    packed, packed_s = greybox_step_packed(torch.stack([co[k] for k in PACKED_COEFFICIENTS]), obs, act, s)
    assert torch.allclose(fast, packed, atol=1e-12) and torch.allclose(fast_s, packed_s, atol=1e-12)


def test_fit_round_trips_through_plain_data(prior):
    data = pickle.loads(pickle.dumps(fit_to_dict(prior)))
    back = fit_from_dict(data)
    assert torch.equal(back.theta, prior.theta)
    assert torch.equal(back.estimator.gram_inv, prior.estimator.gram_inv)
    assert back.config == prior.config and back.prior == prior.prior
    with pytest.raises(TypeError, match="data"):
        fit_from_dict([1])


def test_methods_prepare_build_and_pickle():
    import torchrl_park.evaluation.adaptive_methods as am
    import torchrl_park.evaluation.catalogue  # noqa: F401  (registers them)
    from torchrl_park.evaluation.methods import METHODS, MethodContext

    assert {m.name for m in am.ADAPTIVE_METHODS} <= set(METHODS)
    spec = env_spec("perpendicular")
    ctx = MethodContext(env=spec, seed=0, quick=True)
    artifact = am.prepare_adaptive(ctx)
    again = pickle.loads(pickle.dumps(artifact))
    assert artifact["transitions"] > 0 and artifact["calibration_transitions"] > 0
    assert all(np.isfinite(v) for v in artifact["physical"].values())
    planner = am.build_adaptive(dataclasses.replace(ctx, artifact=again))
    assert isinstance(planner, RobustAdaptivePlanner) and planner.adaptive.num_axes == am.NUM_AXES
    assert planner.adapt_cost_to_go and planner.adaptive.physical_members
    assert planner.noisy_speed_limit == am.NOISY_SPEED_LIMIT == 1.5
    assert am.build_adaptive_half_radius(dataclasses.replace(ctx, artifact=artifact)).noisy_speed_limit == 1.5
    assert planner.margin_sigmas == MARGIN_SIGMAS == 2.0
    wide = am.build_adaptive_half_radius_wide_margin(dataclasses.replace(ctx, artifact=artifact))
    assert wide.margin_sigmas == am.WIDE_MARGIN_SIGMAS == 3.0 and wide.adaptive.radius_scale == am.HALF_RADIUS
    for build in (am.build_adaptive_full_speed, am.build_adaptive_quiet_half_radius):  # 0.5's planners
        assert build(dataclasses.replace(ctx, artifact=artifact)).noisy_speed_limit is None
    raw = am.build_adaptive_raw_members(dataclasses.replace(ctx, artifact=artifact))
    assert raw.adapt_cost_to_go and not raw.adaptive.physical_members
    for build in (am.build_adaptive_nominal_lattice, am.build_adaptive_fixed_noise):  # 0.2's versions, kept
        old = build(dataclasses.replace(ctx, artifact=artifact))
        assert not old.adapt_cost_to_go and not old.adaptive.physical_members
    hull = am.build_adaptive_hull(dataclasses.replace(ctx, artifact=artifact))
    assert isinstance(hull.objective, SafeNominal) and hull.objective.hull_steps == am.HULL_STEPS
    assert isinstance(am.build_told(ctx), OraclePlanner)
    from torchrl_park.planning.robust_adaptive import NOISY_POSITION_STD, STAGING_REACHED

    staged = am.build_adaptive_staged(dataclasses.replace(ctx, artifact=artifact))  # the main job's default
    assert staged.staging_distance == am.STAGING_DISTANCE and staged.relax_margin
    assert staged.adaptive.noisy_radius_scale is None
    centre = am.build_adaptive_staged_noisy_centre(dataclasses.replace(ctx, artifact=artifact))
    assert centre.staging_distance == am.STAGING_DISTANCE and centre.adaptive.noisy_radius_scale == 0.0
    assert centre.adaptive.noisy_min_std == NOISY_POSITION_STD == 0.02
    tracked = am.build_adaptive_staged_tracking(dataclasses.replace(ctx, artifact=artifact))
    assert tracked.staging_distance == am.STAGING_DISTANCE and tracked.tracking == am.TRACKING_GAINS
    assert tracked.model.tracking == am.TRACKING_GAINS and staged.tracking is None and staged.model.tracking is None
    assert tracked.staging_release == am.TRACKING_RELEASE and staged.staging_release == STAGING_REACHED
    held = am.build_adaptive_staged_tracking_reserve(dataclasses.replace(ctx, artifact=artifact))
    assert held.tracking == am.TRACKING_GAINS and held.model.reserve == held.reserve == am.TRACKING_RESERVE == 0.2
    assert held.staging_release == am.TRACKING_RELEASE and tracked.reserve == staged.model.reserve == 0.0
    offline = am.build_adaptive_staged_offline_car(dataclasses.replace(ctx, artifact=artifact))
    assert offline.staging_distance == am.STAGING_DISTANCE and offline.margin_sigmas == 0.0
    assert offline.noisy_speed_limit is None and offline.adaptive.noisy_radius_scale == 0.0
    assert offline.adaptive.noisy_min_std == NOISY_POSITION_STD and offline.adaptive.noisy_prior is not None
    assert staged.adaptive.noisy_prior is None
    fine = am.build_adaptive_staged_fine_lattice(dataclasses.replace(ctx, artifact=artifact))
    assert fine.base_cost == staged.base_cost and fine.cost_to_go.config == staged.cost_to_go.config  # bay lots: the default
    assert fine.staging_distance == am.STAGING_DISTANCE and fine.relax_margin
    street = env_spec("parallel")
    lattice = am.lattice_cost(street).cost_to_go
    assert (lattice.cell_size, lattice.headings) == (0.25, 32)
    assert (staged.cost_to_go.config.cell_size, staged.cost_to_go.config.headings) == (0.5, 16)
    on_street = am.build_adaptive_staged_fine_lattice(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert on_street.cost_to_go.config == lattice and on_street.base_cost.cost_to_go == lattice
    assert staged.lag_speed_limit is None and on_street.lag_speed_limit is None
    slowed = am.build_adaptive_staged_fine_lattice_lag_limit(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert slowed.lag_speed_limit == am.LAG_SPEED_LIMIT == 1.5 and slowed.cost_to_go.config == lattice
    on_bays = am.build_adaptive_staged_fine_lattice_lag_limit(dataclasses.replace(ctx, artifact=artifact))
    assert on_bays.lag_speed_limit is None and on_bays.base_cost == staged.base_cost  # bay lots: the default
    own = am.build_adaptive_own_noise(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert own.noise_per_row and own.lag_speed_limit == 1.5 and own.cost_to_go.config == lattice
    assert not slowed.noise_per_row and not staged.noise_per_row
    own_on_bays = am.build_adaptive_own_noise(dataclasses.replace(ctx, artifact=artifact))
    assert own_on_bays.noise_per_row and own_on_bays.base_cost == staged.base_cost
    early = am.build_adaptive_own_noise_early_limit(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert early.noise_per_row and early.noisy_speed_above == am.EARLY_LIMIT_ABOVE == 0.012
    assert own.noisy_speed_above == 0.02 and early.lag_speed_limit == 1.5
    slow = am.build_adaptive_own_noise_heavy_slow(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert slow.noise_per_row and slow.heavy_noise_limit == am.HEAVY_NOISE_LIMIT == (0.035, 1.0)
    assert own.heavy_noise_limit is None and slow.noisy_speed_above == 0.02 and slow.lag_speed_limit == 1.5
    mid = am.build_adaptive_own_noise_mid_step(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert isinstance(mid.objective, SafeNominal) and mid.objective.collision_substeps == am.MID_STEP_CHECKS == 2
    assert own.objective.collision_substeps == 1 and mid.noise_per_row and mid.lag_speed_limit == 1.5
    every_lot = am.build_adaptive_mid_step_every_lot_lag_limit(dataclasses.replace(ctx, artifact=artifact))
    mid_on_bays = am.build_adaptive_own_noise_mid_step(dataclasses.replace(ctx, artifact=artifact))
    assert every_lot.lag_speed_limit == 1.5 and mid_on_bays.lag_speed_limit is None  # the bay lots: limited now
    assert every_lot.objective.collision_substeps == 2 and every_lot.noise_per_row
    assert every_lot.base_cost == mid_on_bays.base_cost  # nothing else changes on the bay lots
    every_street = am.build_adaptive_mid_step_every_lot_lag_limit(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert every_street.lag_speed_limit == 1.5 and every_street.cost_to_go.config == lattice  # `parallel`: as /mid-step
    consistent = am.build_adaptive_mid_step_consistent_members(dataclasses.replace(ctx, artifact=artifact))
    assert consistent.adaptive.lag_profile is not None and consistent.adaptive.metric_projection
    assert mid_on_bays.adaptive.lag_profile is None and not mid_on_bays.adaptive.metric_projection
    assert consistent.objective.collision_substeps == 2 and consistent.base_cost == mid_on_bays.base_cost
    rung = am.build_adaptive_consistent_members_footprint_rung(dataclasses.replace(ctx, artifact=artifact))
    assert rung.footprint_rung and rung.relax_margin and not consistent.footprint_rung
    assert rung.adaptive.lag_profile is not None and rung.objective.collision_substeps == 2
    assert rung.base_cost == consistent.base_cost
    step = am.build_adaptive_consistent_members_step_margin(dataclasses.replace(ctx, artifact=artifact))
    assert step.step_noise_margin == am.STEP_NOISE_SIGMAS == 2.0 and consistent.step_noise_margin is None
    assert step.adaptive.lag_profile is not None and step.objective.collision_substeps == 2
    assert step.base_cost == consistent.base_cost and not step.footprint_rung
    assert step.step_margin_cap is None and not step.speed_margin_rung
    guarded = am.build_adaptive_step_margin_cap_relax(dataclasses.replace(ctx, artifact=artifact))
    assert guarded.step_noise_margin == step.step_noise_margin and guarded.step_margin_cap == am.STEP_MARGIN_CAP == 0.1
    assert guarded.speed_margin_rung and guarded.relax_margin and guarded.base_cost == step.base_cost
    slow_bays = am.build_adaptive_consistent_members_slow_approach(dataclasses.replace(ctx, artifact=artifact))
    assert (slow_bays.base_cost.approach_radius, slow_bays.base_cost.approach_speed) == (10.0, 1.5)
    assert dataclasses.replace(slow_bays.base_cost, approach_radius=0.0, approach_speed=math.inf) == consistent.base_cost
    slow_street = am.build_adaptive_consistent_members_slow_approach(dataclasses.replace(ctx, env=street, artifact=artifact))
    consistent_street = am.build_adaptive_mid_step_consistent_members(dataclasses.replace(ctx, env=street, artifact=artifact))
    assert slow_street.base_cost == consistent_street.base_cost  # `parallel`: the default itself
    from torchrl_park.evaluation.mismatch import default_suite, select

    severe = select(default_suite(), ["action_noise_severe"])[0]
    told_noise = am.build_adaptive_told_action_noise(
        dataclasses.replace(ctx, artifact=artifact, eval_env_factory=spec.factory(severe)))
    assert told_noise.prior.config.command_noise == severe.action_noise == 0.25
    assert planner.prior.config.command_noise == 0.0 and artifact["fit"]["config"].get("command_noise", 0.0) == 0.0
    with pytest.raises(ValueError, match="evaluation env"):
        am.build_adaptive_told_action_noise(dataclasses.replace(ctx, artifact=artifact))
    pickle.dumps(am.ADAPTIVE_METHODS)
    with pytest.raises(ValueError, match="artifact"):
        am.build_adaptive(ctx)
    from torchrl_park.evaluation.runner import Job

    job_env = Job(METHODS["oracle+told"], "perpendicular", 0, unknown_car(), num_episodes=1).eval_env_factory()()
    assert K.CAR_PARAMS in job_env.reset().keys()  # the runner builds the privileged env from env_changes
        # told env: same lots as the plain env, plus the key
    told = am.told_env_spec("perpendicular").make(seed=3).reset()
    plain = spec.make(seed=3).reset()
    assert torch.equal(told[K.OBSERVATION], plain[K.OBSERVATION]) and K.CAR_PARAMS in told.keys()


def test_arguments_are_checked(prior):
    with pytest.raises(TypeError, match="prior"):
        RobustAdaptivePlanner("not a fit")
    with pytest.raises(ValueError, match="kind"):
        _planner(prior, kind="cube")
    with pytest.raises(ValueError, match="num_axes"):
        _planner(prior, num_axes=0)
    with pytest.raises(ValueError, match="prior_weight"):
        _planner(prior, prior_weight=2.0)
    with pytest.raises(TypeError, match="adapt_cost_to_go"):
        _planner(prior, adapt_cost_to_go=1)
    for bad in ((1.0, 2.0), (1.0, -1.0, 0.0), (1.0, float("nan"), 0.0), (True, 1.0, 1.0), "fast"):
        with pytest.raises(ValueError, match="tracking"):
            _planner(prior, tracking=bad)
    for bad in (-0.1, 1.0, math.nan, True, "half"):
        with pytest.raises(ValueError, match="reserve"):
            _planner(prior, reserve=bad)
    for bad in (0.0, math.inf, True, "slow"):
        with pytest.raises(ValueError, match="noisy_speed_limit"):
            _planner(prior, noisy_speed_limit=bad)
    for bad in (0.0, -1.0, math.inf, math.nan, True, "slow"):
        with pytest.raises(ValueError, match="lag_speed_limit"):
            _planner(prior, lag_speed_limit=bad)
    for bad in (-1.0, math.inf, math.nan, True, "wide"):
        with pytest.raises(ValueError, match="margin_sigmas"):
            _planner(prior, margin_sigmas=bad)
    with pytest.raises(TypeError, match="lattice_margin"):
        _planner(prior, lattice_margin=1)
    for bad in (0.0, -1.0, math.inf, True, "far"):
        with pytest.raises(ValueError, match="staging_distance"):
            _planner(prior, staging_distance=bad)
    for bad in ((0.0, 0.9), (1.0, 1.0), (1.0,), (math.nan, 0.9), (True, 0.9), "near"):
        with pytest.raises(ValueError, match="staging_release"):
            _planner(prior, staging_distance=6.0, staging_release=bad)
    for bad in (-0.01, math.nan, True, "some"):
        with pytest.raises(ValueError, match="noisy_min_std"):
            _planner(prior, noisy_min_std=bad)


def test_rerun_logger_draws_the_set(tmp_path, prior):
    from torchrl_park.viz.rerun_logger import SET_PARAM_NAMES, RolloutLogger

    assert SET_PARAM_NAMES == GREYBOX_PARAMS
    planner = _planner(prior)
    factory = env_spec("perpendicular").factory(seed=1)
    path = tmp_path / "set.rrd"
    with RolloutLogger(path) as logger:
        evaluate_policy(factory, planner, 1, 1, max_steps=4, progress=False, logger=logger)
    assert path.exists() and path.stat().st_size > 0
    td = TensorDict({K.OBSERVATION: torch.zeros(6), K.SET_THETA: torch.zeros(7)}, [])
    with RolloutLogger(tmp_path / "bad.rrd") as logger, pytest.raises(ValueError, match="together"):
        logger._step_arrays(td)


class _StubIntervals:
    """A sound-box "predictor": candidate 1's box reaches the obstacle at step 1."""

    def rollout(self, observation, actions):
        n, m = actions.shape[:2]
        lo = observation[:, None, :].expand(n, m, 6).clone()
        hi = lo.clone()
        hi[1, 1:, 1] = 10.0  # row 1 = env row 0, candidate 1
        return lo, hi


def test_safe_nominal_hull_steps_count_a_box_that_may_touch():
    from torchrl_park.planning.objectives import _hull_crashes, safe_nominal_scores

    cost = CostConfig(cost_to_go_weight=0.0)
    planner = _FakePlanner(cost)
    planner.interval_model = _StubIntervals
    h = 4
    obs = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    actions = torch.zeros(1, 2, h, 2)
    obstacles = torch.tensor([[[0.0, 10.0, 1.0, 1.0, 1.0, 0.0]]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    crash = _hull_crashes(planner, obs, actions, obstacles, mask, 2)
    assert crash.shape == (1, 2, 2)
    assert crash.tolist() == [[[False, False], [False, True]]]
    states = obs.expand(1, 1, 2, h, 6).clone()
    goal = torch.tensor([[5.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    scores = safe_nominal_scores(planner, states, goal, obstacles, mask, crash)
    assert float(scores[0, 1]) < float(scores[0, 0]) - 1.0
    with pytest.raises(ValueError, match="hull_steps"):
        SafeNominal(hull_steps=-1)
    with pytest.raises(TypeError, match="interval_model"):
        _hull_crashes(_FakePlanner(cost), obs, actions, obstacles, mask, 2)


def test_mid_step_checks_see_a_wall_the_checked_poses_jump():
    # A footprint (4.7 m long) whose predicted poses jump 6 m per step clears a thin wall at
    # x = 3 at both ends of the step; with collision_substeps=2 the pose half-way touches it:
    # a crash from that step on, for the plain margin and for a per-row one.
    from torchrl_park.planning.cost import poses_between
    from torchrl_park.planning.objectives import safe_nominal_scores

    cost = CostConfig(cost_to_go_weight=0.0)
    planner = _FakePlanner(cost)
    obs = torch.tensor([[-6.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    xs = torch.tensor([0.0, 6.0, 12.0])
    path = torch.stack([xs, torch.zeros(3), torch.zeros(3), torch.zeros(3), torch.ones(3), torch.zeros(3)], -1)
    states = path.expand(1, 1, 2, 3, 6).clone()  # K=1, B=1, N=2
    states[0, 0, 1, :, 1] = 5.0  # candidate 1 drives 5 m to the side of the wall: never near it
    goal = torch.tensor([[12.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    wall = torch.tensor([[[3.0, 0.0, 0.1, 1.0, 1.0, 0.0]]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    between = poses_between(obs, states, 2)
    assert between.shape == (1, 1, 2, 3, 1, 6)
    assert torch.allclose(between[0, 0, 0, :, 0, 0], torch.tensor([-3.0, 3.0, 9.0]))
    plain = safe_nominal_scores(planner, states, goal, wall, mask)
    checked = safe_nominal_scores(planner, states, goal, wall, mask, start=obs, substeps=2)
    clear = discounted_return(goal_reward(path, goal[0], cost), None, cost)
    assert math.isclose(float(plain[0, 0]), float(clear), rel_tol=1e-6)  # the poses alone clear the wall
    assert torch.equal(plain[:, 1], checked[:, 1])  # far from it, the extra poses change nothing
    expected = discounted_return(goal_reward(path, goal[0], cost), torch.arange(3) >= 1, cost)
    assert math.isclose(float(checked[0, 0]), float(expected), rel_tol=1e-6)  # crashed from step 1
    planner.row_margin = torch.tensor([0.05], dtype=torch.float64)
    assert torch.allclose(safe_nominal_scores(planner, states, goal, wall, mask, start=obs, substeps=2), checked)
    # The first step's poses come from the planning state: a wall between it and step 0 counts.
    early = torch.tensor([[[-3.0, 0.0, 0.1, 1.0, 1.0, 0.0]]])
    assert float(safe_nominal_scores(planner, states, goal, early, mask, start=obs, substeps=2)[0, 0]) < float(
        safe_nominal_scores(planner, states, goal, early, mask)[0, 0]) - 1.0
    with pytest.raises(ValueError, match="collision_substeps"):
        SafeNominal(collision_substeps=0)
    with pytest.raises(ValueError, match="substeps"):
        poses_between(obs, states, 1)
    with pytest.raises(ValueError, match="start"):
        poses_between(obs[0], states, 2)
    with pytest.raises(ValueError, match="start"):
        safe_nominal_scores(planner, states, goal, wall, mask, substeps=2)


def test_observation_noise_grows_the_margin_and_clean_runs_keep_it(prior):
    # Under the suite's observation noise the planner notices it (anti-correlated innovations),
    # plans from the filtered state, grows its footprint margin and (noisy_speed_limit) limits
    # its speed; on clean observations the cost is the configured one and the planned-from state
    # is the observation itself.
    from torchrl_park.evaluation.mismatch import default_suite, select

    spec = env_spec("perpendicular")
    for name, noisy in (("obs_noise_severe", True), ("nominal", False)):
        planner = _planner(prior, noisy_speed_limit=1.5)
        factory = spec.factory(select(default_suite(), name)[0], seed=TUNING_SEED_BASE + 3, batch_size=2)
        env = factory()
        td = env.reset()
        for _ in range(16):
            out = planner(td)  # the planner has now observed td's observation
            seen = td[K.OBSERVATION].double()
            td = env.step(out)["next"].clone()
        margin = planner.cost.safety_margin - planner.base_cost.safety_margin
        planned_from = planner.adaptive.filtered(seen)
        if noisy:
            assert margin > 0.05 and bool((planner.adaptive.observation_noise()[:, :2] > 0).all())
            assert margin == pytest.approx(MARGIN_SIGMAS * float(planner.adaptive.position_std().max()))
            assert planner.cost.speed_limit == 1.5 and math.isinf(planner.base_cost.speed_limit)
            assert not torch.equal(planned_from, seen)
            assert (planned_from[:, 4:].norm(dim=-1) - 1).abs().max() < 1e-6  # a unit heading
        else:
            assert margin == 0.0 and planner.cost is planner.base_cost
            assert torch.equal(planned_from, seen)


def test_lag_speed_limit_slows_a_lagging_car_and_not_a_prompt_one(prior):
    # Two cars planned side by side, one lagging 0.3 s and one without lag: after 16 decisions
    # the lagging car's set (no offline weight, as the methods') still admits lags beyond
    # LAG_LIMIT_ABOVE and its row is slowed, while the prompt car has its lag pinned down and
    # its row plans at full speed (the limit is each row's own); without the option nothing is.
    spec = env_spec("perpendicular")
    seen = {}
    for option in (1.5, None):
        planner = _planner(prior, lag_speed_limit=option)
        envs = [ParkingEnv(batch_size=(1,), seed=5, config=dataclasses.replace(
            spec.config, dynamics=CarDynamics(actuation_lag=lag))) for lag in (0.3, 0.0)]
        tds = [env.reset() for env in envs]
        for _ in range(16):
            out = planner(torch.cat(tds))
            tds = [env.step(out[i:i + 1])["next"].clone() for i, env in enumerate(envs)]
        seen[option] = (planner._set_max_lag(), planner.row_speed_limit, planner.cost.speed_limit)
    lags, rows, scalar = seen[1.5]
    assert lags[0] > LAG_LIMIT_ABOVE > lags[1]
    assert rows is not None and rows[0] == 1.5 and math.isinf(rows[1]) and math.isinf(scalar)
    lags, rows, scalar = seen[None]
    assert lags[0] > LAG_LIMIT_ABOVE and rows is None and math.isinf(scalar)
    with pytest.raises(ValueError, match="lag_speed_limit needs the SafeNominal"):
        _planner(prior, lag_speed_limit=1.5, objective=WorstCase())


def test_noise_per_row_keeps_a_clean_lot_at_its_own_margin_beside_a_noisy_one(prior):
    # A lot under the suite's observation noise and a clean lot planned side by side for 16
    # decisions. Without the option the noisy lot's deviation grows both footprints and slows
    # both plans; with noise_per_row the noisy row's margin is its own MARGIN_SIGMAS deviations
    # and its plans are slowed, while the clean row keeps the plain margin and no limit. The
    # cost's one margin is the largest row's either way.
    from torchrl_park.evaluation.mismatch import default_suite, select

    spec = env_spec("perpendicular")
    noisy = select(default_suite(), "obs_noise_severe")[0]
    seen = {}
    for option in (True, False):
        planner = _planner(prior, noisy_speed_limit=1.5, noise_per_row=option)
        envs = [spec.factory(noisy, seed=TUNING_SEED_BASE + 3, batch_size=1)(),
                ParkingEnv(batch_size=(1,), seed=TUNING_SEED_BASE + 4, config=spec.config)]
        tds = [env.reset() for env in envs]
        for _ in range(16):
            out = planner(torch.cat(tds))
            tds = [env.step(out[i:i + 1])["next"].clone() for i, env in enumerate(envs)]
        std = planner.adaptive.position_std()
        seen[option] = (std, planner.row_margin, planner.row_speed_limit, planner.cost)
    base = CostConfig.for_env(spec).safety_margin
    std, rows, limits, cost = seen[True]
    assert std[0] > NOISY_POSITION_STD and std[1] == 0.0
    assert rows[0] == pytest.approx(base + MARGIN_SIGMAS * float(std[0])) and rows[1] == base
    assert limits[0] == 1.5 and math.isinf(limits[1]) and math.isinf(cost.speed_limit)
    assert cost.safety_margin == pytest.approx(float(rows.max()))
    std, rows, limits, cost = seen[False]
    assert rows is None and limits is None and cost.speed_limit == 1.5
    assert cost.safety_margin == pytest.approx(base + MARGIN_SIGMAS * float(std.max()))
    with pytest.raises(TypeError, match="noise_per_row"):
        _planner(prior, noise_per_row=1)
    # noisy_speed_above moves the limit's gate: above the noisy row's deviation, no row is slowed
    high = _planner(prior, noisy_speed_limit=1.5, noise_per_row=True, noisy_speed_above=float(seen[True][0][0]) + 0.01)
    assert high._row_speed_limits(seen[True][0]) is None
    assert _planner(prior, noisy_speed_limit=1.5, noise_per_row=True)._row_speed_limits(seen[True][0])[0] == 1.5
    for bad in (-0.1, math.inf, True, "0.01"):
        with pytest.raises(ValueError, match="noisy_speed_above"):
            _planner(prior, noisy_speed_above=bad)
    # heavy_noise_limit: a second, lower limit above a larger deviation, on that row alone
    noisy_std = float(seen[True][0][0])
    two = _planner(prior, noisy_speed_limit=1.5, noise_per_row=True, heavy_noise_limit=(noisy_std - 0.001, 1.0))
    limits = two._row_speed_limits(seen[True][0])
    assert limits[0] == 1.0 and math.isinf(limits[1])
    one = _planner(prior, noisy_speed_limit=1.5, noise_per_row=True, heavy_noise_limit=(noisy_std + 0.001, 1.0))
    assert one._row_speed_limits(seen[True][0])[0] == 1.5
    alone = _planner(prior, noise_per_row=True, heavy_noise_limit=(noisy_std - 0.001, 1.0))  # without the first limit
    assert alone._row_speed_limits(seen[True][0])[0] == 1.0
    with pytest.raises(ValueError, match="needs noise_per_row"):
        _planner(prior, heavy_noise_limit=(0.035, 1.0))
    for bad in ((0.035,), (0.035, 0.0), (-0.1, 1.0), (0.035, math.inf), (True, 1.0), "0.035, 1.0"):
        with pytest.raises(ValueError, match="heavy_noise_limit"):
            _planner(prior, noise_per_row=True, heavy_noise_limit=bad)


def test_prepare_builds_the_tables_before_the_first_decision_and_changes_no_plan(prior):
    # prepare(reset's output) builds each lot's cost-to-go table, so the first decision reuses
    # it (no second build) and plans exactly what a planner that builds it there plans; open
    # road (no obstacles key) needs no table.
    spec = env_spec("perpendicular")
    actions = []
    for prepare in (False, True):
        planner = RobustAdaptivePlanner(prior, SMALL_CEM, CostConfig.for_env(spec))
        td = ParkingEnv(batch_size=(2,), seed=5, config=spec.config).reset()
        if prepare:
            assert planner.prepare(td).tolist() == [True, True] and planner.cost_to_go.recomputed == 2
        actions.append(planner(td)[K.ACTION])
        assert planner.cost_to_go.recomputed == 2
    assert torch.equal(actions[0], actions[1])
    assert planner.prepare(td.exclude(K.OBSTACLES, K.OBSTACLES_MASK)) is None


def test_lattice_follows_the_estimated_turning_circle(prior):
    # A car that turns wider than the nominal one (longer wheelbase, weaker steering): the
    # planner's cost-to-go lattice moves from the prior's car toward the true one as the set
    # learns it; a new episode starts again from the prior's; off, the lattice stays nominal.
    from torchrl_park.models.greybox import lattice_wheelbase

    wide = CarDynamics(wheelbase=3.4, steering_gain=0.8)  # turns like a 4.25 m bicycle at full lock
    spec = env_spec("perpendicular")
    config = dataclasses.replace(spec.config, dynamics=wide)
    cost = CostConfig.for_env(spec, cost_to_go=dataclasses.replace(CostConfig().cost_to_go, extent=10.0))
    lattices = {}
    for adapt in (True, False):
        planner = RobustAdaptivePlanner(prior, SMALL_CEM, cost, adapt_cost_to_go=adapt)
        env = ParkingEnv(batch_size=(2,), seed=5, config=config)
        td = env.reset()
        for _ in range(25):
            td = env.step(planner(td))["next"].clone()
        lattices[adapt] = planner.cost_to_go.wheelbase.clone()
        if adapt:
            start = float(lattice_wheelbase(planner.adaptive.prior.theta[:1], prior.config)[0])
            td[K.DESIRED_GOAL][1] += 1.0  # row 1 starts another episode
            planner(td)
            assert planner.cost_to_go.wheelbase[1] == pytest.approx(start)
    nominal = CostConfig().cost_to_go.wheelbase
    truth = 3.4 / 0.8
    assert torch.equal(lattices[False], torch.full((2,), nominal, dtype=torch.float64))
    assert ((lattices[True] - truth).abs() < 0.5 * abs(truth - nominal)).all(), lattices[True]
    # Under the suite's observation noise the yaw gain is never identified: the lattice stays the
    # prior's (without the gate the wandering estimate rebuilt it almost every decision).
    from torchrl_park.evaluation.mismatch import default_suite, select

    planner = RobustAdaptivePlanner(prior, SMALL_CEM, cost)
    env = spec.factory(select(default_suite(), "obs_noise_severe")[0], seed=TUNING_SEED_BASE + 3, batch_size=2)()
    td = env.reset()
    for _ in range(25):
        td = env.step(planner(td))["next"].clone()
    assert planner.cost_to_go.recomputed == 2
    assert torch.allclose(planner.cost_to_go.wheelbase, torch.full((2,), start, dtype=torch.float64))


def test_lattice_footprint_grows_with_the_margin_under_observation_noise(prior):
    # lattice_margin: once the noise test fires, each row's table is rebuilt for the footprint
    # the planner checks (the margin grown by margin_sigmas sigma), once, and kept while the
    # growth stays within the tolerance; clean observations and the option off keep the
    # config's lattice car. With noisy_radius_scale=0 (the estimate alone under noise) the
    # lattice still stays the prior's car: identification is judged at the quiet radius.
    from torchrl_park.evaluation.mismatch import default_suite, select
    from torchrl_park.planning.robust_adaptive import LATTICE_MARGIN_TOLERANCE

    spec = env_spec("perpendicular")
    cost = CostConfig.for_env(spec, cost_to_go=dataclasses.replace(CostConfig().cost_to_go, extent=10.0))
    noisy = select(default_suite(), "obs_noise_severe")[0]
    growth = {}
    for name, options, condition in (("on", dict(lattice_margin=True, noisy_radius_scale=0.0), noisy),
                                     ("off", {}, noisy), ("clean", dict(lattice_margin=True), None)):
        planner = RobustAdaptivePlanner(prior, SMALL_CEM, cost, margin_sigmas=3.0, **options)
        env = (spec.factory(condition, seed=TUNING_SEED_BASE + 3, batch_size=2)() if condition is not None
               else ParkingEnv(batch_size=(2,), seed=TUNING_SEED_BASE + 3, config=spec.config))
        td = env.reset()
        for _ in range(25):
            td = env.step(planner(td))["next"].clone()
        growth[name] = planner.cost_to_go.margin_growth.clone()
        if name == "on":
            assert planner.cost_to_go.recomputed == 4  # the first build, and one for the grown footprint
            wanted = planner._margin_growth()
            assert wanted > 0.05 and bool(((growth[name] - wanted).abs() <= LATTICE_MARGIN_TOLERANCE).all())
            members = planner.adaptive.member_parameters()  # [K, B, 7]: the (projected) estimate alone
            assert torch.equal(members, members[:1].expand_as(members))
            start = planner.adaptive.prior.theta[:1]
            from torchrl_park.models.greybox import lattice_wheelbase
            assert torch.allclose(planner.cost_to_go.wheelbase,
                                  lattice_wheelbase(start, prior.config).expand(2).to(torch.float64))
        if name == "off":  # the full (half-radius) set: members spread
            members = planner.adaptive.member_parameters()
            assert not torch.equal(members, members[:1].expand_as(members))
    assert bool((growth["on"] > 0).all())
    assert torch.equal(growth["off"], torch.zeros(2, dtype=torch.float64))
    assert torch.equal(growth["clean"], torch.zeros(2, dtype=torch.float64))


def test_noisy_margin_sigmas_applies_above_the_noisy_deviation_only(prior, monkeypatch):
    # margin_sigmas on the noise test's false alarms (a deviation of 0.01 m), noisy_margin_sigmas
    # once the filtered position's deviation exceeds NOISY_POSITION_STD (0.25 m here).
    from torchrl_park.planning.adaptive import AdaptiveCarSet
    from torchrl_park.planning.robust_adaptive import NOISY_POSITION_STD

    td = TensorDict({K.OBSERVATION: torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]]),
                     K.DESIRED_GOAL: torch.tensor([[8.0, -3.0, 0.0, 0.0, 1.0, 0.0]]),
                     K.OBSTACLES: torch.tensor([[[0.0, 30.0, 6.0, 1.0, 1.0, 0.0]]]),
                     K.OBSTACLES_MASK: torch.ones(1, 1, dtype=torch.bool)}, [1])
    for std, factor in ((0.01, 3.0), (0.25, 1.0)):
        assert (std > NOISY_POSITION_STD) == (factor == 1.0)
        monkeypatch.setattr(AdaptiveCarSet, "position_std",
                            lambda self, s=std: torch.full((self.batch_size,), s, dtype=torch.float64))
        planner = _planner(prior, margin_sigmas=3.0, noisy_margin_sigmas=1.0)
        planner(td.clone())
        assert planner.cost.safety_margin == pytest.approx(planner.base_cost.safety_margin + factor * std)
        plain = _planner(prior, margin_sigmas=3.0)
        plain(td.clone())
        assert plain.cost.safety_margin == pytest.approx(plain.base_cost.safety_margin + 3.0 * std)
    for bad in (-1.0, math.inf, True, "wide"):
        with pytest.raises(ValueError, match="noisy_margin_sigmas"):
            _planner(prior, noisy_margin_sigmas=bad)


def _beside_a_parked_car(gap: float, half_width: float) -> TensorDict:
    """Two rows at rest heading +x toward the same goal: row 0's car with a parked car (a box of
    that half-width) ``gap`` m beside it, row 1's with an obstacle far away."""
    parked = [0.0, CarDynamics().width / 2 + gap + half_width, 6.0, half_width, 1.0, 0.0]
    return TensorDict({K.OBSERVATION: torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]] * 2),
                       K.DESIRED_GOAL: torch.tensor([[8.0, -3.0, 0.0, 0.0, 1.0, 0.0]] * 2),
                       K.OBSTACLES: torch.tensor([[parked], [[0.0, 30.0, 6.0, 1.0, 1.0, 0.0]]]),
                       K.OBSTACLES_MASK: torch.ones(2, 1, dtype=torch.bool)}, [2])


def test_a_row_boxed_in_by_the_grown_margin_is_planned_again_at_smaller_margins(prior, monkeypatch):
    """A parked car 0.6 m beside row 0's car, none near row 1's. With a filtered-position std of
    0.25 m the grown margin (0.05 + 3 x 0.25 m) touches it from the first step, so every candidate
    of row 0 crashes. ``relax_margin`` plans that row again at the smaller margins of
    ``RELAX_SIGMAS`` (1 sigma: 0.3 m, then 5 cm), where it has a safe plan; row 1 keeps the
    plan of its first pass exactly."""
    from torchrl_park.planning.adaptive import AdaptiveCarSet

    monkeypatch.setattr(AdaptiveCarSet, "position_std",
                        lambda self: torch.full((self.batch_size,), 0.25, dtype=torch.float64))
    td = _beside_a_parked_car(gap=0.6, half_width=1.0)
    outs = {}
    for relax in (False, True):
        planner = _planner(prior, margin_sigmas=3.0, relax_margin=relax)
        outs[relax] = planner(td.clone())
        assert planner.cost.safety_margin == pytest.approx(planner.base_cost.safety_margin + 0.75)
    assert outs[False][K.PLANNER_NO_SAFE_PLAN].reshape(-1).tolist() == [True, False]
    assert outs[True][K.PLANNER_NO_SAFE_PLAN].reshape(-1).tolist() == [False, False]
    assert torch.equal(outs[True][K.PLAN][1], outs[False][K.PLAN][1])
    assert not torch.equal(outs[True][K.PLAN][0], outs[False][K.PLAN][0])
    # Braking scored as the last resort (through the set's SafeNominal scores): at the grown
    # margin the stop touches from the first step too, so row 0 stays boxed in; row 1 is untouched.
    stopping = RobustAdaptivePlanner(prior, dataclasses.replace(SMALL_CEM, stop_when_boxed=True),
                                     CostConfig.for_env(env_spec("perpendicular"), cost_to_go_weight=0.0),
                                     margin_sigmas=3.0)
    out = stopping(td.clone())
    assert out[K.PLANNER_NO_SAFE_PLAN].reshape(-1).tolist() == [True, False]
    assert torch.equal(out[K.PLAN][1], outs[False][K.PLAN][1])
    with pytest.raises(TypeError, match="relax_margin"):
        _planner(prior, relax_margin=1)


def test_a_row_boxed_in_at_the_costs_own_margin_gets_the_bare_footprint_rung(prior):
    """Clean observations (no grown margin): a parked car 2 cm beside row 0's car, inside the
    cost's 5 cm margin, none near row 1's. Every candidate of row 0 crashes at that margin, and
    ``relax_margin`` alone has no smaller margin to try; ``footprint_rung`` plans the row again
    with no margin, where it has a safe plan; row 1 keeps its first pass's plan exactly."""
    td = _beside_a_parked_car(gap=0.02, half_width=0.5)
    outs = {}
    for rung in (False, True):
        planner = _planner(prior, relax_margin=True, footprint_rung=rung)
        assert planner.base_cost.safety_margin > 0.02
        outs[rung] = planner(td.clone())
        assert planner.cost.safety_margin == planner.base_cost.safety_margin  # restored after the rung
    assert outs[False][K.PLANNER_NO_SAFE_PLAN].reshape(-1).tolist() == [True, False]
    assert outs[True][K.PLANNER_NO_SAFE_PLAN].reshape(-1).tolist() == [False, False]
    assert torch.equal(outs[True][K.PLAN][1], outs[False][K.PLAN][1])
    # the rung's plan clears the parked car with the bare footprint along the whole prediction
    bare = dataclasses.replace(planner.base_cost, safety_margin=0.0)
    states = outs[True][K.PLAN_STATES][0]
    assert not collides(states, td[K.OBSTACLES][0][None].expand(states.shape[0], 1, 6), None, bare).any()
    with pytest.raises(ValueError, match="footprint_rung needs relax_margin"):
        _planner(prior, footprint_rung=True)
    with pytest.raises(TypeError, match="footprint_rung"):
        _planner(prior, relax_margin=True, footprint_rung=1)


def test_staging_pose_first_under_observation_noise_and_the_switch_is_no_new_episode(prior):
    # staging_distance: a noisy row plans to a pose that far out from the goal along its heading
    # until it is on the goal's axis at or inside the pose, square to it, then to the goal (a
    # car nearer the goal but askew is not released); a clean row, a row whose noise test fired
    # with a tiny deviation, and a row whose staging pose is occupied plan to the goal; a new
    # episode stages again. Through env steps the TensorDict keeps the env's goal and the
    # estimator is never restarted by the switch.
    from torchrl_park.evaluation.mismatch import default_suite, select
    from torchrl_park.planning.adaptive import AdaptiveCarSet
    from torchrl_park.planning.robust_adaptive import STAGING_REACHED

    planner = _planner(prior, staging_distance=6.0)
    goal = torch.tensor([[0.0, 10.0, 0.0, 0.0, 0.0, 1.0]] * 2)  # nose-in, heading +y
    stage_xy = torch.tensor([0.0, 4.0])
    far = torch.tensor([[8.0, -2.0, 0.0, 0.0, 1.0, 0.0]] * 2)
    planner.adaptive = AdaptiveCarSet(prior, 2, **planner._set_options)
    planner.adaptive.position_std = lambda: torch.tensor([0.05, 0.0], dtype=torch.float64)  # row 0 noisy
    # the memory of a running episode (else every call is a first decision, which stages)
    planner._last_obs, planner._last_goal = far.double(), goal.clone()
    planner._last_action = torch.zeros(2, 2, dtype=torch.float64)
    planned = planner._staging_goal(far, goal, torch.zeros(2, dtype=torch.bool))
    assert torch.allclose(planned[0, :2], stage_xy) and torch.equal(planned[0, 4:], goal[0, 4:])
    assert torch.equal(planned[1], goal[1])  # clean row: the goal
    askew = torch.tensor([[0.3, 4.2, 0.0, 0.0, 0.5, 0.866]] * 2)  # at the pose, 30 degrees off
    assert torch.allclose(planner._staging_goal(askew, goal, torch.zeros(2, dtype=torch.bool))[0, :2], stage_xy)
    inside_askew = torch.tensor([[1.0, 6.5, 0.0, 0.0, 0.34, 0.94]] * 2)  # 3.5 m nearer the goal, 20 degrees off
    assert torch.allclose(planner._staging_goal(inside_askew, goal, torch.zeros(2, dtype=torch.bool))[0, :2], stage_xy)
    beside = torch.tensor([[1.0, 4.0, 0.0, 0.0, 0.0, 1.0]] * 2)  # square, but 1 m off the goal's axis
    assert STAGING_REACHED[0] < 1.0
    assert torch.allclose(planner._staging_goal(beside, goal, torch.zeros(2, dtype=torch.bool))[0, :2], stage_xy)
    there = torch.tensor([[0.3, 6.5, 0.0, 0.0, 0.0, 1.0]] * 2)  # on the axis inside the pose, square
    assert 0.3 < STAGING_REACHED[0]
    assert torch.equal(planner._staging_goal(there, goal, torch.zeros(2, dtype=torch.bool))[0], goal[0])
    assert torch.equal(planner._staging_goal(far, goal, torch.zeros(2, dtype=torch.bool))[0], goal[0])  # stays released
    again = planner._staging_goal(far, goal, torch.tensor([True, False]))  # a new episode stages again
    assert torch.allclose(again[0, :2], stage_xy)
    # The noise test's false alarms on clean cars (deviations under 0.01 m) do not stage; nor
    # does a staging pose a parked car stands on.
    planner.adaptive.position_std = lambda: torch.tensor([0.009, 0.05], dtype=torch.float64)
    starts = torch.ones(2, dtype=torch.bool)
    fresh = planner._staging_goal(far, goal, starts)
    assert torch.equal(fresh[0], goal[0]) and torch.allclose(fresh[1, :2], stage_xy)
    neighbour = torch.tensor([0.0, 4.0, 2.4, 0.9, 0.0, 1.0])  # a parked car on the staging pose
    fresh = planner._staging_goal(far, goal, starts, neighbour.expand(2, 1, 6), torch.ones(2, 1, dtype=torch.bool))
    assert torch.equal(fresh[1], goal[1])
    moved = neighbour + torch.tensor([30.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    fresh = planner._staging_goal(far, goal, starts, moved.expand(2, 1, 6), torch.ones(2, 1, dtype=torch.bool))
    assert torch.allclose(fresh[1, :2], stage_xy)
    # A looser release (``staging_release``) lets the square car 1 m off the axis go, not one 25 degrees askew.
    loose = _planner(prior, staging_distance=6.0, staging_release=(1.5, 0.94))
    loose.adaptive = AdaptiveCarSet(prior, 2, **loose._set_options)
    loose.adaptive.position_std = lambda: torch.tensor([0.05, 0.0], dtype=torch.float64)
    loose._last_obs, loose._last_goal = far.double(), goal.clone()
    loose._last_action = torch.zeros(2, 2, dtype=torch.float64)
    assert torch.allclose(loose._staging_goal(far, goal, torch.zeros(2, dtype=torch.bool))[0, :2], stage_xy)
    turned = torch.tensor([[0.3, 4.2, 0.0, 0.0, 0.423, 0.906]] * 2)  # on the axis at the pose, 25 degrees off
    assert torch.allclose(loose._staging_goal(turned, goal, torch.zeros(2, dtype=torch.bool))[0, :2], stage_xy)
    assert torch.equal(loose._staging_goal(beside, goal, torch.zeros(2, dtype=torch.bool))[0], goal[0])
    planner._real_goal = goal  # as during a staged decision: the planned goal is not the env's
    assert not bool(planner._starts(far, again, torch.zeros(2, dtype=torch.bool)).any())
    planner._real_goal = None
    assert bool(planner._starts(far, again, torch.zeros(2, dtype=torch.bool))[0])  # without it: a "new" goal

    spec = env_spec("perpendicular")
    planner = RobustAdaptivePlanner(prior, SMALL_CEM, CostConfig.for_env(spec), staging_distance=6.1)
    env = spec.factory(select(default_suite(), "obs_noise_severe")[0], seed=TUNING_SEED_BASE + 3, batch_size=2)()
    td = env.reset()
    counts = []
    for _ in range(20):
        goal_before = td[K.DESIRED_GOAL].clone()
        td = planner(td)
        assert torch.equal(td[K.DESIRED_GOAL], goal_before)
        counts.append(planner.adaptive.estimator.count.clone())
        td = env.step(td)["next"].clone()
    assert bool(planner._staged.all())  # 20 decisions in, both rows still on their way to the pose
    heading = goal_before[:, 4:6].double()
    assert torch.allclose(planner.cost_to_go._goal[:, :2].double(), goal_before[:, :2].double() - 6.1 * heading, atol=1e-5)
    steps = torch.stack(counts).diff(dim=0)
    assert bool((steps > 0).all()), steps.T  # the set grows every step: no restart while staged
    # The staged path checks its inputs as every planner does (named errors, not reshape errors).
    bad = td.clone()
    bad[K.OBSERVATION] = bad[K.OBSERVATION][..., :5]
    with pytest.raises(ValueError, match=K.OBSERVATION):
        planner(bad)
    with pytest.raises(ValueError, match=K.DESIRED_GOAL):
        planner(td.clone().exclude(K.DESIRED_GOAL))
    broken = td.clone()
    broken[K.OBSTACLES][0, 0, 0] = float("nan")
    broken[K.OBSTACLES_MASK][0, 0] = True
    with pytest.raises(ValueError, match=K.OBSTACLES):
        planner(broken)


def test_the_step_noise_margin_grows_with_each_poses_speed():
    """``row_speed_margin [B]`` (m per m/s): a car driving past a thin obstacle 8 cm beside its
    footprint clears it at the plain 5 cm margin; with 2 cm per m/s added it crashes at 3 m/s
    (11 cm) and not at 0.5 m/s (6 cm), with and without the poses within each step, and a row
    without growth (0) is scored as before."""
    from torchrl_park.planning.objectives import safe_nominal_scores

    cost = CostConfig(cost_to_go_weight=0.0)
    side = cost.car_width / 2 + 0.08  # the obstacle's near edge, 8 cm beside the footprint
    wall = torch.tensor([[[0.0, side + 0.05, 20.0, 0.05, 1.0, 0.0]]]).expand(2, 1, 6)
    mask = torch.ones(2, 1, dtype=torch.bool)
    goal = torch.tensor([[3.0, 0.0, 0.0, 0.0, 1.0, 0.0]]).expand(2, 6)
    for speed, touches in ((3.0, True), (0.5, False)):
        xs = torch.arange(1, 4, dtype=torch.float32) * speed * 0.1
        path = torch.stack([xs, torch.zeros(3), torch.full((3,), speed), torch.zeros(3), torch.ones(3),
                            torch.zeros(3)], -1)
        states = path.expand(1, 2, 1, 3, 6).clone()  # K=1, B=2 rows, N=1
        obs = torch.tensor([[0.0, 0.0, speed, 0.0, 1.0, 0.0]]).expand(2, 6)
        planner = _FakePlanner(cost)
        plain = safe_nominal_scores(planner, states, goal, wall, mask, start=obs, substeps=2)
        planner.row_speed_margin = torch.tensor([0.02, 0.0], dtype=torch.float64)
        grown = safe_nominal_scores(planner, states, goal, wall, mask, start=obs, substeps=2)
        assert torch.equal(grown[1], plain[1])  # no growth on row 1
        assert (float(grown[0, 0]) < float(plain[0, 0]) - 1.0) == touches
        assert torch.equal(safe_nominal_scores(planner, states, goal, wall, mask), grown)  # the poses alone say so


def test_step_noise_margin_grows_under_action_noise_only_where_no_observation_noise_is_seen(prior):
    """After 16 decisions of the suite's conditions (two lots each; none before the noise test has
    run for 1 s): under action noise σ 0.25
    the yaw and slip residuals exceed the offline scale and each row the noise test leaves quiet
    grows its margin with speed (a row where it fires falsely, with a filtered deviation under
    1 cm, as it does early in some action-noise episodes, keeps the filter's margin); on the
    nominal car the residuals stay at the offline scale (no growth); under observation noise
    σ 0.15 the residuals are larger still, but the noise test fires and the filter's margin holds
    instead (no growth). Bad options are rejected."""
    from torchrl_park.evaluation.mismatch import default_suite, select

    spec = env_spec("perpendicular")
    planners = {}
    for name in ("action_noise_severe", "nominal", "obs_noise_severe"):
        planner = planners[name] = _planner(prior, step_noise_margin=2.0)
        env = spec.factory(select(default_suite(), name)[0], seed=TUNING_SEED_BASE + 5, batch_size=2)()
        td = env.reset()
        for t in range(16):
            td = env.step(planner(td))["next"].clone()
            if t == 8:  # under 1 s of innovation pairs no row is trusted as quiet yet
                assert not bool(planner.adaptive.quiet_rows().any()) and planner.row_speed_margin is None
        per_speed = planner.adaptive.noise_per_speed
        quiet = planner.adaptive.quiet_rows()
        if name == "action_noise_severe":
            assert bool(quiet.any()) and bool((per_speed[:, 1:] > 0).all())
            assert bool((planner.adaptive.position_std()[~quiet] < 0.01).all())  # false alarms only
            radius = math.hypot(0.5 * planner.base_cost.car_length, 0.5 * planner.base_cost.car_width)
            expected = 2.0 * 0.1 * (radius * per_speed[:, 1] + per_speed[:, 2])
            assert torch.allclose(planner.row_speed_margin, torch.where(quiet, expected, torch.zeros_like(expected)))
            assert bool((planner.row_speed_margin[quiet] > 0.005).all())
        elif name == "nominal":
            assert bool(quiet.all()) and float(per_speed.abs().max()) == 0.0 and planner.row_speed_margin is None
        else:
            assert not bool(quiet.any()) and float(per_speed[:, 1].min()) > 0.1 and planner.row_speed_margin is None
    for bad in (0.0, -1.0, math.inf, True, "2"):
        with pytest.raises(ValueError, match="step_noise_margin"):
            _planner(prior, step_noise_margin=bad)
    with pytest.raises(ValueError, match="step_noise_margin needs online_noise"):
        _planner(prior, step_noise_margin=2.0, online_noise=False)
    with pytest.raises(ValueError, match="step_noise_margin needs the SafeNominal"):
        _planner(prior, step_noise_margin=2.0, objective=WorstCase())
    # step_margin_cap: the last action-noise lots' growth, refused by a cap below it and kept by one above
    planner = planners["action_noise_severe"]
    grown = planner._row_speed_margins()
    largest = float(grown.max())
    planner.step_margin_cap = 0.5 * largest
    capped = planner._row_speed_margins()
    assert capped is None or bool((capped[grown > 0.5 * largest] == 0).all())
    planner.step_margin_cap = 2.0 * largest
    assert torch.equal(planner._row_speed_margins(), grown)
    for bad in (0.0, -1.0, math.inf, True, "2"):
        with pytest.raises(ValueError, match="step_margin_cap"):
            _planner(prior, step_noise_margin=2.0, step_margin_cap=bad)
    with pytest.raises(ValueError, match="need step_noise_margin"):
        _planner(prior, step_margin_cap=0.1)


def test_a_row_boxed_in_by_its_speed_grown_margin_is_planned_again_without_the_growth(prior, monkeypatch):
    """Row 0's car drives at 2 m/s 0.2 m beside a parked car (clear at the cost's 5 cm margin);
    with 1 m of margin per m/s every candidate, braking included, crashes at the first step.
    ``speed_margin_rung`` plans that row again with the same margins and no growth with speed,
    where it has a safe plan; row 1 (no growth, nothing near) keeps its first pass's plan exactly,
    and the speed margin is restored for the next decision."""
    growth = torch.tensor([1.0, 0.0], dtype=torch.float64)
    monkeypatch.setattr(RobustAdaptivePlanner, "_row_speed_margins", lambda self: growth)
    td = _beside_a_parked_car(gap=0.2, half_width=0.5)
    td[K.OBSERVATION][:, 2] = 2.0
    outs = {}
    for rung in (False, True):
        planner = _planner(prior, relax_margin=True, step_noise_margin=2.0, speed_margin_rung=rung)
        outs[rung] = planner(td.clone())
        assert planner.row_speed_margin is growth and planner.cost.safety_margin == planner.base_cost.safety_margin
    assert outs[False][K.PLANNER_NO_SAFE_PLAN].reshape(-1).tolist() == [True, False]
    assert outs[True][K.PLANNER_NO_SAFE_PLAN].reshape(-1).tolist() == [False, False]
    assert torch.equal(outs[True][K.PLAN][1], outs[False][K.PLAN][1])
    states = outs[True][K.PLAN_STATES][0]  # the rung's plan clears the parked car at the cost's margin
    assert not collides(states, td[K.OBSTACLES][0][None].expand(states.shape[0], 1, 6), None, planner.base_cost).any()
    with pytest.raises(ValueError, match="speed_margin_rung needs relax_margin"):
        _planner(prior, step_noise_margin=2.0, speed_margin_rung=True)
    with pytest.raises(ValueError, match="need step_noise_margin"):
        _planner(prior, relax_margin=True, speed_margin_rung=True)
    with pytest.raises(TypeError, match="speed_margin_rung"):
        _planner(prior, relax_margin=True, step_noise_margin=2.0, speed_margin_rung=1)

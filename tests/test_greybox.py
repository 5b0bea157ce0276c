"""The grey-box car: exactness, identification (lag included), model-set layout, interval soundness."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from greybox_data import drive, random_actions
from highway_env.interval import LPV

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.greybox import (
    NUM_PARAMS,
    GenericCar,
    GreyBoxIntervalPredictor,
    GreyBoxModelSet,
    actuator_states,
    calibrate_step_error,
    calibration_step_errors,
    dataset_from_rollouts,
    episodes_from_dataset,
    filter_rate,
    fit_greybox,
    greybox_step,
    hold_reserve,
    interval_rollout,
    lag_from_weight,
    lag_weight,
    lattice_wheelbase,
    lpv_interval_step,
    physical_parameters,
    physical_theta,
    theta_from_dynamics,
    tracking_actions,
)

LAGGED = CarDynamics(actuation_lag=0.2, max_acceleration=2.2, drag=0.35, rolling_resistance=0.15,
                     steering_gain=0.85, wheelbase=3.1)


@pytest.fixture(scope="module")
def lagged_fit(_one_thread):
    obs, actions = drive(LAGGED, 30, 60, seed=0)
    return fit_greybox(dataset_from_rollouts(obs, actions))


def test_generic_prior_is_not_the_nominal_car():
    nominal = physical_parameters(theta_from_dynamics(CarDynamics()))
    generic = physical_parameters(GenericCar().theta())
    for name in ("accel_gain", "drag", "steering_gain", "wheelbase"):
        rel = abs(float(generic[name]) / float(nominal[name]) - 1.0)
        assert 0.15 <= rel <= 0.6, (name, rel)
    assert float(generic["actuation_lag"]) == pytest.approx(GenericCar().actuation_lag, rel=1e-6)
    assert float(nominal["actuation_lag"]) == pytest.approx(0.0, abs=1e-9)


def test_lattice_wheelbase_is_the_turning_circle_of_the_fit(lagged_fit):
    # The lattice car of an estimate turns like the estimate at full command: the wheelbase over
    # the steering gain for the true parameters (lag or not), and near it for a fit on the car's data.
    for car in (CarDynamics(), CarDynamics(wheelbase=3.5), CarDynamics(steering_gain=0.7), LAGGED):
        assert float(lattice_wheelbase(theta_from_dynamics(car))) == pytest.approx(car.wheelbase / car.steering_gain)
    fitted = float(lattice_wheelbase(lagged_fit.estimator.theta[0]))
    assert fitted == pytest.approx(LAGGED.wheelbase / LAGGED.steering_gain, rel=0.05)
    # A lattice with a smaller full lock needs a shorter car to turn as tightly.
    assert float(lattice_wheelbase(theta_from_dynamics(LAGGED), lattice_steering=0.3)) < fitted


def test_physical_theta_keeps_real_cars_and_resplits_the_yaw_gain():
    for car in (CarDynamics(), LAGGED):
        truth = theta_from_dynamics(car)
        assert torch.allclose(physical_theta(truth), truth, atol=1e-12)
    # An ellipsoid point along the command/actuator split: its yaw gain is kept, split by the
    # speed channel's lag weight; a negative yaw gain becomes 0; the speed channel is clamped.
    point = torch.tensor([[1.8, 0.2, 0.1, 0.0, 4.7, -4.5, 1.0], [-1.0, 0.5, -0.2, 0.0, -0.3, 0.1, 0.9]],
                         dtype=torch.float64)
    fixed = physical_theta(point)
    assert fixed[0, 4:6].tolist() == pytest.approx([0.2 * 0.9, 0.2 * 0.1])
    assert fixed[1, 4:6].tolist() == [0.0, 0.0]
    assert fixed[1, 0] == pytest.approx(0.05) and fixed[1, 2] == 0.0


def test_lag_weight_inverts():
    lags = torch.tensor([0.0, 0.02, 0.1, 0.25, 0.6], dtype=torch.float64)
    back = lag_from_weight(lag_weight(lags))
    assert torch.allclose(back, lags, atol=1e-6)


def test_point_model_is_the_simulator_without_lag():
    # Gain 1, no lag: the grey-box structure is the simulator's arithmetic exactly.
    car = CarDynamics(max_acceleration=2.5, drag=0.3, rolling_resistance=0.2, wheelbase=3.0)
    obs, actions = drive(car, 8, 40, seed=1)
    theta = theta_from_dynamics(car)
    pred, _ = greybox_step(theta, obs[:, :-1], actions, torch.zeros_like(actions))
    assert (pred - obs[:, 1:]).abs().max() < 1e-9


def test_identifies_the_lagged_car(lagged_fit):
    est = lagged_fit.physical()
    assert est["actuation_lag"] == pytest.approx(LAGGED.actuation_lag, abs=0.01)
    assert est["accel_gain"] == pytest.approx(LAGGED.max_acceleration, rel=0.02)
    assert est["drag"] == pytest.approx(LAGGED.drag, abs=0.02)
    assert est["rolling_resistance"] == pytest.approx(LAGGED.rolling_resistance, abs=0.02)
    assert est["steering_gain"] == pytest.approx(LAGGED.steering_gain, rel=0.03)
    assert est["wheelbase"] == pytest.approx(LAGGED.wheelbase, rel=0.03)
    # ... and starting from the generic prior, not from the truth.
    assert abs(GenericCar().actuation_lag - LAGGED.actuation_lag) > 0.05


def test_identifies_lag_on_parking_env():
    # The real env (pymunk contact solver, TorchRL collector, dataset layout), free lot.
    from torchrl_park.data import collect_transitions
    from torchrl_park.envs.parking import ParkingEnv
    from torchrl_park.envs.simulator import ParkingConfig

    env = ParkingEnv(config=ParkingConfig(scenario="empty", dynamics=LAGGED, max_episode_steps=100),
                     batch_size=(4,), seed=0)
    data = collect_transitions(env, 1200, seed=0, action_repeat=3, progress=False)
    est = fit_greybox(data).physical()
    assert est["actuation_lag"] == pytest.approx(LAGGED.actuation_lag, abs=0.015)
    assert est["accel_gain"] == pytest.approx(LAGGED.max_acceleration, rel=0.03)
    assert est["wheelbase"] == pytest.approx(LAGGED.wheelbase, rel=0.05)


def test_step_error_bound_and_rms_come_from_the_same_calibration_errors():
    # Each calibration episode is a different car under its own fit: the bound fit_greybox keeps is
    # a quantile of those errors times the inflation; their root mean square (a Kalman filter's
    # process noise, recipes/noise_ablation.py's rms-process) lies far below it.
    cars = [CarDynamics(), LAGGED]
    parts = [drive(car, 4, 40, seed=i) for i, car in enumerate(cars)]
    cal = torch.cat([dataset_from_rollouts(obs, act) for obs, act in parts])
    data = dataset_from_rollouts(*drive(CarDynamics(), 6, 40, seed=5))
    errors = calibration_step_errors(cal)
    assert errors.shape[-1] == 6 and errors.shape[0] > 200 and bool((errors >= 0).all())
    fit = fit_greybox(data, calibration=cal)
    assert torch.equal(fit.step_error, torch.quantile(errors, 1.0, dim=0) * 1.5)
    assert torch.equal(calibrate_step_error(cal, quantile=0.9, inflation=1.0), torch.quantile(errors, 0.9, dim=0))
    rms = errors.pow(2).mean(0).sqrt()
    assert bool((rms < fit.step_error).all())


def test_lag_matters_for_prediction(lagged_fit):
    obs, actions = drive(LAGGED, 10, 50, seed=2)
    theta = lagged_fit.theta
    s = actuator_states(actions, filter_rate(theta))
    with_memory, _ = greybox_step(theta, obs[:, :-1], actions, s)
    # The same car with its actuators assumed at the command (no memory), as the 6-d models do.
    no_memory, _ = greybox_step(theta, obs[:, :-1], actions, actions)
    err_mem = (with_memory - obs[:, 1:])[..., :4].abs().amax()
    err_none = (no_memory - obs[:, 1:])[..., :4].abs().amax()
    assert err_mem < 0.01 and err_none > 5 * err_mem


def test_episodes_split_on_discontinuity():
    obs, actions = drive(CarDynamics(), 2, 5, seed=3)
    ds = dataset_from_rollouts(obs, actions)
    ds["episode"][:] = 0  # one id for both rollouts: continuity must still split them
    ep = episodes_from_dataset(ds)
    assert ep["valid"].shape == (2, 5) and ep["valid"].all()
    assert torch.equal(ep["action"], actions)


def test_model_set_rows_belong_to_env_rows_and_memory_is_carried():
    k, b, n, h = 3, 2, 4, 6
    base = theta_from_dynamics(LAGGED)
    g = torch.Generator().manual_seed(4)
    theta = base * (1 + 0.2 * (torch.rand(k, b, NUM_PARAMS, generator=g, dtype=torch.float64) - 0.5))
    actuator = torch.tensor([[0.5, -0.3], [-0.2, 0.8]], dtype=torch.float64)
    model = GreyBoxModelSet(theta, actuator=actuator)
    obs0 = torch.tensor([[0.0, 0.0, 1.0, 0.0, 1.0, 0.0], [1.0, 2.0, 0.0, -0.5, 0.0, -1.0]], dtype=torch.float64)
    state = obs0[:, None].expand(b, n, 6).reshape(b * n, 6)
    actions = random_actions(b * n, h, seed=5)
    states, s = [], state
    for t in range(h):
        s = model(s, actions[:, t])
        states.append(s)
    traj = torch.stack(states, 2)  # [K, B*N, H, 6]
    assert traj.shape == (k, b * n, h, 6)
    # Reference: member k of env row r // n, stepped with an explicit actuator state.
    for kk in range(k):
        for row in range(b * n):
            env = row // n
            x, a = obs0[env], actuator[env]
            for t in range(h):
                x, a = greybox_step(theta[kk, env], x, actions[row, t], a)
                assert torch.allclose(traj[kk, row, t], x, atol=1e-12)
    # A new shared state restarts from the stored actuator state.
    again = model(state, actions[:, 0])
    assert torch.allclose(again, traj[:, :, 0])


def _members_apart(accel_scale: float, brake: bool = False):
    """A set of three cars with the nominal one first and ``accel_scale`` weaker / stronger
    acceleration (and drag) after it, a shared start, and 40 steps of commands: a second of
    gentle acceleration, turning, then coasting; or, from 2 m/s, full braking throughout."""
    base = theta_from_dynamics(CarDynamics())
    theta = base[None, None].repeat(3, 1, 1)
    theta[1, 0, :2] /= accel_scale
    theta[2, 0, :2] *= accel_scale
    theta[1, 0, 2] *= accel_scale
    start = torch.tensor([[0.0, 0.0, 2.0 if brake else 0.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    actions = torch.tensor([[0.3, 0.3]] * 10 + [[0.0, 0.0]] * 30, dtype=torch.float64)
    if brake:
        actions = torch.tensor([-1.0, 0.3], dtype=torch.float64).expand(40, 2)
    return theta, start, actions


def _roll(model, start, actions):
    state, out = start, []
    for a in actions:
        state = model(state, a[None])
        out.append(state)
    return torch.stack(out, 2)[:, 0]  # [K, H, 6]


def test_tracking_members_follow_the_nominal_and_keep_what_saturation_keeps():
    """With ``tracking`` the members follow member 0's trajectory: member 0 predicts exactly as
    open loop, the others end far nearer it than open loop (cars 40% apart in acceleration); zero gains are open loop exactly; and where the nominal plan already brakes
    at full command the feedback has nothing left to add: the weaker car stops exactly where it
    stops open loop (the stopping distance the set must keep)."""
    theta, start, actions = _members_apart(1.4)
    open_loop = _roll(GreyBoxModelSet(theta), start, actions)
    tracked = _roll(GreyBoxModelSet(theta, tracking=(1 / 3, 2 / 3, 2.0)), start, actions)
    torch.testing.assert_close(tracked[0], open_loop[0], rtol=0, atol=0)
    gap = lambda traj: (traj[1:, -1, :2] - traj[:1, -1, :2]).norm(dim=-1)  # noqa: E731
    assert (gap(open_loop) > 0.8).all()  # the cars do part open loop
    assert (gap(tracked) < 0.35 * gap(open_loop)).all()
    torch.testing.assert_close(_roll(GreyBoxModelSet(theta, tracking=(0.0, 0.0, 0.0)), start, actions), open_loop,
                               rtol=0, atol=0)
    theta, start, actions = _members_apart(1.4, brake=True)
    open_loop = _roll(GreyBoxModelSet(theta), start, actions)
    tracked = _roll(GreyBoxModelSet(theta, tracking=(1 / 3, 2 / 3, 0.0)), start, actions)
    torch.testing.assert_close(tracked[1], open_loop[1], rtol=0, atol=1e-12)  # the weak car: already at -1
    stop = tracked[:, :, 0].amax(1)  # where each car comes to rest (full braking then backs it up)
    assert stop[1] > stop[0] + 0.15  # the weak car still stops farther on than the nominal car


def test_reserve_holds_later_acceleration_commands_only():
    """``reserve``: the rollout's first step keeps the whole command range (what the car
    executes), later acceleration commands are held within ±(1 - reserve), steering never: a
    full brake from 2 m/s predicts the same first step and a longer stop; a coasting turn, the
    same path."""
    theta, start, actions = _members_apart(1.4, brake=True)
    whole = _roll(GreyBoxModelSet(theta), start, actions)
    held = _roll(GreyBoxModelSet(theta, reserve=0.2), start, actions)
    torch.testing.assert_close(held[:, 0], whole[:, 0], rtol=0, atol=0)
    assert (held[:, :, 0].amax(1) > whole[:, :, 0].amax(1) + 0.05).all()
    turn = torch.tensor([0.0, 1.0], dtype=torch.float64).expand(40, 2)
    moving = start.clone()
    moving[0, 2] = 1.5
    torch.testing.assert_close(_roll(GreyBoxModelSet(theta, reserve=0.2), moving, turn),
                               _roll(GreyBoxModelSet(theta), moving, turn), rtol=0, atol=0)
    assert torch.equal(hold_reserve(torch.tensor([[1.0, -1.0], [-0.5, 1.0]]), 0.2),
                       torch.tensor([[0.8, -1.0], [-0.5, 1.0]]))
    for bad in (-0.1, 1.0, math.nan, True, "some"):
        with pytest.raises(ValueError, match="reserve"):
            GreyBoxModelSet(theta, reserve=bad)


def test_tracking_law_signs():
    """``tracking_actions``: a member behind and slower accelerates, one ahead brakes; a member
    turned right of a forward-driving nominal steers left, of a reversing one right; commands
    stay in [-1, 1]."""
    ref = torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0, 0.0], dtype=torch.float64)
    behind = torch.tensor([-0.5, 0.0, 0.8, 0.0, 1.0, 0.0], dtype=torch.float64)
    ahead = torch.tensor([0.5, 0.0, 1.2, 0.0, 1.0, 0.0], dtype=torch.float64)
    c, s = math.cos(-0.2), math.sin(-0.2)
    right = torch.tensor([0.0, 0.0, c, s, c, s], dtype=torch.float64)
    states = torch.stack([ref, behind, ahead, right])[:, None]
    gains = torch.tensor([1 / 3, 2 / 3, 2.0], dtype=torch.float64)
    out = tracking_actions(torch.zeros(4, 1, 2, dtype=torch.float64), states, gains)[:, 0]
    assert out[0].abs().max() == 0 and out[1, 0] > 0.2 and out[2, 0] < -0.2 and out[3, 1] == pytest.approx(0.4)
    reversing = states.clone()
    reversing[:, 0, 2:4] *= -1  # the same poses, driving backwards
    assert tracking_actions(torch.zeros(4, 1, 2, dtype=torch.float64), reversing, gains)[3, 0, 1] == pytest.approx(-0.4)
    full = tracking_actions(torch.ones(4, 1, 2, dtype=torch.float64), states, 10 * gains)
    assert full.abs().max() <= 1.0


def _sample_box(lo, hi, m, g):
    return lo + (hi - lo) * torch.rand(m, *lo.shape, generator=g, dtype=torch.float64)


def test_interval_predictor_is_sound_by_sampling(lagged_fit):
    g = torch.Generator().manual_seed(6)
    lo_p, hi_p = lagged_fit.estimator.box(0.05)
    # Widen the box so the test exercises real parameter spread (and clamped ranges).
    mid, half = 0.5 * (lo_p + hi_p), 0.5 * (hi_p - lo_p) + 0.05 * theta_from_dynamics(LAGGED).abs()
    lo_p, hi_p = mid - half, mid + half
    m, h = 400, 20
    thetas = _sample_box(lo_p[0], hi_p[0], m, g)
    # Half the coordinates snapped to an end of their interval: the extremes are where a
    # bound is most likely to break.
    ends = torch.where(torch.rand(m, NUM_PARAMS, generator=g) < 0.5, lo_p[0], hi_p[0])
    thetas = torch.where(torch.rand(m, NUM_PARAMS, generator=g) < 0.5, ends, thetas)
    x = _sample_box(torch.tensor([-0.1, -0.1, 0.3, -0.2]), torch.tensor([0.1, 0.1, 0.5, 0.4]), m, g)
    obs = torch.stack([x[:, 0], x[:, 1], x[:, 3] * torch.cos(x[:, 2]), x[:, 3] * torch.sin(x[:, 2]),
                       torch.cos(x[:, 2]), torch.sin(x[:, 2])], -1)
    act_state = _sample_box(torch.tensor([-0.3, 0.2]), torch.tensor([0.1, 0.5]), m, g)
    actions = random_actions(1, h, seed=7)[0]
    lo, hi = interval_rollout(lo_p[0], hi_p[0], obs.amin(0), obs.amax(0), actions,
                              act_state.amin(0), act_state.amax(0))
    state, s = obs, act_state
    fill = []
    for t in range(h):
        state, s = greybox_step(thetas, state, actions[t].expand(m, 2), s)
        assert ((state >= lo[t] - 1e-9) & (state <= hi[t] + 1e-9)).all(), t
        fill.append((state.amax(0) - state.amin(0))[:2] / (hi[t] - lo[t])[:2])
    # Not vacuous: the samples fill most of the position box (measured ~0.87 after one step,
    # ~0.47 after 2 s).
    assert (fill[0] > 0.7).all() and (fill[-1] > 0.3).all()


def test_interval_box_stays_tight_over_three_seconds(lagged_fit):
    obs, actions = drive(LAGGED, 6, 30, seed=8)
    lo_p, hi_p = lagged_fit.estimator.box(0.05)
    s0 = torch.zeros(6, 2, dtype=torch.float64)
    model = GreyBoxIntervalPredictor(lo_p.expand(6, NUM_PARAMS), hi_p.expand(6, NUM_PARAMS), actuator=s0,
                                     step_error=lagged_fit.step_error)
    lo, hi = model.rollout(obs[:, 0], actions)
    width = (hi - lo)[..., :2].amax(-1)  # [6, 30]
    assert width[:, -1].max() < 1.0  # metres after 3 s at 10 Hz
    truth = obs[:, 1:]
    assert ((truth >= lo - 1e-9) & (truth <= hi + 1e-9)).all()
    # The 6-d one-step form, chained, re-derives heading/speed each step and grows faster.
    blo, bhi = obs[:, 0], obs[:, 0]
    for t in range(30):
        blo, bhi = model.forward_interval(blo, bhi, actions[:, t], actions[:, t])
    assert ((bhi - blo)[:, :2].amax(-1) >= width[:, -1] - 1e-9).all()


def test_lpv_step_matches_highway_env():
    rng = np.random.default_rng(9)
    n, m, r = 3, 1, 2
    cases, refs = [], []
    for _ in range(4):
        a0 = -np.diag(rng.uniform(0.5, 2.0, n)) + np.abs(rng.normal(0, 0.3, (n, n))) * (1 - np.eye(n))
        da = [rng.normal(0, 0.2, (n, n)) for _ in range(3)]
        b, d = rng.normal(size=(n, m)), rng.normal(size=(n, r))
        u, omega = rng.normal(size=m), np.sort(rng.normal(size=(2, r)), axis=0)
        x0 = rng.normal(size=n)
        x_i = np.stack([x0 - 0.3, x0 + 0.2])
        lpv = LPV(x0, a0, da, b=b, d=d, omega_i=omega, u=u[:, None], x_i=x_i)
        refs.append(lpv.step_interval_predictor(lpv.x_i_t, 0.1))
        cases.append((x_i, a0, np.stack(da), b, u, d, omega))
    stack = [torch.tensor(np.stack(z)) for z in zip(*cases, strict=True)]
    x_i, a0, da, b, u, d, omega = stack
    lo, hi = lpv_interval_step(x_i[:, 0], x_i[:, 1], a0, da, b, u, d, omega[:, 0], omega[:, 1], 0.1)
    ref = np.stack(refs)
    np.testing.assert_allclose(lo.numpy(), ref[:, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(hi.numpy(), ref[:, 1], rtol=1e-12, atol=1e-12)


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="theta"):
        GreyBoxModelSet(torch.zeros(3, 2, 5))
    with pytest.raises(TypeError, match="theta"):
        GreyBoxModelSet(np.zeros((3, 2, 7)))
    model = GreyBoxModelSet(theta_from_dynamics(CarDynamics()).expand(2, 3, NUM_PARAMS))
    with pytest.raises(ValueError, match="multiple"):
        model(torch.zeros(4, 6, dtype=torch.float64), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="actuator"):
        model.set_actuator(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="iterations"):
        fit_greybox(dataset_from_rollouts(*drive(CarDynamics(), 1, 3, 0)), iterations=0)
    with pytest.raises(ValueError, match="theta_lo"):
        interval_rollout(torch.ones(7), torch.zeros(7), torch.zeros(6), torch.zeros(6),
                         torch.zeros(2, 2), torch.zeros(2), torch.zeros(2))
    from torchrl_park.models.greybox import GreyBoxConfig
    with pytest.raises(ValueError, match="substeps"):
        GreyBoxConfig(substeps=0)
    for bad in (-0.1, float("nan"), True):
        with pytest.raises(ValueError, match="command_noise"):
            GreyBoxConfig(command_noise=bad)
    assert math.isfinite(float(GenericCar().theta().sum()))


def test_expected_clipped_command_is_the_mean_of_the_clipped_noisy_command():
    """Against 400k draws of clip(u + e): within 2e-3 everywhere; full lock is weakened by
    sigma / sqrt(2 pi); sigma 0 is the plain clip."""
    from torchrl_park.models.greybox import expected_clipped_command

    g = torch.Generator().manual_seed(0)
    u = torch.linspace(-1.3, 1.3, 27, dtype=torch.float64)
    for sigma in (0.1, 0.25, 0.5):
        draws = (u.clamp(-1, 1)[:, None] + sigma * torch.randn(27, 400_000, generator=g, dtype=torch.float64))
        assert torch.allclose(expected_clipped_command(u, sigma), draws.clamp(-1, 1).mean(1), atol=2e-3)
        assert float(expected_clipped_command(torch.tensor(1.0, dtype=torch.float64), sigma)) == pytest.approx(
            1 - sigma / math.sqrt(2 * math.pi), abs=1e-5)  # the far bound adds < 1e-5
    assert torch.equal(expected_clipped_command(u, 0.0), u.clamp(-1, 1))


def test_a_model_told_of_command_noise_drives_with_the_expected_command():
    """greybox_step with command_noise equals the noise-free step on the expected clipped
    command (the loop reference too), and turns less at full lock than without it."""
    from torchrl_park.models.greybox import (
        GreyBoxConfig,
        expected_clipped_command,
        greybox_step,
        greybox_step_unrolled,
    )

    g = torch.Generator().manual_seed(1)
    theta = GenericCar().theta()[None].repeat(16, 1)
    obs = torch.randn(16, 6, generator=g, dtype=torch.float64)
    obs[:, 2:4] = obs[:, 2:4].abs() + 1.0  # moving forwards
    obs[:, 4:] = torch.tensor([1.0, 0.0], dtype=torch.float64)
    obs[:, 3] = 0.0
    act = torch.ones(16, 2, dtype=torch.float64)
    s = torch.ones(16, 2, dtype=torch.float64)
    noisy = GreyBoxConfig(command_noise=0.25)
    told, told_s = greybox_step(theta, obs, act, s, noisy)
    plain, plain_s = greybox_step(theta, obs, expected_clipped_command(act, 0.25), s, GreyBoxConfig())
    assert torch.allclose(told, plain, atol=1e-12) and torch.allclose(told_s, plain_s, atol=1e-12)
    loop, loop_s = greybox_step_unrolled(theta, obs, act, s, noisy)
    assert torch.allclose(told, loop, atol=1e-12) and torch.allclose(told_s, loop_s, atol=1e-12)
    full, _ = greybox_step(theta, obs, act, s, GreyBoxConfig())
    assert bool((told[:, 5] < full[:, 5]).all())  # less yaw at full lock (sin of the heading)

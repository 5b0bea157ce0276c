"""Members the data does not refute: each car's lag held to the lags at which it reproduces the
speed data (``models.lag_profile``), members moved into the physical region in the set's
own metric (``greybox.project_to_physical``), and the failure both fix (a floored throttle from rest)."""

from __future__ import annotations

import pytest
import torch
from greybox_data import drive, random_actions

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.greybox import (
    MAX_LAG_WEIGHT,
    PARAM_MIN,
    dataset_from_rollouts,
    fit_greybox,
    lag_from_weight,
    lag_weight,
    physical_parameters,
    physical_theta,
    project_to_physical,
    simulate_free_motion,
    transition_features,
)
from torchrl_park.models.lag_profile import MIN_PROFILE_ROWS, LagProfile, lag_grid
from torchrl_park.planning.adaptive import AdaptiveCarSet

NOISE = 0.02  # the offline fit's speed-channel scale on clean ParkingEnv data (m/s^2)


def _observe(cars, actions):
    e = actions.shape[0]
    obs = simulate_free_motion(cars, torch.zeros(e, 3, dtype=torch.float64), actions)
    profile = LagProfile(e)
    for t in range(actions.shape[1]):
        _, _, ok = transition_features(obs[:, t], actions[:, t], obs[:, t + 1], torch.zeros(e, 2), torch.zeros(e))
        profile.observe(obs[:, t], actions[:, t], obs[:, t + 1], ok[:, 0])
    return profile


def _speed_params(cars, scale=1.0):
    return torch.tensor([[[c.max_acceleration * scale, c.drag, c.rolling_resistance]] for c in cars],
                        dtype=torch.float64)


def _full_throttle(e, t):
    actions = torch.zeros(e, t, 2, dtype=torch.float64)
    actions[..., 0] = 1.0
    return actions


CARS = [CarDynamics(actuation_lag=lag, max_acceleration=gain, drag=drag)
        for lag, gain, drag in ((0.0, 3.0, 0.1), (0.05, 2.4, 0.3), (0.1, 3.0, 0.1), (0.25, 3.6, 0.05), (0.5, 2.0, 0.2))]


@pytest.mark.parametrize("start", ["random", "full throttle"])
def test_each_true_car_keeps_its_lag_and_long_lags_are_refuted(start):
    # Random commands and a floored throttle from rest: the true car's lag is inside its bound,
    # and the bound ends well short of the 1.96 s the set's members reached without it.
    actions = random_actions(len(CARS), 40, seed=3) if start == "random" else _full_throttle(len(CARS), 40)
    profile = _observe(CARS, actions)
    lo, hi = profile.member_weight_bounds(_speed_params(CARS), NOISE, 0.05)
    truth = lag_weight(torch.tensor([c.actuation_lag for c in CARS], dtype=torch.float64))
    assert bool(((lo[:, 0] <= truth + 1e-12) & (truth <= hi[:, 0] + 1e-12)).all()), (lo, truth, hi)
    longest = lag_from_weight(hi[:, 0])
    assert bool((longest < 2.5 * torch.tensor([c.actuation_lag for c in CARS]) + 0.05).all()), longest


def test_a_wrong_car_gets_the_lag_that_explains_the_data_best_not_every_lag():
    # A member 20% weaker than the car still gets a bounded lag (the one its gain can best
    # reconcile with the data), not the whole range.
    profile = _observe(CARS, random_actions(len(CARS), 40, seed=4))
    lo, hi = profile.member_weight_bounds(_speed_params(CARS, scale=0.8), NOISE, 0.05)
    assert bool((lag_from_weight(hi[:, 0]) < 1.0).all())
    assert bool((hi < MAX_LAG_WEIGHT - 1e-9).all())


def test_few_rows_bound_nothing_and_rows_restart_and_follow_the_live_episodes():
    actions = random_actions(len(CARS), 40, seed=5)
    profile = _observe(CARS, actions[:, : MIN_PROFILE_ROWS - 1])
    lo, hi = profile.member_weight_bounds(_speed_params(CARS), NOISE, 0.05)
    assert torch.equal(lo, torch.zeros_like(lo)) and bool((hi == profile.weights[-1]).all())
    full = _observe(CARS, actions)
    before = full.member_weight_bounds(_speed_params(CARS), NOISE, 0.05)
    assert bool((before[1] < profile.weights[-1]).all())
    # an invalid row adds nothing
    count = full.count.clone()
    obs = torch.zeros(len(CARS), 6, dtype=torch.float64)
    full.observe(obs, actions[:, 0], obs, torch.zeros(len(CARS), dtype=torch.bool))
    assert torch.equal(full.count, count)
    rows = torch.tensor([True, False, False, True, False])
    full.reset(rows)
    assert torch.equal(full.count == 0, rows) and bool((full.actuator[rows] == 0).all())
    full.keep_rows(torch.tensor([1, 2]))
    lo, hi = full.member_weight_bounds(_speed_params(CARS[1:3]), NOISE, 0.05)
    assert full.batch_size == 2 and torch.allclose(hi, before[1][1:3]) and torch.allclose(lo, before[0][1:3])


def test_projection_keeps_points_inside_and_moves_the_others_to_the_nearest_car_in_the_metric():
    g = torch.Generator().manual_seed(0)
    b, m = 3, 32
    centre = torch.tensor([3.0, 0.2, 0.1, 0.05, 0.3, 0.05, 1.0], dtype=torch.float64)
    points = centre + 2.0 * torch.randn(b, m, 7, generator=g, dtype=torch.float64)
    half = torch.randn(b, 7, 7, generator=g, dtype=torch.float64)
    gram = half @ half.transpose(-1, -2) + 0.1 * torch.eye(7, dtype=torch.float64)
    gram[:, :4, 4:] = 0.0  # the set's metric is block-diagonal by channel
    gram[:, 4:, :4] = 0.0
    low = torch.tensor(PARAM_MIN, dtype=torch.float64)
    moved = project_to_physical(points, gram)
    inside = (points >= low).all(-1)
    assert bool(inside.any()) and bool((~inside).any())
    assert torch.equal(moved[inside], points[inside])
    assert bool((moved >= low - 1e-9).all())
    # KKT of min (x - p)^T G (x - p), x >= low on the speed block: zero gradient where free,
    # a gradient pushing against the bound where at it
    grad = torch.einsum("bij,bmj->bmi", gram[:, :4, :4], moved[..., :4] - points[..., :4])
    at_bound = (moved[..., :4] - low[:4]).abs() < 1e-9
    assert bool((grad[~at_bound].abs() < 1e-6).all())
    assert bool((grad[at_bound] > -1e-6).all())
    assert torch.equal(moved[..., 4:6], points[..., 4:6])  # the yaw gains have no bound


def test_physical_theta_holds_the_lag_weight_inside_bounds_and_keeps_the_gain():
    theta = torch.tensor([[0.1, 2.9, 0.1, 0.0, 0.02, 0.3, 1.0], [3.0, 0.0, 0.1, 0.0, 0.35, 0.0, 1.0]],
                         dtype=torch.float64)
    bounded = physical_theta(theta, (torch.tensor([0.05, 0.2]), torch.tensor([0.1, 0.3])))
    w = bounded[:, 1] / (bounded[:, 0] + bounded[:, 1])
    assert torch.allclose(w, torch.tensor([0.1, 0.2], dtype=torch.float64))
    assert torch.allclose(bounded[:, 0] + bounded[:, 1], theta[:, 0] + theta[:, 1])
    assert torch.allclose(bounded[:, 5] / (bounded[:, 4] + bounded[:, 5]), w)
    assert torch.equal(physical_theta(theta), physical_theta(theta, None))


@pytest.fixture(scope="module")
def nominal_fit():
    obs, actions = drive(CarDynamics(), 20, 60, seed=0)
    return fit_greybox(dataset_from_rollouts(obs, actions))


def _members_after_full_throttle(fit, **options):
    e, t = 3, 15
    actions = _full_throttle(e, t)
    actions[1:, :, 1] = torch.tensor([-0.3, 0.3], dtype=torch.float64)[:, None]
    obs = simulate_free_motion(CarDynamics(), torch.zeros(e, 3, dtype=torch.float64), actions)
    online = AdaptiveCarSet(fit, e, prior_weight=0.0, recentre=True, kind="axes", num_axes=2, physical_members=True,
                            radius_scale=0.5, online_noise=True, **options)
    for k in range(t):
        online.observe(obs[:, k], actions[:, k], obs[:, k + 1])
    return physical_parameters(online.member_parameters())


def test_a_floored_throttle_from_rest_no_longer_gives_members_that_cannot_brake(nominal_fit):
    # The nominal car (no lag, 3 m/s^2) floors the throttle from rest to the 3 m/s limit: the
    # clamped set then holds a car of ~1.96 s lag and one of 0.05 m/s^2 gain (neither brakes
    # in time); with both fixes every member brakes like a car the data allows.
    plain = _members_after_full_throttle(nominal_fit)
    assert float(plain["actuation_lag"].max()) > 1.5 and float(plain["accel_gain"].min()) < 0.1
    fixed = _members_after_full_throttle(nominal_fit, lag_profile=True, metric_projection=True)
    assert float(fixed["actuation_lag"].max()) < 0.1, fixed["actuation_lag"]
    assert float(fixed["accel_gain"].min()) > 2.5, fixed["accel_gain"]
    # the estimate itself (member 0) is the same car with and without them
    for name in ("accel_gain", "drag", "steering_gain", "wheelbase"):
        assert torch.allclose(fixed[name][0], plain[name][0])


def test_bad_inputs_name_the_argument(nominal_fit):
    with pytest.raises(ValueError, match="batch_size"):
        LagProfile(0)
    with pytest.raises(ValueError, match="lags"):
        LagProfile(2, lags=torch.tensor([0.0, 0.2, 0.1]))
    with pytest.raises(ValueError, match="size"):
        lag_grid(size=1)
    profile = LagProfile(2)
    with pytest.raises(ValueError, match="params"):
        profile.member_weight_bounds(torch.zeros(2, 3), NOISE, 0.05)
    with pytest.raises(ValueError, match="delta"):
        profile.member_weight_bounds(torch.zeros(2, 1, 3), NOISE, 1.5)
    with pytest.raises(ValueError, match="rows"):
        profile.reset(torch.ones(3, dtype=torch.bool))
    for name in ("lag_profile", "metric_projection"):
        with pytest.raises(ValueError, match=f"{name}.*physical_members"):
            AdaptiveCarSet(nominal_fit, 1, physical_members=False, **{name: True})
        with pytest.raises(TypeError, match=name):
            AdaptiveCarSet(nominal_fit, 1, physical_members=True, **{name: 1})

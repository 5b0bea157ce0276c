"""Online adaptation: RLS = batch LS, anytime coverage of the true parameters, shrinking sets,
per-row restarts, and the coverage helper on held-out car data."""

from __future__ import annotations

import math

import pytest
import torch
from greybox_data import drive

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.confidence import ConfidenceEllipsoid
from torchrl_park.models.greybox import (
    NUM_PARAMS,
    GreyBoxIntervalPredictor,
    GreyBoxModelSet,
    dataset_from_rollouts,
    fit_greybox,
    physical_parameters,
    theta_from_dynamics,
    transition_features,
)
from torchrl_park.planning.adaptive import AdaptiveCarSet, coverage

CAR = CarDynamics(actuation_lag=0.15, max_acceleration=2.4, drag=0.3, rolling_resistance=0.1,
                  steering_gain=0.85, wheelbase=3.0)


@pytest.fixture(scope="module")
def offline(_one_thread):
    obs, actions = drive(CAR, 20, 60, seed=0)
    return fit_greybox(dataset_from_rollouts(obs, actions))


def test_online_updates_equal_batch_least_squares(offline):
    obs, actions = drive(CAR, 3, 25, seed=1)
    online = AdaptiveCarSet(offline, 3)
    rows = []
    for t in range(25):
        phi, y, ok = transition_features(obs[:, t], actions[:, t], obs[:, t + 1], online.actuator, online._q)
        rows.append((phi / online.noise_scale[:, None], y / online.noise_scale, ok))
        online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
    phi = torch.cat([r[0] for r in rows], 1)
    y = torch.cat([r[1] for r in rows], 1)
    ok = torch.cat([r[2] for r in rows], 1)
    batch = online.prior.expand(3)
    batch.fit(phi, y, ok)
    assert torch.allclose(online.theta, batch.theta, atol=1e-9)
    assert torch.allclose(online.estimator.logdet, batch.logdet, atol=1e-8)


def test_true_parameters_covered_at_the_stated_rate_anytime():
    # Synthetic rows from real car features, known theta, Gaussian noise; 400 seeds at once,
    # checked after every update (the bound holds uniformly in time).
    b, steps, delta, noise = 400, 40, 0.05, 0.05
    obs, actions = drive(CAR, 1, steps, seed=2)
    phi, _, ok = transition_features(obs[0, :-1], actions[0], obs[0, 1:], actions[0].roll(1, 0),
                                     torch.tensor(0.5, dtype=torch.float64))
    g = torch.Generator().manual_seed(3)
    theta_true = torch.tensor([2.0, 0.5, 0.3, 0.1, 0.2, 0.1, 0.9], dtype=torch.float64)
    theta_true = theta_true + 0.05 * torch.randn(b, NUM_PARAMS, generator=g, dtype=torch.float64)
    est = ConfidenceEllipsoid(NUM_PARAMS, b, lam=1.0, sigma=noise, bound=1.0,
                              prior_mean=theta_true.mean(0))
    lo0, hi0 = est.box(delta)
    always = torch.ones(b, dtype=torch.bool)
    for t in range(steps):
        rows = phi[t].expand(b, 3, NUM_PARAMS)
        y = (rows * theta_true[:, None]).sum(-1) + noise * torch.randn(b, 3, generator=g, dtype=torch.float64)
        est.update(rows, y, ok[t].expand(b, 3))
        always &= est.contains(theta_true, delta)
    assert always.double().mean() >= 1 - delta
    # The set is informative: the acceleration parameters' intervals shrank to under half.
    lo, hi = est.box(delta)
    assert ((hi - lo)[:, :2] < 0.5 * (hi0 - lo0)[:, :2]).all()
    # And the check can fail: a radius a tenth as large misses the truth most of the time.
    d = theta_true - est.theta
    dist = torch.einsum("bp,bpq,bq->b", d, est.gram, d).sqrt()
    assert (dist <= est.radius(delta) / 10).double().mean() < 0.5


def test_set_shrinks_as_data_arrives(offline):
    obs, actions = drive(CAR, 2, 80, seed=4)
    online = AdaptiveCarSet(offline, 2, prior_weight=0.0)  # only this episode's data
    widths, logdets, lags = [], [], []
    for t in range(80):
        online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
        if t in (9, 29, 79):
            widths.append(online.widths())
            logdets.append(online.estimator.logdet.clone())
            lags.append(physical_parameters(online.theta)["actuation_lag"])
    assert (widths[1] < widths[0]).all() and (widths[2] < widths[1]).all()
    assert (logdets[2] > logdets[1]).all() and (logdets[1] > logdets[0]).all()
    assert ((lags[2] - CAR.actuation_lag).abs() < 0.03).all()


def test_new_episode_restarts_the_row(offline):
    obs, actions = drive(CAR, 2, 10, seed=5)
    online = AdaptiveCarSet(offline, 2, prior_weight=0.1)
    for t in range(10):
        online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
    before = online.theta.clone()
    online.observe(obs[:, 0], actions[:, 0], obs[:, 1], new_episode=torch.tensor([True, False]))
    fresh = AdaptiveCarSet(offline, 2, prior_weight=0.1)
    fresh.observe(obs[:, 0], actions[:, 0], obs[:, 1])
    assert torch.allclose(online.theta[0], fresh.theta[0])
    assert not torch.allclose(online.theta[1], before[1]) and not torch.allclose(online.theta[1], fresh.theta[1])
    assert online.estimator.count[0] == fresh.estimator.count[0]


def test_keep_rows_follows_the_live_episodes(offline):
    obs, actions = drive(CAR, 3, 8, seed=7)
    online = AdaptiveCarSet(offline, 3, prior_weight=0.0)
    for t in range(8):
        online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
    theta, act = online.theta.clone(), online.actuator.clone()
    online.keep_rows(torch.tensor([2, 0]))
    assert online.batch_size == 2 and torch.equal(online.theta, theta[[2, 0]])
    assert torch.equal(online.actuator, act[[2, 0]])
    online.observe(obs[[2, 0], 0], actions[[2, 0], 0], obs[[2, 0], 1])  # still usable


def test_model_sets_for_the_planner(offline):
    online = AdaptiveCarSet(offline, 2, kind="vertices")
    model = online.model_set()
    assert isinstance(model, GreyBoxModelSet) and model.num_members == 2 * NUM_PARAMS + 1
    n = 5
    out = model(torch.zeros(2 * n, 6, dtype=torch.float64), torch.zeros(2 * n, 2, dtype=torch.float64))
    assert out.shape == (model.num_members, 2 * n, 6)
    for kind in ("polytope", "samples", "centre"):
        online_k = AdaptiveCarSet(offline, 2, kind=kind, num_samples=4)
        assert online_k.member_parameters().shape[1:] == (2, NUM_PARAMS)
    interval = online.interval_model()
    assert isinstance(interval, GreyBoxIntervalPredictor)
    lo, hi = interval.rollout(torch.zeros(2 * n, 6, dtype=torch.float64), torch.zeros(2 * n, 4, 2, dtype=torch.float64))
    assert lo.shape == (2 * n, 4, 6) and (hi >= lo).all()


def test_coverage_on_held_out_episodes_of_the_same_car(offline):
    obs, actions = drive(CAR, 6, 40, seed=6)
    held_out = dataset_from_rollouts(obs, actions, first_episode=100)
    result = coverage(offline, held_out, horizon=20, delta=0.05, mode="interval", online=True)
    assert result["one_step"] >= 0.95 and result["trajectory"] >= 0.95
    assert result["position_width_last"] < 1.5  # metres after 2 s
    # A halved radius is a smaller set about the same estimate: a narrower box that holds less.
    half = coverage(offline, held_out, horizon=20, delta=0.05, mode="interval", online=True, radius_scale=0.5)
    assert half["position_width_last"] < result["position_width_last"] and half["trajectory"] <= result["trajectory"]
    # The parameter set alone (no calibrated step error) is too tight to hold the truth:
    # the check can fail, and it says why the error bound exists.
    bare = coverage(offline, held_out, horizon=5, delta=0.05, mode="members", online=True)
    assert 0.0 <= bare["trajectory"] <= bare["one_step"] <= 1.0


def test_radius_scale_shrinks_the_set_about_the_same_estimate(offline):
    obs, actions = drive(CAR, 2, 40, seed=4)
    sets = [AdaptiveCarSet(offline, 2, prior_weight=0.0, kind="axes", radius_scale=r) for r in (1.0, 0.5)]
    for t in range(40):
        for online in sets:
            online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
    full, half = sets
    assert torch.equal(full.theta, half.theta)
    torch.testing.assert_close(half.widths(), 0.5 * full.widths())
    offsets = [online.member_parameters() - online.theta for online in sets]  # [K, B, 7], estimate first
    torch.testing.assert_close(offsets[1], 0.5 * offsets[0])
    truth_far = full.theta + 0.75 * offsets[0][1]  # three quarters along the longest axis: in the full set only
    assert full.estimator.contains(truth_far, full.delta).all() and not half.estimator.contains(truth_far, half.delta).any()


def test_bad_inputs_name_the_argument(offline):
    with pytest.raises(TypeError, match="prior"):
        AdaptiveCarSet("fit", 2)
    with pytest.raises(ValueError, match="batch_size"):
        AdaptiveCarSet(offline, 0)
    for error, word, options in ((ValueError, "kind", {"kind": "hull"}), (ValueError, "delta", {"delta": 1.0}),
                                 (ValueError, "prior_weight", {"prior_weight": 2.0}),
                                 (TypeError, "online_noise", {"online_noise": "yes"}),
                                 (TypeError, "filter_state", {"filter_state": 1}),
                                 (TypeError, "physical_members", {"physical_members": None}),
                                 (ValueError, "noise_prior_count", {"noise_prior_count": 0}),
                                 (ValueError, "radius_scale", {"radius_scale": 0.0}),
                                 (ValueError, "radius_scale", {"radius_scale": 1.5})):
        with pytest.raises(error, match=word):
            AdaptiveCarSet(offline, 1, **options)
    online = AdaptiveCarSet(offline, 2)
    with pytest.raises(ValueError, match="observation"):
        online.observe(torch.zeros(3, 6), torch.zeros(2, 2), torch.zeros(2, 6))
    with pytest.raises(ValueError, match="horizon"):
        coverage(offline, dataset_from_rollouts(*drive(CAR, 1, 5, 0)), horizon=0)


# --- noise-robust estimation: online noise scales and the state filter ---------------------------
def _noisy(obs, sigma, seed):
    g = torch.Generator().manual_seed(seed)
    return obs + sigma * torch.randn(obs.shape, generator=g, dtype=obs.dtype)


def _run(offline, obs, actions, **options):
    online = AdaptiveCarSet(offline, obs.shape[0], prior_weight=0.0, recentre=True, **options)
    for t in range(actions.shape[1]):
        online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
    return online


def test_online_noise_scale_keeps_the_set_honest_under_observation_noise(offline):
    # Observation noise the offline (clean) fit never saw: with its scale the set is confidently
    # wrong; with the scale estimated from the episode's residuals it holds the true car.
    obs, actions = drive(CAR, 16, 100, seed=11)
    noisy = _noisy(obs, 0.05, seed=12)
    truth = theta_from_dynamics(CAR, offline.config).expand(16, -1)
    fixed = _run(offline, noisy, actions)
    online = _run(offline, noisy, actions, online_noise=True)
    assert fixed.estimator.contains(truth, 0.05).double().mean() < 0.5
    assert online.estimator.contains(truth, 0.05).double().mean() >= 0.95
    assert (online.channel_noise > 5 * offline.noise_scale).all()  # the noise was noticed
    assert torch.equal(fixed.channel_noise, offline.noise_scale.expand(16, -1))


def test_physical_members_are_cars_with_one_lag_and_the_same_estimate_gains(offline):
    # Noisy data leave the yaw gain's command/actuator split unknown: the raw axis ends are
    # unphysical (a negative gain on one of them); projected, every member has one lag weight
    # for both actuators and the yaw gain of its ellipsoid point.
    obs, actions = drive(CAR, 4, 40, seed=21)
    noisy = _noisy(obs, 0.15, seed=22)
    raw = _run(offline, noisy, actions, online_noise=True).member_parameters()
    projected = _run(offline, noisy, actions, online_noise=True, physical_members=True).member_parameters()
    assert bool((raw[..., 4:6] < 0).any())
    assert bool((projected[..., 4:6] >= 0).all())
    w_speed = projected[..., 1] / (projected[..., 0] + projected[..., 1])
    w_yaw = projected[..., 5] / (projected[..., 4] + projected[..., 5]).clamp(min=1e-12)
    positive = (projected[..., 4] + projected[..., 5]) > 0
    assert torch.allclose(w_yaw[positive], w_speed[positive].clamp(max=0.97))
    assert torch.allclose(projected[..., 4] + projected[..., 5], (raw[..., 4] + raw[..., 5]).clamp(min=0.0))


def test_online_noise_rss_from_the_sums_equals_the_direct_residuals(offline):
    obs, actions = drive(CAR, 2, 30, seed=13)
    obs = _noisy(obs, 0.02, seed=17)
    online = AdaptiveCarSet(offline, 2, prior_weight=0.0, recentre=True, online_noise=True)
    rows = []
    for t in range(30):
        rows.append(transition_features(obs[:, t], actions[:, t], obs[:, t + 1], online.actuator, online._q))
        online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
    phi = torch.cat([r[0] for r in rows], 1)
    y = torch.cat([r[1] for r in rows], 1)
    ok = torch.stack([r[2] for r in rows], 1)  # [B, T, 3]
    res = (y.reshape(2, 30, 3) - (phi.reshape(2, 30, 3, -1) * online.theta[:, None, None]).sum(-1)) * ok
    n0, base = online.noise_prior_count, offline.noise_scale
    expected = ((n0 * base ** 2 + (res ** 2).sum(1)) / (n0 + ok.sum(1))).sqrt().maximum(base)
    assert torch.allclose(online.channel_noise, expected, rtol=1e-6)
    # Restarted rows forget the episode's residuals.
    online.reset(torch.tensor([True, False]))
    assert torch.equal(online.channel_noise[0], base) and not torch.equal(online.channel_noise[1], base)


def _heading_error(a, b):
    return torch.remainder(torch.atan2(a[:, 5], a[:, 4]) - torch.atan2(b[:, 5], b[:, 4]) + math.pi,
                           2 * math.pi).sub(math.pi).abs()


def test_state_filter_estimates_the_noise_and_beats_the_raw_observation(offline):
    # The extended Kalman filter of the estimated car: it finds the noise level, its position
    # error is under half the raw observation's (the per-coordinate smoother it replaced
    # reached 0.53-0.82 of it on these drives), its heading is better than the observed one, and
    # the position uncertainty it reports (which sets the planner's margin) is the error it makes.
    obs, actions = drive(CAR, 16, 120, seed=14)
    sigma = 0.15
    noisy = _noisy(obs, sigma, seed=15)
    online = AdaptiveCarSet(offline, 16, prior_weight=0.0, recentre=True, online_noise=True, filter_state=True)
    raw, filtered, heading_raw, heading, std = [], [], [], [], []
    for t in range(120):
        online.observe(noisy[:, t], actions[:, t], noisy[:, t + 1])
        if t >= 20:
            estimate = online.filtered(noisy[:, t + 1])
            raw.append((noisy[:, t + 1, :2] - obs[:, t + 1, :2]).norm(dim=-1))
            filtered.append((estimate[:, :2] - obs[:, t + 1, :2]).norm(dim=-1))
            heading_raw.append(_heading_error(noisy[:, t + 1], obs[:, t + 1]))
            heading.append(_heading_error(estimate, obs[:, t + 1]))
            std.append(online.position_std())
    r = online.observation_noise().reshape(16, 3, 2).mean((0, 2))  # position, velocity, heading
    assert (0.7 * sigma ** 2 < r).all() and (r < 1.5 * sigma ** 2).all()  # (the plain mean halved the last two)
    filtered = torch.stack(filtered)
    assert filtered.mean() < 0.45 * torch.stack(raw).mean()
    assert torch.stack(heading).mean() < 0.6 * torch.stack(heading_raw).mean()
    per_axis_rms = filtered.pow(2).mean().sqrt() / math.sqrt(2)
    assert 0.7 < per_axis_rms / torch.stack(std).mean() < 1.5
    assert (online.filtered(noisy[:, -1])[:, 4:].norm(dim=-1) - 1).abs().max() < 1e-9  # a unit heading


def test_state_filter_leaves_clean_observations_bit_for_bit(offline):
    obs, actions = drive(CAR, 3, 60, seed=16)
    online = AdaptiveCarSet(offline, 3, prior_weight=0.0, recentre=True, online_noise=True, filter_state=True)
    for t in range(60):
        online.observe(obs[:, t], actions[:, t], obs[:, t + 1])
        assert torch.equal(online.filtered(obs[:, t + 1]), obs[:, t + 1])
    assert (online.observation_noise() == 0).all()
    online.keep_rows(torch.tensor([1]))
    assert online.state.shape == (1, 6) and online._cross.shape == (1, 6)


def test_noisy_radius_scale_follows_each_rows_noise_test(offline):
    # Row 0 clean, row 1 under observation noise: the per-row factor is the half radius where
    # no noise is seen and the full one where the test fires, about the same estimates.
    obs, actions = drive(CAR, 2, 60, seed=16)
    obs = torch.stack([obs[0], _noisy(obs[1:], 0.1, seed=17)[0]])
    options = dict(online_noise=True, filter_state=True, kind="axes")
    full, half, mixed = (_run(offline, obs, actions, **options, radius_scale=r, noisy_radius_scale=n)
                         for r, n in ((1.0, None), (0.5, None), (0.5, 1.0)))
    assert mixed._ekf_on.tolist() == [False, True]  # the test fired on the noisy row only
    assert torch.equal(mixed.theta, full.theta) and torch.equal(mixed.theta, half.theta)
    widths = mixed.widths()
    torch.testing.assert_close(widths[0], half.widths()[0])
    torch.testing.assert_close(widths[1], full.widths()[1])
    mixed.keep_rows(torch.tensor([1]))
    torch.testing.assert_close(mixed.widths()[0], full.widths()[1])
    mixed.reset()  # a fresh row has seen no noise yet: the half radius
    assert mixed.estimator.radius_scale.tolist() == [0.5]
    # 0 on the noisy row: the estimate alone there (a point set), the clean row's set untouched.
    point = _run(offline, obs, actions, **options, radius_scale=0.5, noisy_radius_scale=0.0)
    torch.testing.assert_close(point.widths()[0], half.widths()[0])
    assert bool((point.widths()[1] == 0).all())
    members = point.member_parameters()  # [K, B, 7]
    assert torch.equal(members[:, 1], point.theta[1].expand_as(members[:, 1]))
    assert not torch.equal(members[:, 0], point.theta[0].expand_as(members[:, 0]))
    # noisy_min_std: the noisy factor only where the filtered position's deviation exceeds it.
    std = float(point.position_std()[1])
    assert std > 0.0 and float(point.position_std()[0]) == 0.0
    below = _run(offline, obs, actions, **options, radius_scale=0.5, noisy_radius_scale=0.0, noisy_min_std=0.5 * std)
    assert bool((below.widths()[1] == 0).all())
    above = _run(offline, obs, actions, **options, radius_scale=0.5, noisy_radius_scale=0.0, noisy_min_std=2.0 * std)
    assert above._ekf_on.tolist() == [False, True]
    torch.testing.assert_close(above.widths(), half.widths())
    for bad in (-0.1, 1.5, True):
        with pytest.raises(ValueError, match="noisy_radius_scale"):
            AdaptiveCarSet(offline, 1, noisy_radius_scale=bad)
    for bad in (-0.01, math.inf, True):
        with pytest.raises(ValueError, match="noisy_min_std"):
            AdaptiveCarSet(offline, 1, noisy_min_std=bad)


def test_noisy_prior_weight_counts_the_offline_data_once_noise_is_seen(offline):
    # Row 0 clean, row 1 under observation noise 0.15: from the noisy row's first decision past
    # the noise test its set is rebuilt on the offline data at full weight (plus the episode's
    # rows, as before); the clean row learns exactly as without the option.
    obs, actions = drive(CAR, 2, 60, seed=18)
    obs = torch.stack([obs[0], _noisy(obs[1:], 0.15, seed=19)[0]])
    options = dict(online_noise=True, filter_state=True, kind="axes", noisy_min_std=0.02)
    plain = _run(offline, obs, actions, **options)
    strong = _run(offline, obs, actions, **options, noisy_prior_weight=1.0)
    assert strong.noisy_prior_rows.tolist() == [False, True]
    assert torch.equal(strong.theta[0], plain.theta[0]) and torch.equal(strong.widths()[0], plain.widths()[0])
    # The noisy row's Gram matrix is the offline data's whole Gram plus the episode's rows.
    added = strong.estimator.gram[1] - strong.noisy_prior.gram[0]
    assert torch.linalg.eigvalsh(added).min() > -1e-9 and added.trace() > 0
    assert torch.equal(strong.noisy_prior.gram[0], offline.estimator.gram.reshape_as(added))
    # Errors-in-variables: the noisy episode's own fit is far from the car, the clean offline fit's near it.
    truth = theta_from_dynamics(CAR, offline.config).reshape(-1)
    assert (strong.theta[1] - truth).norm() < 0.5 * (plain.theta[1] - truth).norm()
    assert (strong.widths()[1] < plain.widths()[1]).all()
    strong.keep_rows(torch.tensor([1]))
    assert strong.noisy_prior_rows.tolist() == [True]
    strong.reset()  # a new episode starts from the usual prior until its own noise test fires
    assert strong.noisy_prior_rows.tolist() == [False]
    assert torch.equal(strong.estimator.gram, strong.prior.gram.expand_as(strong.estimator.gram))
    for value in (1.5, -0.1, True, "1"):
        with pytest.raises(ValueError, match="noisy_prior_weight"):
            AdaptiveCarSet(offline, 1, online_noise=True, noisy_prior_weight=value)
    with pytest.raises(ValueError, match="noisy_prior_weight needs online_noise"):
        AdaptiveCarSet(offline, 1, noisy_prior_weight=1.0)

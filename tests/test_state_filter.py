"""The grey-box car's extended Kalman filter: its state/observation maps, Jacobians and one
predict/correct step, checked against the grey-box step and autograd; how well it filters is
tested through ``AdaptiveCarSet`` (test_adaptive)."""

from __future__ import annotations

import torch

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.models.greybox import (
    GreyBoxConfig,
    filter_rate,
    greybox_step,
    theta_from_dynamics,
)
from torchrl_park.planning import state_filter as sf

CONFIG = GreyBoxConfig()


def _rows(b=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = torch.stack([torch.randn(b, generator=g) * 3, torch.randn(b, generator=g) * 3,
                         (torch.rand(b, generator=g) * 2 - 1) * 3.0, (torch.rand(b, generator=g) * 2 - 1) * 2.0], -1)
    actuator = torch.rand(b, 2, generator=g, dtype=torch.float64) * 2 - 1
    action = torch.rand(b, 2, generator=g, dtype=torch.float64) * 2 - 1
    theta = theta_from_dynamics(CarDynamics(), CONFIG).expand(b, -1).clone()
    return state.double(), actuator, action, theta


def test_state_and_observation_maps_round_trip():
    state, actuator, _, theta = _rows()
    obs = sf.observation_of_state(state, actuator, theta, CONFIG)
    assert obs.shape == (6, 6)
    assert torch.allclose(obs[:, 4:].norm(dim=-1), torch.ones(6, dtype=torch.float64))
    back = sf.state_of_observation(obs)
    wrapped = torch.remainder(back[:, 2] - state[:, 2] + torch.pi, 2 * torch.pi) - torch.pi
    assert torch.allclose(back[:, [0, 1, 3]], state[:, [0, 1, 3]], atol=1e-12)
    assert wrapped.abs().max() < 1e-12


def test_observation_jacobian_equals_autograd():
    state, actuator, _, theta = _rows()
    h = sf.observation_jacobian(state, actuator, theta, CONFIG)
    assert h.shape == (6, 6, sf.STATE_DIM + 7)
    for i in range(state.shape[0]):
        auto = torch.autograd.functional.jacobian(
            lambda z, a=actuator[i]: sf.observation_of_state(z[:4], a, z[4:], CONFIG), torch.cat([state[i], theta[i]]))
        assert torch.allclose(h[i], auto, atol=1e-10)


def _joint(state, theta):
    return torch.cat([state, theta], -1)


def test_predict_moves_like_the_greybox_step_and_adds_the_process_noise():
    state, actuator, action, theta = _rows()
    q = filter_rate(theta, CONFIG)
    d = sf.STATE_DIM + 7
    zero = torch.zeros(6, d, d, dtype=torch.float64)
    process = torch.tensor([1e-4, 2e-4, 3e-4, 4e-4], dtype=torch.float64)
    mean, cov, actuator_next = sf.predict(_joint(state, theta), zero, action, actuator, process, CONFIG, q)
    obs_next, expected_actuator = greybox_step(theta, sf.observation_of_state(state, actuator, theta, CONFIG), action,
                                               actuator, CONFIG, q)
    predicted = sf.observation_of_state(mean[:, :4], actuator_next, theta, CONFIG)
    assert torch.equal(mean[:, 4:], theta)  # constant parameters
    assert torch.allclose(predicted[:, [0, 1, 4, 5]], obs_next[:, [0, 1, 4, 5]], atol=1e-9)
    # The step's velocity points along the last sub-step's start heading, the filter's along the
    # end heading: one sub-step's turn apart (<= 0.02 s of yaw), a small model error it carries.
    assert torch.allclose(predicted[:, 2:4], obs_next[:, 2:4], atol=0.03)
    assert torch.allclose(actuator_next, expected_actuator)
    expected = torch.diag_embed(torch.cat([process, torch.zeros(7, dtype=torch.float64)]).expand(6, d))
    assert torch.allclose(cov, expected, atol=1e-15)  # no state nor parameter doubt yet
    # Parameter doubt flows into the pose: J Cov J^T, more where the car moves, and the pose
    # becomes correlated with the parameters (what lets the observations identify them).
    doubt = zero.clone()
    doubt[:, 4:, 4:] = torch.eye(7, dtype=torch.float64) * 1e-2
    _, cov_theta, _ = sf.predict(_joint(state, theta), doubt, action, actuator, process, CONFIG, q)
    assert torch.equal(cov_theta[:, 4:, 4:], doubt[:, 4:, 4:])  # the parameters' doubt is carried
    assert (torch.linalg.eigvalsh(cov_theta) > -1e-12).all()
    moving = state[:, 3].abs() > 0.5
    assert bool((cov_theta[moving].diagonal(dim1=-2, dim2=-1)[:, :2].sum(-1) > 1e-5).all())
    assert bool((cov_theta[moving][:, :4, 4:].abs().amax((-1, -2)) > 1e-4).all())
    # process_scale multiplies the pose's process noise only.
    _, scaled, _ = sf.predict(_joint(state, theta), zero, action, actuator, process, CONFIG, q,
                              torch.full((6,), 3.0, dtype=torch.float64))
    assert torch.allclose(scaled.diagonal(dim1=-2, dim2=-1), torch.cat([3 * process, torch.zeros(7, dtype=torch.float64)]).expand(6, d))


def test_correct_pulls_toward_the_observation_by_the_relative_noise():
    state, actuator, _, theta = _rows(b=2)
    d = sf.STATE_DIM + 7
    cov = torch.diag_embed(torch.full((2, d), 0.04, dtype=torch.float64))
    obs = sf.observation_of_state(state, actuator, theta, CONFIG).clone()
    obs[:, 0] += 0.3  # the observed x is 0.3 m ahead
    quiet, noisy = torch.full((2, 6), 1e-6, dtype=torch.float64), torch.full((2, 6), 1.0, dtype=torch.float64)
    near, cov_near, nis_near = sf.correct(_joint(state, theta), cov, obs, quiet, actuator, CONFIG)
    far, cov_far, nis_far = sf.correct(_joint(state, theta), cov, obs, noisy, actuator, CONFIG)
    assert torch.allclose(near[:, 0], state[:, 0] + 0.3, atol=1e-3)  # precise observation: taken
    assert ((far[:, 0] - state[:, 0]) < 0.02).all()  # noisy observation: barely moves
    assert (cov_near.diagonal(dim1=-2, dim2=-1)[:, 0] < cov_far.diagonal(dim1=-2, dim2=-1)[:, 0]).all()
    assert (nis_near > nis_far).all()
    assert (torch.linalg.eigvalsh(cov_near) > 0).all() and torch.allclose(cov_near, cov_near.transpose(1, 2))

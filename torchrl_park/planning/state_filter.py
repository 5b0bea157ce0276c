"""An extended Kalman filter of the grey-box car's pose and speed under observation noise.

Why: at observation noise comparable to the collision margin, planning from the raw pose (or
from a per-coordinate smoothing of it) either touches or, with a margin grown to cover the
error, stalls. The car's own dynamics tie the coordinates together -- the observed velocity
says where the car is heading, the heading says where it goes next -- so a filter that
predicts with the current parameter estimate and corrects with all six observed coordinates
at once averages the noise over many steps while the car moves.

The functions work on a vector ``(x, y, psi, v, theta_1..theta_p)`` (signed speed; ``theta``
the grey-box parameters, constant in the prediction) and the env's six observed coordinates
``(x, y, vx, vy, cos psi, sin psi)``, the velocity pointing along the slip direction of the
actuators' steering. ``AdaptiveCarSet`` uses them as a "consider" filter: each step starts
from the set's estimate and covariance, so the parameters' doubt widens the prediction while
the set alone learns them. (Letting the filter re-estimate them -- joint state-parameter
estimation -- was tried and not kept: see docs/RESULTS.md, robust-adaptive control.) Jacobians of the prediction are
central differences of ``greybox_step`` (one batched call), so the filter follows any change of
the grey-box step without a hand-derived derivative; the observation's are analytic.
"""

from __future__ import annotations

import torch

from torchrl_park.models.bicycle import speed_from_observation
from torchrl_park.models.greybox import GreyBoxConfig, _slip_feature, clamp_theta, greybox_step

__all__ = ["STATE_DIM", "correct", "observation_of_state", "observation_jacobian", "predict", "repeat_rows",
           "state_of_observation"]

STATE_DIM = 4
"""``(x, y, psi, v)``; the filter's vector is these and the parameters."""
_EPS_STATE = (1e-5, 1e-5, 1e-6, 1e-5)
_EPS_THETA = 1e-5


def state_of_observation(obs: torch.Tensor) -> torch.Tensor:
    """``[..., 6] -> [..., 4]``: position, heading, signed speed."""
    psi = torch.atan2(obs[..., 5], obs[..., 4])
    return torch.stack([obs[..., 0], obs[..., 1], psi, speed_from_observation(obs)], -1)


def _direction(state: torch.Tensor, actuator: torch.Tensor, theta: torch.Tensor, config: GreyBoxConfig):
    slip = clamp_theta(theta)[..., 6]
    return state[..., 2] + torch.atan(slip * _slip_feature(actuator[..., 1], config))


def observation_of_state(state: torch.Tensor, actuator: torch.Tensor, theta: torch.Tensor,
                         config: GreyBoxConfig) -> torch.Tensor:
    """``[..., 4] -> [..., 6]``: the velocity along the slip direction of the steering actuator."""
    direction = _direction(state, actuator, theta, config)
    v, psi = state[..., 3], state[..., 2]
    return torch.stack([state[..., 0], state[..., 1], v * torch.cos(direction), v * torch.sin(direction),
                        torch.cos(psi), torch.sin(psi)], -1)


def observation_jacobian(state: torch.Tensor, actuator: torch.Tensor, theta: torch.Tensor,
                         config: GreyBoxConfig) -> torch.Tensor:
    """``d observation / d (state, theta)`` ``[..., 6, 4 + p]`` (analytic; only the slip gain
    ``theta_6`` among the parameters turns the observed velocity)."""
    direction = _direction(state, actuator, theta, config)
    v, psi = state[..., 3], state[..., 2]
    p = theta.shape[-1]
    h = torch.zeros(*state.shape[:-1], 6, STATE_DIM + p, dtype=state.dtype, device=state.device)
    h[..., 0, 0] = 1.0
    h[..., 1, 1] = 1.0
    h[..., 2, 2], h[..., 2, 3] = -v * torch.sin(direction), torch.cos(direction)
    h[..., 3, 2], h[..., 3, 3] = v * torch.cos(direction), torch.sin(direction)
    h[..., 4, 2] = -torch.sin(psi)
    h[..., 5, 2] = torch.cos(psi)
    feature = _slip_feature(actuator[..., 1], config)
    slip = clamp_theta(theta)[..., 6]
    d_direction = feature / (1.0 + (slip * feature) ** 2)  # d atan(slip * f) / d slip
    h[..., 2, STATE_DIM + 6] = -v * torch.sin(direction) * d_direction
    h[..., 3, STATE_DIM + 6] = v * torch.cos(direction) * d_direction
    return h


def repeat_rows(x: torch.Tensor, k: int) -> torch.Tensor:
    """``[B, ...] -> [B k, ...]``: each row's value once for each of its ``k`` perturbed points
    (the layout of a batched central difference)."""
    return x[:, None].expand(x.shape[0], k, *x.shape[1:]).reshape(x.shape[0] * k, *x.shape[1:])


def _step_state(state, action, actuator, theta, config, q):
    obs = observation_of_state(state, actuator, theta, config)
    nxt, actuator_next = greybox_step(theta, obs, action, actuator, config, q)
    out = state_of_observation(nxt)
    # The heading is continuous through the step (no wrap to (-pi, pi]).
    turn = torch.remainder(out[..., 2] - state[..., 2] + torch.pi, 2 * torch.pi) - torch.pi
    return torch.cat([out[..., :2], (state[..., 2] + turn)[..., None], out[..., 3:]], -1), actuator_next


def predict(joint: torch.Tensor, cov: torch.Tensor, action: torch.Tensor, actuator: torch.Tensor,
            process_var: torch.Tensor, config: GreyBoxConfig, q: torch.Tensor,
            process_scale: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One decision ahead: ``(joint [B, 4 + p], cov [B, 4 + p, 4 + p], next actuator [B, 2])``.

    ``joint`` holds the state and the parameters (constant: their block of ``cov`` is carried
    unchanged), ``process_var`` ``[4]`` (or ``[B, 4]``) is the variance of what the model misses
    per step (times ``process_scale [B]``, ``correct``'s innovation test).
    ``q [B]`` is the actuators' per-sub-step retention (``filter_rate`` of the estimate), held
    fixed in the Jacobian: with it following each perturbed parameter, the set's wide doubt about
    the lag made the prediction so loose that the filter smoothed less (position error 0.108 vs
    0.077 m rms on tuning-seed episodes under observation noise, as first built).
    """
    b = joint.shape[0]
    state, theta = joint[:, :STATE_DIM], joint[:, STATE_DIM:]
    p = theta.shape[-1]
    d = STATE_DIM + p
    mean, actuator_next = _step_state(state, action, actuator, theta, config, q)
    # Central differences of the step in every state and parameter direction, one batched call.
    eps = torch.tensor(_EPS_STATE + (_EPS_THETA,) * p, dtype=joint.dtype, device=joint.device)
    offsets = torch.diag_embed(eps)  # [d, d]
    points = torch.cat([joint[:, None] + offsets, joint[:, None] - offsets], 1)  # [B, 2d, d]
    out, _ = _step_state(points[..., :STATE_DIM].reshape(-1, STATE_DIM), repeat_rows(action, 2 * d),
                         repeat_rows(actuator, 2 * d), points[..., STATE_DIM:].reshape(-1, p), config,
                         repeat_rows(q, 2 * d))
    out = out.reshape(b, 2 * d, STATE_DIM)
    f_state = ((out[:, :d] - out[:, d:]) / (2 * eps[:, None])).transpose(1, 2)  # [B, 4, d]
    jac = torch.eye(d, dtype=joint.dtype, device=joint.device).expand(b, d, d).clone()
    jac[:, :STATE_DIM] = f_state
    process = torch.zeros(b, d, dtype=joint.dtype, device=joint.device)
    scale = torch.ones(b, dtype=joint.dtype, device=joint.device) if process_scale is None else process_scale
    process[:, :STATE_DIM] = process_var.expand(b, STATE_DIM) * scale[:, None]
    cov = jac @ cov @ jac.transpose(1, 2) + torch.diag_embed(process)
    return torch.cat([mean, theta], -1), 0.5 * (cov + cov.transpose(1, 2)), actuator_next


def correct(joint: torch.Tensor, cov: torch.Tensor, observation: torch.Tensor, noise_var: torch.Tensor,
            actuator: torch.Tensor, config: GreyBoxConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The update with ``observation [B, 6]`` seen through noise of variance ``noise_var [B, 6]``
    (Joseph form: the covariance stays symmetric and positive): ``(joint, cov, nis [B])``, the
    last the normalised innovation squared per observed coordinate (1 on average when the
    filter's covariances are right; larger when the model misses more than it says)."""
    state, theta = joint[:, :STATE_DIM], joint[:, STATE_DIM:]
    h = observation_jacobian(state, actuator, theta, config)  # [B, 6, d]
    innovation = observation - observation_of_state(state, actuator, theta, config)
    noise = torch.diag_embed(noise_var)
    s = h @ cov @ h.transpose(1, 2) + noise
    gain = torch.linalg.solve(s, h @ cov).transpose(1, 2)  # K = P H^T S^-1, [B, d, 6]
    nis = (innovation * torch.linalg.solve(s, innovation[..., None])[..., 0]).sum(-1) / innovation.shape[-1]
    joint = joint + (gain @ innovation[..., None])[..., 0]
    eye = torch.eye(joint.shape[-1], dtype=cov.dtype, device=cov.device)
    a = eye - gain @ h
    cov = a @ cov @ a.transpose(1, 2) + gain @ noise @ gain.transpose(1, 2)
    return joint, 0.5 * (cov + cov.transpose(1, 2)), nis

"""The env's exact free-space dynamics as a torch world model (the "oracle" model).

ParkingEnv drives its pymunk car with an explicit-Euler kinematic bicycle while the car is not
in contact (see ``torchrl_park.envs.parking``); this module repeats the same arithmetic on
batched tensors, so planners can use it as a perfect model (oracle rows in benchmarks) and the
physics-prior world model can start from it. It knows nothing about walls: collisions are the
planner cost's job. With ``actuation_lag > 0`` the env's actuators carry hidden state that the
6-d observation does not show; this model then assumes the actuators already sit at the command.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_park.envs.dynamics import CarDynamics


def speed_from_observation(observation: torch.Tensor) -> torch.Tensor:
    """Signed speed: |v|, negative when the velocity points backwards relative to the heading."""
    vx, vy, cos_h, sin_h = observation.unbind(-1)[2:6]
    forward = vx * cos_h + vy * sin_h
    magnitude = torch.sqrt(vx * vx + vy * vy)
    return torch.where(forward < 0, -magnitude, magnitude)


def bicycle_step(observation: torch.Tensor, action: torch.Tensor, params: dict[str, torch.Tensor],
                 dt: float, substeps: int, velocity_along_heading: bool = False) -> torch.Tensor:
    """One decision of the kinematic bicycle, ``substeps`` explicit-Euler sub-steps (speed, then
    position along the slip direction, then heading): ParkingEnv's free motion exactly, with
    ``params`` as tensors (buffers of ``KinematicBicycleModel``, or the learned parameters of
    ``PriorResidualModel``), so one integrator serves the oracle and the physics prior.

    ``velocity_along_heading``: report the velocity as ``speed * (cos h, sin h)`` of the new
    heading (highway-env's convention) instead of along the slip direction ``h + beta``.
    """
    act = action.clamp(-1.0, 1.0)
    x, y = observation[..., 0], observation[..., 1]
    heading = torch.atan2(observation[..., 5], observation[..., 4])
    speed = speed_from_observation(observation)
    h = dt / substeps
    max_steer = params["max_steering"]
    accel = act[..., 0] * params["max_acceleration"]
    steer = torch.clamp(act[..., 1] * max_steer * params["steering_gain"], -max_steer, max_steer)
    tan_delta = torch.tan(steer)
    beta = torch.atan(0.5 * tan_delta)
    cos_beta = torch.cos(beta)
    for _ in range(substeps):
        speed = speed + h * (accel - params["drag"] * speed)
        speed = torch.sign(speed) * torch.clamp(speed.abs() - h * params["rolling_resistance"], min=0.0)
        speed = torch.clamp(speed, -params["max_reverse_speed"], params["max_speed"])
        direction = heading + beta
        vx = speed * torch.cos(direction)
        vy = speed * torch.sin(direction)
        x = x + h * vx
        y = y + h * vy
        heading = heading + h * speed * cos_beta * tan_delta / params["wheelbase"]
    cos_h, sin_h = torch.cos(heading), torch.sin(heading)
    if velocity_along_heading:
        vx, vy = speed * cos_h, speed * sin_h
    return torch.stack([x, y, vx, vy, cos_h, sin_h], dim=-1)


PARAMS = ("wheelbase", "max_steering", "steering_gain", "max_acceleration", "max_speed",
          "max_reverse_speed", "drag", "rolling_resistance")
"""The ``CarDynamics`` fields the bicycle step reads."""


class KinematicBicycleModel(nn.Module):
    """``next_observation = f(observation, action)`` for the 6-d observation of the key contract.

    Works on any leading batch shape. Parameters are buffers so ``.to(device)`` moves them and
    an ensemble of differently-parameterised bicycles can be built by stacking module states.
    """

    def __init__(self, dynamics: CarDynamics | None = None, dt: float = 0.1, substeps: int = 5):
        super().__init__()
        dynamics = dynamics or CarDynamics()
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.dt = float(dt)
        self.substeps = int(substeps)
        for name in PARAMS:
            self.register_buffer(name, torch.tensor(float(getattr(dynamics, name)), dtype=torch.float64))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        params = {name: getattr(self, name) for name in PARAMS}
        out = bicycle_step(observation.to(torch.float64), action.to(torch.float64), params, self.dt, self.substeps)
        return out.to(observation.dtype)

    def forward_interval(self, obs_lo: torch.Tensor, obs_hi: torch.Tensor, act_lo: torch.Tensor,
                         act_hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sound bounds on ``forward`` over a box of observations and actions (interval arithmetic)."""
        from torchrl_park.models.interval import kinematic_bicycle_interval

        return kinematic_bicycle_interval(self, obs_lo, obs_hi, act_lo, act_hi)

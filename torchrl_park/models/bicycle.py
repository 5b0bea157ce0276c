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
        for name in ("wheelbase", "max_steering", "steering_gain", "max_acceleration",
                     "max_speed", "max_reverse_speed", "drag", "rolling_resistance"):
            self.register_buffer(name, torch.tensor(float(getattr(dynamics, name)), dtype=torch.float64))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        dtype = observation.dtype
        obs = observation.to(torch.float64)
        act = action.to(torch.float64).clamp(-1.0, 1.0)
        x, y = obs[..., 0], obs[..., 1]
        heading = torch.atan2(obs[..., 5], obs[..., 4])
        speed = speed_from_observation(obs)
        h = self.dt / self.substeps
        accel = act[..., 0] * self.max_acceleration
        steer = torch.clamp(act[..., 1] * self.max_steering * self.steering_gain,
                            -self.max_steering, self.max_steering)
        tan_delta = torch.tan(steer)
        beta = torch.atan(0.5 * tan_delta)
        cos_beta = torch.cos(beta)
        for _ in range(self.substeps):
            speed = speed + h * (accel - self.drag * speed)
            speed = torch.sign(speed) * torch.clamp(speed.abs() - h * self.rolling_resistance, min=0.0)
            speed = torch.clamp(speed, -self.max_reverse_speed, self.max_speed)
            direction = heading + beta
            vx = speed * torch.cos(direction)
            vy = speed * torch.sin(direction)
            x = x + h * vx
            y = y + h * vy
            heading = heading + h * speed * cos_beta * tan_delta / self.wheelbase
        out = torch.stack([x, y, vx, vy, torch.cos(heading), torch.sin(heading)], dim=-1)
        return out.to(dtype)

    def forward_interval(self, obs_lo: torch.Tensor, obs_hi: torch.Tensor, act_lo: torch.Tensor,
                         act_hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sound bounds on ``forward`` over a box of observations and actions (interval arithmetic)."""
        from torchrl_park.models.interval import kinematic_bicycle_interval

        return kinematic_bicycle_interval(self, obs_lo, obs_hi, act_lo, act_hi)

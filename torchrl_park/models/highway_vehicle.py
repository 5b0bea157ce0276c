"""highway-env's own car as a torch world model: the exact free-space dynamics of ``parking-v0``.

highway-env drives the ego car of ``parking-v0`` with ``Vehicle.step``: a kinematic bicycle
referenced at the centre (slip angle ``beta = atan(tan(delta) / 2)``), explicit Euler in the
order position -> heading -> speed, ``simulation_frequency / policy_frequency`` sub-steps per
decision with the action held, ``ContinuousAction`` mapping ``[-1, 1]`` to +-5 m/s^2 and
+-45 deg, and a soft speed limit of +-40 m/s. Its observed velocity is ``speed * (cos h, sin h)``
(along the heading, not along the slip direction). This module repeats that arithmetic on
batched tensors so that the benchmark has an *oracle* row on parking-v0 as it has on ParkingEnv.
Collisions are not modelled (a crashed car stops in highway-env); that is the planner cost's job.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import nn


@dataclass(frozen=True)
class HighwayVehicleParams:
    """highway-env 1.12's ``Vehicle`` / ``ContinuousAction`` constants (the parking-v0 defaults)."""

    length: float = 5.0
    """Vehicle.LENGTH (m); the heading rate is ``speed * sin(beta) / (length / 2)``."""
    max_acceleration: float = 5.0
    """ContinuousAction.ACCELERATION_RANGE upper bound (m/s^2) for action[0] = 1."""
    max_steering: float = math.pi / 4
    """ContinuousAction.STEERING_RANGE upper bound (rad) for action[1] = 1."""
    max_speed: float = 40.0
    """Vehicle.MAX_SPEED (m/s; MIN_SPEED is its negative)."""
    policy_frequency: int = 5
    """Decisions per second (parking-v0 default)."""
    simulation_frequency: int = 15
    """Integration steps per second (parking-v0 default)."""

    def __post_init__(self):
        for name in ("length", "max_acceleration", "max_steering", "max_speed"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"HighwayVehicleParams.{name} must be a finite number > 0, got {value!r}")
        for name in ("policy_frequency", "simulation_frequency"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"HighwayVehicleParams.{name} must be an int >= 1, got {value!r}")
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(f"HighwayVehicleParams.simulation_frequency ({self.simulation_frequency}) must "
                             f"be a multiple of policy_frequency ({self.policy_frequency})")

    @classmethod
    def from_config(cls, config, **changes) -> HighwayVehicleParams:
        """The car of a ``HighwayParkingConfig`` (its policy / simulation frequencies)."""
        return cls(policy_frequency=int(config.policy_frequency),
                   simulation_frequency=int(config.simulation_frequency), **changes)

    def replace(self, **changes) -> HighwayVehicleParams:
        return replace(self, **changes)

    @property
    def dt(self) -> float:
        return 1.0 / self.policy_frequency


class HighwayVehicleModel(nn.Module):
    """``next_observation = f(observation, action)`` with highway-env's vehicle kinematics.

    Observations follow the key contract (x, y, vx, vy, cos h, sin h in metres); any leading
    batch shape. Computed in float64 like highway-env, returned in the input dtype.
    """

    def __init__(self, params: HighwayVehicleParams | None = None):
        super().__init__()
        params = params or HighwayVehicleParams()
        if not isinstance(params, HighwayVehicleParams):
            raise TypeError(f"params must be a HighwayVehicleParams, got {type(params).__name__}")
        self.params = params
        self.substeps = params.simulation_frequency // params.policy_frequency
        self.dt = params.dt
        for name in ("length", "max_acceleration", "max_steering", "max_speed"):
            self.register_buffer(name, torch.tensor(float(getattr(params, name)), dtype=torch.float64))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        dtype = observation.dtype
        obs = observation.to(torch.float64)
        act = action.to(torch.float64).clamp(-1.0, 1.0)
        x, y = obs[..., 0], obs[..., 1]
        heading = torch.atan2(obs[..., 5], obs[..., 4])
        speed = obs[..., 2] * obs[..., 4] + obs[..., 3] * obs[..., 5]  # velocity = speed * direction
        accel = act[..., 0] * self.max_acceleration
        beta = torch.atan(0.5 * torch.tan(act[..., 1] * self.max_steering))
        h = 1.0 / self.params.simulation_frequency
        for _ in range(self.substeps):
            # clip_actions' soft speed limit
            a = torch.where(speed > self.max_speed, torch.minimum(accel, self.max_speed - speed), accel)
            a = torch.where(speed < -self.max_speed, torch.maximum(accel, -self.max_speed - speed), a)
            x = x + h * speed * torch.cos(heading + beta)
            y = y + h * speed * torch.sin(heading + beta)
            heading = heading + h * speed * torch.sin(beta) / (0.5 * self.length)
            speed = speed + h * a
        cos_h, sin_h = torch.cos(heading), torch.sin(heading)
        out = torch.stack([x, y, speed * cos_h, speed * sin_h, cos_h, sin_h], dim=-1)
        return out.to(dtype)


def highway_prior(params: HighwayVehicleParams | None = None) -> dict:
    """``PriorResidualModel`` kwargs for a physics prior with highway-env's *structure*.

    Fixed: the decision period and sub-steps, the velocity convention (along the heading), the
    steering limit the action space documents (+-45 deg) and no rolling resistance. The speed
    limits start at the documented +-40 m/s; the other *learned* parameters (wheelbase,
    acceleration, drag, steering gain) start at ``PriorResidualModel``'s generic car
    (``world_models.GENERIC_CAR``) and are fitted to data, so the prior is not the oracle in
    disguise.
    """
    p = params or HighwayVehicleParams()
    return {"dt": p.dt, "substeps": p.simulation_frequency // p.policy_frequency,
            "velocity_along_heading": True, "max_steering": p.max_steering,
            "max_speed": p.max_speed, "max_reverse_speed": p.max_speed, "rolling_resistance": 0.0}

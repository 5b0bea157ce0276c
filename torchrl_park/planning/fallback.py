"""The safe fallback: straight wheels, brake towards a standstill.

One policy serves as the benchmark's "do nothing safely" floor (``gain=1``) and as the action a
planner takes when none of its candidates is finite (``BrakePolicy.to_stop(max_accel, dt)``:
the deceleration that stops the car within one decision, clipped; the env's decision period
and acceleration limit come from its spec).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_park import contract as K
from torchrl_park.models.bicycle import speed_from_observation

PARKING_ENV_STOP_GAIN = 1.0 / (3.0 * 0.1)
"""``to_stop`` for ParkingEnv's nominal car (3 m/s^2 at a 0.1 s period): the default fallback."""


class BrakePolicy(TensorDictModuleBase):
    """``action = (-gain * speed, 0)``, clipped to [-1, 1]: steering straight, braking."""

    def __init__(self, gain: float = 1.0):
        super().__init__()
        if not gain > 0:
            raise ValueError(f"BrakePolicy gain must be > 0, got {gain!r}")
        self.in_keys = [K.OBSERVATION]
        self.out_keys = [K.ACTION]
        self.gain = float(gain)

    @classmethod
    def to_stop(cls, max_acceleration: float, dt: float) -> BrakePolicy:
        """The gain that stops a car with this acceleration limit (m/s^2) within one decision
        of ``dt`` seconds where it can."""
        if not (max_acceleration > 0 and dt > 0):
            raise ValueError(f"max_acceleration and dt must be > 0, got {max_acceleration!r}, {dt!r}")
        return cls(gain=1.0 / (float(max_acceleration) * float(dt)))

    def action(self, observation: torch.Tensor) -> torch.Tensor:
        """``[..., 2]`` actions for observations ``[..., 6]`` (non-finite entries read as 0):
        ``(-gain * speed, 0)`` clipped, the first step of :meth:`plan`."""
        return self.plan(observation, 1)[..., 0, :]

    def plan(self, observation: torch.Tensor, horizon: int) -> torch.Tensor:
        """``[..., horizon, 2]``: this brake held until the car stands, then a zero command.

        Step t commands ``-sign(v) clip(gain |v| - t, 0, 1)``: with ``to_stop``'s gain,
        ``gain |v|`` is how many full-brake decisions the car needs, so the braking is full for
        that many steps, a fraction in the last, and zero after (held longer, a full brake would
        drive the car backwards). Its first step is :meth:`action`. What a boxed-in planner scores
        as its last resort (``CEMConfig.stop_when_boxed``).
        """
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
        obs = torch.nan_to_num(observation, nan=0.0, posinf=0.0, neginf=0.0)
        speed = speed_from_observation(obs)
        steps = torch.arange(horizon, dtype=obs.dtype, device=obs.device)
        accel = -torch.sign(speed)[..., None] * (self.gain * speed.abs()[..., None] - steps).clamp(0.0, 1.0)
        return torch.stack([accel, torch.zeros_like(accel)], dim=-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(K.ACTION, self.action(tensordict.get(K.OBSERVATION)).to(torch.float32))
        return tensordict

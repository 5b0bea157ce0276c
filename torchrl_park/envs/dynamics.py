"""Car geometry and kinematic-bicycle dynamics parameters, in one typed config.

The same equations are implemented twice on purpose: in NumPy here (the simulator drives a
pymunk control body with them) and in torch in ``torchrl_park.models.bicycle`` (the oracle
world model used by planners). A test checks that the two agree in free space.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

RANDOMISABLE = (
    "wheelbase",
    "steering_gain",
    "max_acceleration",
    "drag",
    "rolling_resistance",
    "actuation_lag",
)


@dataclass(frozen=True)
class CarDynamics:
    """Physical parameters of the ego car (SI units).

    The body reference point is the centre of the footprint; the kinematic bicycle puts the
    centre of mass half-way along the wheelbase, so the slip angle is
    ``beta = atan(0.5 * tan(delta))`` and the yaw rate is ``v * cos(beta) * tan(delta) / wheelbase``.
    """

    length: float = 4.7
    """Footprint length (m)."""
    width: float = 1.9
    """Footprint width (m)."""
    wheelbase: float = 2.8
    """Distance between axles (m); sets the turning radius."""
    max_steering: float = math.radians(35.0)
    """Steering angle reached by action[1] = +-1 (rad)."""
    steering_gain: float = 1.0
    """Multiplier between commanded and achieved steering (1 = nominal; the result is clipped
    to +-max_steering). A mismatch knob for robustness tests."""
    max_acceleration: float = 3.0
    """Acceleration reached by action[0] = +-1 (m/s^2)."""
    max_speed: float = 3.0
    """Forward speed limit (m/s), suited to parking."""
    max_reverse_speed: float = 2.0
    """Reverse speed limit (m/s)."""
    drag: float = 0.1
    """Linear drag coefficient (1/s): dv/dt includes ``-drag * v``."""
    rolling_resistance: float = 0.0
    """Constant deceleration towards standstill (m/s^2); never reverses the motion."""
    actuation_lag: float = 0.0
    """First-order time constant of both actuators (s); 0 = the command acts at once."""
    mass: float = 1500.0
    """Car mass (kg), used by the contact solver only."""

    def __post_init__(self):
        positive = ("length", "width", "wheelbase", "max_steering", "max_acceleration",
                    "max_speed", "mass")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CarDynamics.{name} must be a finite positive number, got {value!r}")
        for name in ("steering_gain",):
            if not (math.isfinite(self.steering_gain) and self.steering_gain > 0):
                raise ValueError(f"CarDynamics.{name} must be > 0, got {self.steering_gain!r}")
        for name in ("max_reverse_speed", "drag", "rolling_resistance", "actuation_lag"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"CarDynamics.{name} must be finite and >= 0, got {value!r}")
        if self.max_steering >= math.pi / 2:
            # tan(delta) blows up at 90 degrees and flips sign beyond: the bicycle turns backwards.
            raise ValueError(f"CarDynamics.max_steering must be < pi/2 rad (90 deg), got "
                             f"{self.max_steering!r} rad ({math.degrees(self.max_steering):.1f} deg)")
        if self.wheelbase > self.length:
            raise ValueError(
                f"CarDynamics.wheelbase ({self.wheelbase}) cannot exceed length ({self.length})"
            )

    def replace(self, **changes) -> CarDynamics:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(
                f"unknown CarDynamics field(s) {sorted(unknown)}; allowed: "
                f"{[f.name for f in dataclasses.fields(self)]}"
            )
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class DynamicsRandomization:
    """Per-episode ranges ``{field: (low, high)}`` for the parameters in ``RANDOMISABLE``.

    Each sub-env draws its own parameters uniformly at every reset from its own generator.
    An empty mapping means nominal dynamics every episode.
    """

    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self):
        for name, bounds in self.ranges.items():
            if name not in RANDOMISABLE:
                raise ValueError(
                    f"DynamicsRandomization: unknown parameter {name!r}; allowed: {list(RANDOMISABLE)}"
                )
            if len(bounds) != 2 or not all(math.isfinite(b) for b in bounds) or bounds[0] > bounds[1]:
                raise ValueError(
                    f"DynamicsRandomization[{name!r}] must be a finite (low, high) with low <= high, got {bounds!r}"
                )

    def sample(self, nominal: CarDynamics, rng: np.random.Generator) -> CarDynamics:
        if not self.ranges:
            return nominal
        # Sorted so the draw order (and so the result for a seed) does not depend on dict order.
        changes = {name: float(rng.uniform(*self.ranges[name])) for name in sorted(self.ranges)}
        return nominal.replace(**changes)


def advance_speed(speed, accel, params: dict, dt: float):
    """One sub-step of the longitudinal dynamics (drag, rolling resistance, speed limits).

    Works on arrays or on a single sub-env's floats (``params`` values indexed accordingly).
    """
    speed = speed + dt * (accel - params["drag"] * speed)
    rolling = params["rolling_resistance"]
    if rolling is not None and np.any(rolling):
        # Rolling resistance pulls towards 0 but never past it.
        speed = np.sign(speed) * np.maximum(np.abs(speed) - dt * rolling, 0.0)
    # minimum/maximum rather than np.clip: same result, a fraction of the call overhead.
    return np.minimum(np.maximum(speed, -params["max_reverse_speed"]), params["max_speed"])


@dataclass
class SubstepPlan:
    """Commanded motion for every physics sub-step of one decision, arrays [substeps, B]."""

    accel: np.ndarray
    steer: np.ndarray
    speed: np.ndarray
    beta: np.ndarray
    """Slip angle: the body-centre velocity points at heading + beta."""
    yaw_per_speed: np.ndarray
    """Yaw rate divided by speed: ``cos(beta) * tan(delta) / wheelbase``."""


def plan_substeps(speed: np.ndarray, accel: np.ndarray, steer: np.ndarray, command: np.ndarray,
                  params: dict[str, np.ndarray], dt: float, substeps: int) -> SubstepPlan:
    """The kinematic bicycle over one decision, vectorised over sub-envs.

    Speed and actuator states do not depend on the pose, so all sub-steps are computed up
    front; the simulator then only has to push them through pymunk. ``speed``/``accel``/
    ``steer`` are the [B] states at the start; ``command`` the clipped action [B, 2].
    """
    accel_cmd = command[:, 0] * params["max_acceleration"]
    steer_cmd = np.clip(command[:, 1] * params["max_steering"] * params["steering_gain"],
                        -params["max_steering"], params["max_steering"])
    lag = params["actuation_lag"]
    lagged = lag > 0
    if lagged.any():
        alpha = 1.0 - np.exp(-dt / np.where(lagged, lag, 1.0))
        accels, steers = [], []
        for _ in range(substeps):
            # Without lag the command is taken as is (not s + 1*(c - s), which rounds differently).
            accel = np.where(lagged, accel + alpha * (accel_cmd - accel), accel_cmd)
            steer = np.where(lagged, steer + alpha * (steer_cmd - steer), steer_cmd)
            accels.append(accel)
            steers.append(steer)
        accel, steer = np.stack(accels), np.stack(steers)
    else:
        accel = np.broadcast_to(accel_cmd, (substeps, len(speed)))
        steer = np.broadcast_to(steer_cmd, (substeps, len(speed)))
    speeds = []
    if not params["rolling_resistance"].any():
        params = {**params, "rolling_resistance": None}  # skip the no-op per sub-step
    for k in range(substeps):
        speed = advance_speed(speed, accel[k], params, dt)
        speeds.append(speed)
    tan_delta = np.tan(steer)
    beta = np.arctan(0.5 * tan_delta)
    return SubstepPlan(accel=accel, steer=steer, speed=np.stack(speeds), beta=beta,
                       yaw_per_speed=np.cos(beta) * tan_delta / params["wheelbase"])

"""A grey-box car whose unknown parameters enter linearly, for the robust-adaptive planner.

Why: a network ensemble spreads 1-5% and network interval bounds explode within a second.
A car model with a handful of physical unknowns can be identified from a few hundred
transitions by least squares (``models.confidence``), its confidence ellipsoid is a calibrated
model set, and interval arithmetic through its few equations stays tight for seconds.

Structure (one decision of ``dt`` s, ``substeps`` actuator sub-steps, as ``envs.dynamics``):
the actuators are first-order lags, so their state ``s`` (normalised commands, [-1, 1]^2) at
the start of a decision is an exponential filter of the past actions, ``s' = c + (s - c) r``
with ``r = q^n``, ``q = exp(-h/lag)``. The mean applied command over the decision is
``(1 - w) c + w s`` with ``w = mean_k q^k``. Per decision, with ``v`` the signed speed:

* speed:  ``dv/dt = theta0 c_acc + theta1 s_acc - theta2 v_mid - theta3 sign(v)``
  (``theta0 + theta1`` = acceleration gain, ``theta1 / (theta0 + theta1) = w`` encodes the lag,
  ``theta2`` drag, ``theta3`` rolling resistance);
* yaw:    ``dpsi/dt = v_bar (theta4 Y(c_steer) + theta5 Y(s_steer))``, ``Y(u) = f(delta_max u)``,
  ``f(delta) = tan(delta) cos(atan(tan(delta) / 2))`` (``theta4 + theta5`` ~ steering gain /
  wheelbase, their ratio the lag again); ``v_mid``, ``v_bar`` are the sub-step mean speeds
  ``v + 0.4 dv`` and ``v + 0.6 dv`` (drag acts before, the pose moves after each speed update);
* slip:   ``tan(beta) = theta6 tan(delta_max s'_steer) / 2`` at the decision's end
  (``theta6`` ~ steering gain), observed as the car-frame lateral velocity.

Each is linear in ``theta`` given the actuator state; the state uses the current lag estimate
(pseudo-linear regression: the offline fit iterates lag -> actuator states -> theta).
Predictions run the simulator's sub-steps with the parameters this implies (gain
``theta0 + theta1``, the lag's per-sub-step retention, drag, rolling resistance, speed limits,
the lagged slip angle, yaw per speed ``theta4 Y(c) + theta5 Y(s)``). Known, not estimated: ``dt``, the sub-step count, ``max_steering`` (the command scale) and
the speed limits (the parking mode's governor). The prior is ``GenericCar``, a generic
saloon deliberately 15-30% away from ParkingEnv's nominal ``CarDynamics()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_park.models import interval as iv
from torchrl_park.models.bicycle import speed_from_observation
from torchrl_park.models.confidence import ConfidenceEllipsoid

Interval = tuple[torch.Tensor, torch.Tensor]

PARAM_NAMES = ("accel_cmd", "accel_act", "drag", "rolling", "yaw_cmd", "yaw_act", "slip_gain")
NUM_PARAMS = len(PARAM_NAMES)
CHANNELS = ("speed", "yaw", "slip")
STEP_ERROR_DIMS = ("x", "y", "heading", "speed", "vx", "vy")
PARAM_MIN = (0.05, 0.0, 0.0, 0.0, -math.inf, -math.inf, 0.0)
"""Physical lower bounds applied (monotonically) before any prediction: a vertex of the set
may leave the physical region, the car may not."""
MAX_LAG_WEIGHT = 0.97
"""Cap on ``w`` (a lag of several seconds); keeps the filter rate below 1."""

__all__ = [
    "PARAM_NAMES", "NUM_PARAMS", "CHANNELS", "STEP_ERROR_DIMS", "GreyBoxConfig", "GenericCar", "GreyBoxFit",
    "theta_from_dynamics", "substep_retention", "lag_weight", "lag_from_weight", "filter_rate", "clamp_theta", "physical_parameters",
    "bicycle_turn", "lattice_wheelbase", "physical_theta", "project_to_physical", "SPEED_PARAMS",
    "transition_features", "actuator_states", "one_step_errors", "calibrate_step_error", "calibration_step_errors", "episodes_from_dataset", "fit_greybox",
    "greybox_step", "greybox_step_unrolled", "greybox_step_packed", "greybox_rollout_packed", "PACKED_COEFFICIENTS", "expected_clipped_command",
    "TRACKING_GAIN_NAMES", "tracking_actions", "check_tracking", "hold_reserve", "check_reserve",
    "GreyBoxModelSet", "interval_step", "interval_rollout",
    "GreyBoxIntervalPredictor", "lpv_interval_step", "simulate_free_motion", "dataset_from_rollouts",
    "param_boxes", "step_coefficients", "fit_to_dict", "fit_from_dict", "ExactCarSet",
]


@dataclass(frozen=True)
class GreyBoxConfig:
    """What the controller knows about its car without data (ParkingEnv's decision timing)."""

    dt: float = 0.1
    """Decision period (s)."""
    substeps: int = 5
    """Actuator/pose sub-steps per decision."""
    max_steering: float = math.radians(35.0)
    """Steering angle commanded by action[1] = +-1 (rad), before the unknown gain."""
    max_speed: float = 3.0
    """Forward speed limit (m/s)."""
    max_reverse_speed: float = 2.0
    """Reverse speed limit (m/s)."""
    command_noise: float = 0.0
    """Standard deviation of Gaussian noise on each normalised command before the car clips it
    to [-1, 1] (0: none). With it the model drives with the expected clipped command
    (:func:`expected_clipped_command`): a command at full lock or full brake is weakened on
    average and never strengthened, so the car turns wider and brakes softer than the command
    says. Used where the model predicts (``greybox_step``: the planner's members, the filter,
    the online residual scales); the least-squares features keep the commanded action."""

    def __post_init__(self):
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"GreyBoxConfig.dt must be > 0, got {self.dt!r}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"GreyBoxConfig.substeps must be an int >= 1, got {self.substeps!r}")
        if not 0 < self.max_steering < math.pi / 2:
            raise ValueError(f"GreyBoxConfig.max_steering must be in (0, pi/2), got {self.max_steering!r}")
        for name in ("max_speed", "max_reverse_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GreyBoxConfig.{name} must be > 0, got {getattr(self, name)!r}")
        noise = self.command_noise
        if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not (math.isfinite(noise) and noise >= 0):
            raise ValueError(f"GreyBoxConfig.command_noise must be a finite number >= 0, got {noise!r}")


@dataclass(frozen=True)
class GenericCar:
    """The prior car before any data: a generic saloon, NOT ParkingEnv's ``CarDynamics()``.

    Against the nominal ParkingEnv car (3.0 m/s^2, drag 0.1, no rolling resistance, no lag,
    gain 1.0, wheelbase 2.8 m): 20% weaker acceleration, 50% more drag, some rolling
    resistance, a 0.1 s actuator lag, 20% less steering gain and an 18% longer wheelbase.
    """

    accel_gain: float = 2.4
    drag: float = 0.15
    rolling_resistance: float = 0.05
    actuation_lag: float = 0.1
    steering_gain: float = 0.8
    wheelbase: float = 3.3

    def theta(self, config: GreyBoxConfig = GreyBoxConfig()) -> torch.Tensor:
        """The linear parameters ``[7]`` of this car (float64)."""
        w = float(lag_weight(torch.tensor(self.actuation_lag, dtype=torch.float64), config))
        k = self.steering_gain / self.wheelbase
        return torch.tensor([self.accel_gain * (1 - w), self.accel_gain * w, self.drag,
                             self.rolling_resistance, k * (1 - w), k * w, self.steering_gain],
                            dtype=torch.float64)


def theta_from_dynamics(car, config: GreyBoxConfig = GreyBoxConfig()) -> torch.Tensor:
    """The linear parameters ``[7]`` of a ``CarDynamics`` (tests, oracle rows: the truth).

    Exact for the speed channel; the yaw and slip channels fold the steering gain into linear
    coefficients, exact at gain 1 and without lag.
    """
    generic = GenericCar(accel_gain=car.max_acceleration, drag=car.drag, rolling_resistance=car.rolling_resistance,
                         actuation_lag=car.actuation_lag, steering_gain=car.steering_gain, wheelbase=car.wheelbase)
    return generic.theta(config)


# --------------------------------------------------------------------------------------------
# Lag <-> filter weights
# --------------------------------------------------------------------------------------------
def _weight_of_q(q: torch.Tensor, n: int) -> torch.Tensor:
    k = torch.arange(1, n + 1, dtype=q.dtype, device=q.device)
    return (q[..., None] ** k).mean(-1)


def substep_retention(lag: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig()) -> torch.Tensor:
    """``q = exp(-h / lag)`` (0 at no lag): the share of the actuator state kept per sub-step ``h``."""
    lag = torch.as_tensor(lag, dtype=torch.float64)
    h = config.dt / config.substeps
    return torch.where(lag > 0, torch.exp(-h / lag.clamp(min=1e-12)), torch.zeros_like(lag))


def lag_weight(lag: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig()) -> torch.Tensor:
    """``w = mean_k exp(-k h / lag)``: the share of the old actuator state in a decision's mean."""
    return _weight_of_q(substep_retention(lag, config), config.substeps)


_TABLE_SIZE = 16384
_TABLES: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _weight_table(n: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    key = (n, dtype, str(device))
    if key not in _TABLES:
        q = torch.linspace(0.0, 1.0, _TABLE_SIZE + 1, dtype=torch.float64)[:-1]
        _TABLES[key] = (q.to(dtype=dtype, device=device), _weight_of_q(q, n).to(dtype=dtype, device=device))
    return _TABLES[key]


def _q_of_weight(w: torch.Tensor, n: int, upper: bool | None) -> torch.Tensor:
    """Invert ``w(q)`` (strictly increasing on [0, 1)) on a fixed grid: ``upper=True``/``False``
    give the bracketing grid cell's upper/lower end (interval bounds stay sound), ``None`` the
    linear interpolation inside it (point predictions; exact at w = 0). One ``searchsorted``
    instead of an iterative solve: this runs on every online update."""
    q_grid, w_grid = _weight_table(n, w.dtype, w.device)
    w = w.clamp(0.0, MAX_LAG_WEIGHT)
    hi_i = torch.searchsorted(w_grid, w.contiguous()).clamp(max=len(q_grid) - 1)
    lo_i = (hi_i - 1).clamp(min=0)
    exact = w_grid[hi_i] == w
    lo_i = torch.where(exact, hi_i, lo_i)
    if upper is True:
        return q_grid[hi_i]
    if upper is False:
        return q_grid[lo_i]
    w_lo, w_hi = w_grid[lo_i], w_grid[hi_i]
    frac = torch.where(w_hi > w_lo, (w - w_lo) / (w_hi - w_lo).clamp(min=1e-300), torch.zeros_like(w))
    return q_grid[lo_i] + frac * (q_grid[hi_i] - q_grid[lo_i])


def lag_from_weight(w: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig()) -> torch.Tensor:
    """The actuator time constant (s) of a filter weight ``w``."""
    q = _q_of_weight(torch.as_tensor(w, dtype=torch.float64), config.substeps, upper=None)
    h = config.dt / config.substeps
    return torch.where(q > 1e-12, -h / torch.log(q.clamp(min=1e-300)), torch.zeros_like(q))


def clamp_theta(theta: torch.Tensor) -> torch.Tensor:
    """The physical lower bounds ``PARAM_MIN`` (a monotone map: boxes stay boxes)."""
    low = torch.tensor(PARAM_MIN, dtype=theta.dtype, device=theta.device)
    return torch.maximum(theta, low)


def physical_theta(theta: torch.Tensor, weight_bounds: tuple[torch.Tensor, torch.Tensor] | None = None
                   ) -> torch.Tensor:
    """The physical car nearest ``theta [..., 7]`` in the yaw split: ``clamp_theta``, then the
    yaw gain ``theta_4 + theta_5`` (>= 0) split as ``k (1 - w), k w`` by the lag weight ``w`` of
    the speed channel (the simulator has one actuator lag for both actuators).
    ``weight_bounds``: ``(w_lo, w_hi)``, broadcastable to ``theta[..., 0]``: ``w`` is held inside
    them first, the acceleration gain ``theta_0 + theta_1`` kept (``models.lag_profile``: the
    lags the data admits).

    Why: the command/actuator split of the yaw gain is the direction slow or noisy data pin
    down last (the two features differ only while the steering moves), so an ellipsoid's
    longest axes put members at e.g. ``(+4.7, -4.5)``: a yaw rate that flips with every
    steering change, which no car has; a planner checking such members sees crashes no car makes.
    """
    t = clamp_theta(theta)
    gain = t[..., 0] + t[..., 1]
    w = (t[..., 1] / gain).clamp(0.0, MAX_LAG_WEIGHT)
    accel = (t[..., 0], t[..., 1])
    if weight_bounds is not None:
        lo, hi = (torch.as_tensor(b, dtype=t.dtype, device=t.device) for b in weight_bounds)
        w = torch.minimum(torch.maximum(w, lo), hi)
        accel = (gain * (1 - w), gain * w)
    k = (t[..., 4] + t[..., 5]).clamp(min=0.0)
    return torch.stack([accel[0], accel[1], t[..., 2], t[..., 3], k * (1 - w), k * w, t[..., 6]], -1)


SPEED_PARAMS = 4
"""``theta``'s first four entries (command and actuator gain, drag, rolling resistance): the
speed channel's block of the set's metric, every one bounded below."""


def _active_sets(n: int) -> torch.Tensor:
    return (torch.arange(2 ** n)[:, None] >> torch.arange(n)) & 1 == 1  # [2^n, n]


def project_to_physical(points: torch.Tensor, gram: torch.Tensor) -> torch.Tensor:
    """Points ``[B, M, 7]`` of a confidence set with metric ``gram [B, 7, 7]`` moved to the
    nearest point of ``PARAM_MIN``'s region in that metric: ``argmin (x - p)^T G (x - p)``
    subject to ``x >= PARAM_MIN`` (points inside are kept).

    The set's metric is block-diagonal by channel (each channel's rows touch only its own
    parameters), so the speed block (``SPEED_PARAMS``, all bounded) is solved exactly by
    enumerating its 16 active sets (each a 4 x 4 solve; the feasible candidate of least cost
    is the optimum of the convex problem), and the slip gain is clamped; the yaw gains have no
    bound. Why not clamp each coordinate: the data ties the coordinates together. Driving
    straight ahead the command and the rolling resistance's ``sign(v)`` feature are both
    constant, so only ``theta_0 - theta_3`` is known and the set's longest axis runs along
    ``theta_0 + theta_3``; its far end has a negative rolling resistance and a small command
    gain, and clamped it becomes a car of gain 0.05 m/s^2 that neither accelerates nor brakes
    (every braking plan crashes under it), though the data shows 3 m/s^2. In the data's metric
    the nearest physical car moves along the directions the data leaves free and keeps what the
    data pins down."""
    if points.dim() != 3 or points.shape[-1] != NUM_PARAMS or gram.shape != (points.shape[0], NUM_PARAMS, NUM_PARAMS):
        raise ValueError(f"points must be [B, M, {NUM_PARAMS}] and gram [B, {NUM_PARAMS}, {NUM_PARAMS}], got "
                         f"{tuple(points.shape)} and {tuple(gram.shape)}")
    p = points.to(torch.float64)
    k = SPEED_PARAMS
    low = torch.tensor(PARAM_MIN[:k], dtype=torch.float64, device=p.device)
    g = gram.to(torch.float64)[:, None, :k, :k]
    m = p[..., :k]  # [B, M, 4]
    active = _active_sets(k).to(p.device)[:, None, None]  # [16, 1, 1, 4]
    eye = torch.eye(k, dtype=torch.float64, device=p.device)
    g = g.expand(-1, m.shape[1], -1, -1)  # [B, M, 4, 4]
    a = torch.where(active[..., None], eye, g)  # active rows: x_i = low_i; free rows: (G (x - m))_i = 0
    rhs = torch.where(active, low, (g @ m[..., None])[..., 0])
    x = torch.linalg.solve(a, rhs)  # [16, B, M, 4]
    feasible = (x >= low - 1e-9).all(-1)
    d = x - m
    cost = torch.einsum("sbmi,bmij,sbmj->sbm", d, g, d)
    best = torch.where(feasible, cost, torch.full_like(cost, math.inf)).argmin(0)  # [B, M]
    speed = torch.gather(x, 0, best[None, ..., None].expand(1, *best.shape, k))[0]
    inside = (m >= low).all(-1, keepdim=True)
    speed = torch.where(inside, m, speed.clamp(min=low))
    rest = clamp_theta(p)[..., k:]
    return torch.cat([speed, rest], -1).to(points.dtype)


def _weight_of_theta(theta: torch.Tensor) -> torch.Tensor:
    t = clamp_theta(theta)
    return t[..., 1] / (t[..., 0] + t[..., 1])


def filter_rate(theta: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(), upper: bool | None = None
                ) -> torch.Tensor:
    """Per-sub-step actuator retention ``q [...]`` implied by ``theta [..., 7]`` (``r = q^n``)."""
    return _q_of_weight(_weight_of_theta(theta.to(torch.float64)), config.substeps, upper).to(theta.dtype)


def physical_parameters(theta: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig()) -> dict[str, torch.Tensor]:
    """The car behind ``theta [..., 7]``: acceleration gain, lag, drag, rolling resistance,
    steering gain and wheelbase (the last two from the yaw and slip channels together)."""
    t = clamp_theta(theta.to(torch.float64))
    gain = t[..., 0] + t[..., 1]
    yaw = t[..., 4] + t[..., 5]
    return {
        "accel_gain": gain,
        "actuation_lag": lag_from_weight(t[..., 1] / gain, config),
        "drag": t[..., 2],
        "rolling_resistance": t[..., 3],
        "steering_gain": t[..., 6],
        "wheelbase": t[..., 6] / yaw,
    }


def lattice_wheelbase(theta: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                      lattice_steering: float | None = None) -> torch.Tensor:
    """The wheelbase ``[...]`` at which a bicycle at full lock ``lattice_steering`` (default
    ``config.max_steering``) turns as tightly as the car behind ``theta [..., 7]`` at full
    command: the cost-to-go lattice's car (``planning.cost_to_go``) for this estimate.

    The grey box's steady full-lock yaw rate per metre is ``(theta_4 + theta_5) f(1)`` (``f``
    the yaw feature at the grey box's own steering scale); the lattice's is ``f_lattice(1) / L``.
    """
    t = clamp_theta(theta.to(torch.float64))
    steering = config.max_steering if lattice_steering is None else float(lattice_steering)
    return bicycle_turn(steering) / ((t[..., 4] + t[..., 5]) * bicycle_turn(config.max_steering)).clamp(min=1e-6)


# --------------------------------------------------------------------------------------------
# Features (estimation) and the point model (prediction)
# --------------------------------------------------------------------------------------------
def bicycle_turn(delta) -> torch.Tensor:
    """Yaw per metre driven times the wheelbase of the bicycle at steering ``delta`` (rad), slip
    about the footprint centre: ``tan(delta) cos(atan(tan(delta) / 2))``."""
    tan_d = torch.tan(torch.as_tensor(delta, dtype=torch.float64) if not torch.is_tensor(delta) else delta)
    return tan_d * torch.rsqrt(1.0 + 0.25 * tan_d * tan_d)


def _yaw_feature(u: torch.Tensor, config: GreyBoxConfig) -> torch.Tensor:
    return bicycle_turn(config.max_steering * u.clamp(-1.0, 1.0))


def _slip_feature(u: torch.Tensor, config: GreyBoxConfig) -> torch.Tensor:
    return 0.5 * torch.tan(config.max_steering * u.clamp(-1.0, 1.0))


def _heading(obs: torch.Tensor) -> torch.Tensor:
    return torch.atan2(obs[..., 5], obs[..., 4])


def transition_features(observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor,
                        actuator: torch.Tensor, q: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig()
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Regression rows of transitions: ``phi [..., 3, 7]``, ``y [..., 3]``, ``valid [..., 3]``.

    One row per channel (speed, yaw, slip), unscaled (divide by the channel noise before
    fitting). ``actuator [..., 2]`` is the actuator state at the decision's start and ``q [...]``
    the filter rate it was computed with. Rows the linear structure does not describe are
    marked invalid: speed rows at a speed limit, at rest or crossing zero (rolling resistance
    and the limits clip there); slip rows below 0.1 m/s (no direction).
    """
    for name, value, last in (("observation", observation, 6), ("action", action, 2),
                              ("next_observation", next_observation, 6), ("actuator", actuator, 2)):
        if not torch.is_tensor(value):
            raise TypeError(f"{name} must be a tensor, got {type(value).__name__}")
        if value.shape[-1] != last:
            raise ValueError(f"{name} must end in {last}, got {tuple(value.shape)}")
    obs, nxt = observation.to(torch.float64), next_observation.to(torch.float64)
    c = action.to(torch.float64).clamp(-1.0, 1.0)
    s = actuator.to(torch.float64)
    q = torch.as_tensor(q, dtype=torch.float64, device=obs.device)
    n, dt = config.substeps, config.dt
    r = q ** n
    s_next = c + (s - c) * r[..., None]
    v0, v1 = speed_from_observation(obs), speed_from_observation(nxt)
    sin_d = nxt[..., 5] * obs[..., 4] - nxt[..., 4] * obs[..., 5]
    cos_d = nxt[..., 4] * obs[..., 4] + nxt[..., 5] * obs[..., 5]
    dpsi = torch.atan2(sin_d, cos_d)
    # Sub-step means of the speed: drag acts on v_0..v_{n-1}, the pose moves with v_1..v_n.
    v_drag = v0 + (n - 1) / (2 * n) * (v1 - v0)
    v_bar = v0 + (n + 1) / (2 * n) * (v1 - v0)
    ref = _heading(nxt) - dpsi / n
    v_lon = nxt[..., 2] * torch.cos(ref) + nxt[..., 3] * torch.sin(ref)
    v_lat = -nxt[..., 2] * torch.sin(ref) + nxt[..., 3] * torch.cos(ref)
    zero = torch.zeros_like(v0)
    speed_row = torch.stack([c[..., 0], s[..., 0], -v_drag, -torch.sign(v0), zero, zero, zero], -1)
    yaw_row = torch.stack([zero, zero, zero, zero, v_bar * _yaw_feature(c[..., 1], config),
                           v_bar * _yaw_feature(s[..., 1], config), zero], -1)
    slip_row = torch.stack([zero] * 6 + [v_lon * _slip_feature(s_next[..., 1], config)], -1)
    phi = torch.stack([speed_row, yaw_row, slip_row], -2)
    y = torch.stack([(v1 - v0) / dt, dpsi / dt, v_lat], -1)
    eps = 1e-4
    speed_ok = (v0 * v1 > 0) & (v0.abs() > 1e-3) & (v1 < config.max_speed - eps) \
        & (v1 > -config.max_reverse_speed + eps)
    valid = torch.stack([speed_ok, torch.ones_like(speed_ok), v1.abs() > 0.1], -1)
    valid = valid & torch.isfinite(phi).all(-1) & torch.isfinite(y)
    return phi, y, valid


def step_coefficients(theta: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                      q: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """What ``greybox_step`` derives from ``theta [..., 7]`` (float64): computed once per
    decision by the model set instead of once per predicted step."""
    t = clamp_theta(theta.to(torch.float64))
    if q is None:
        q = filter_rate(t, config)
    q = q.to(torch.float64)
    n = config.substeps
    h = config.dt / n
    k = torch.arange(1, n + 1, dtype=torch.float64, device=t.device)
    roll = h * t[..., 3]
    # contiguous: a compiled kernel vectorises across rows only where every input is dense
    return {"gain": t[..., 0] + t[..., 1], "yaw_cmd": t[..., 4].contiguous(), "yaw_act": t[..., 5].contiguous(),
            "keep": 1.0 - h * t[..., 2], "roll": roll, "neg_roll": -roll, "slip": t[..., 6].contiguous(),
            "q_pow": q[..., None] ** k, "q": q.contiguous()}


def expected_clipped_command(command: torch.Tensor, sigma: float) -> torch.Tensor:
    """``E[clip(u + e, -1, 1)]`` for ``e ~ N(0, sigma^2)`` per component (``u`` clipped first):
    ``u - sigma g((u - 1) / sigma) + sigma g((-1 - u) / sigma)`` with ``g(z) = z Phi(z) + phi(z)``
    (``E[max(x, 0)]`` of a unit normal shifted by ``z``). ``sigma == 0``: the clipped command."""
    u = command.clamp(-1.0, 1.0)
    if sigma <= 0:
        return u

    def g(z):
        return z * torch.special.ndtr(z) + torch.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)

    return u - sigma * g((u - 1.0) / sigma) + sigma * g((-1.0 - u) / sigma)


def greybox_step(theta: torch.Tensor, observation: torch.Tensor, action: torch.Tensor,
                 actuator: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                 q: torch.Tensor | None = None, coefficients: dict | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """One decision of the grey-box car: ``(next_observation [..., 6], next_actuator [..., 2])``.

    ``theta [..., 7]`` broadcasts against the batch; ``q`` (the filter rate of ``theta``) may be
    passed precomputed, or all of ``step_coefficients`` (the model set does: fewer kernels per
    predicted step). The sub-steps are the simulator's (actuators, speed with drag, rolling
    resistance and limits, then the pose); only the speed recursion runs step by step, the
    actuators, slip directions and pose sums are computed for all sub-steps at once.
    """
    dtype = observation.dtype
    co = coefficients if coefficients is not None else step_coefficients(theta, config, q)
    obs = observation.to(torch.float64)
    c = expected_clipped_command(action.to(torch.float64), config.command_noise)
    s = actuator.to(torch.float64)
    n, dt = config.substeps, config.dt
    h = dt / n
    v = speed_from_observation(obs)
    psi = _heading(obs)
    q_pow = co["q_pow"]  # [..., n]: sub-steps last (reductions over the last dim are the fast ones)
    steer = c[..., 1:2] + (s[..., 1:2] - c[..., 1:2]) * q_pow  # actuator state of every sub-step
    accel = (co["gain"] * h)[..., None] * (c[..., 0:1] + (s[..., 0:1] - c[..., 0:1]) * q_pow)
    yaw_per_speed = co["yaw_cmd"] * _yaw_feature(c[..., 1], config) + co["yaw_act"] * _yaw_feature(s[..., 1], config)
    keep, roll, neg_roll = co["keep"], co["roll"], co["neg_roll"]
    speeds = []
    for i in range(n):
        v = torch.addcmul(accel[..., i], v, keep)
        v = v - torch.maximum(torch.minimum(v, roll), neg_roll)  # sign(v) max(|v| - roll, 0)
        v = v.clamp(-config.max_reverse_speed, config.max_speed)
        speeds.append(v)
    speed = torch.stack(speeds, -1)  # [..., n]
    travelled = torch.cumsum(speed, -1)
    turn = (h * yaw_per_speed)[..., None]
    headings = psi[..., None] + turn * (travelled - speed)  # heading at the start of each sub-step
    direction = headings + torch.atan(co["slip"][..., None] * _slip_feature(steer, config))
    move = h * speed
    x = obs[..., 0] + (move * torch.cos(direction)).sum(-1)
    y = obs[..., 1] + (move * torch.sin(direction)).sum(-1)
    psi = psi + turn[..., 0] * travelled[..., -1]
    s_next = c + (s - c) * q_pow[..., -1:]
    last = direction[..., -1]
    vx, vy = v * torch.cos(last), v * torch.sin(last)
    out = torch.stack([x, y, vx, vy, torch.cos(psi), torch.sin(psi)], -1)
    return out.to(dtype), s_next.to(dtype)


def greybox_step_unrolled(theta: torch.Tensor | None, observation: torch.Tensor, action: torch.Tensor,
                          actuator: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                          q: torch.Tensor | None = None, coefficients: dict | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """``greybox_step`` as the sub-step loop itself (the same car, equal to float rounding).

    Every operation is on whole rows (no sub-step dimension): many more small kernels than
    ``greybox_step`` in eager mode, but the form ``torch.compile`` vectorises across the rows
    of a rollout (the stacked form's innermost dimension is the 5 sub-steps, a fifth of a SIMD
    register), so the compiled rollouts run this one (``GreyBoxModelSet.compiled_rollout`` and
    ``compiled_forward``).
    Also the reference the vectorised step is tested against. Arguments as ``greybox_step``;
    it computes in the coefficients' dtype (float64 from ``step_coefficients``).
    """
    dtype = observation.dtype
    co = coefficients if coefficients is not None else step_coefficients(theta, config, q)
    work = co["gain"].dtype
    obs = observation.to(work)
    # each channel on its own: a [..., 2] tensor in the loop would make the compiled kernel
    # vectorise over its two channels instead of the rows
    c = expected_clipped_command(action.to(work), config.command_noise)
    c_acc, c_steer = c[..., 0], c[..., 1]
    s_acc, s_steer = actuator[..., 0].to(work), actuator[..., 1].to(work)
    n, dt = config.substeps, config.dt
    h = dt / n
    v = speed_from_observation(obs)
    psi = _heading(obs)
    x, y = obs[..., 0], obs[..., 1]
    gain_h = h * co["gain"]
    yaw_per_speed = co["yaw_cmd"] * _yaw_feature(c_steer, config) + co["yaw_act"] * _yaw_feature(s_steer, config)
    turn = h * yaw_per_speed
    keep, roll, slip = co["keep"], co["roll"], co["slip"]
    # Sub-steps as the simulator orders them: actuators, speed (drag, rolling, limits), pose.
    q = co["q"]
    qk = torch.ones_like(q)
    for _ in range(n):
        qk = qk * q
        steer = c_steer + (s_steer - c_steer) * qk
        v = v * keep + gain_h * (c_acc + (s_acc - c_acc) * qk)
        v = torch.sign(v) * torch.clamp(v.abs() - roll, min=0.0)
        v = torch.clamp(v, -config.max_reverse_speed, config.max_speed)
        direction = psi + torch.atan(slip * _slip_feature(steer, config))
        x = x + h * v * torch.cos(direction)
        y = y + h * v * torch.sin(direction)
        psi = psi + turn * v
    # stacked channel-first and returned as [..., C] views: each channel stays one dense row
    # vector, so the next step's loads are contiguous too
    s_next = torch.stack([c_acc + (s_acc - c_acc) * qk, c_steer + (s_steer - c_steer) * qk], 0)
    vx, vy = v * torch.cos(direction), v * torch.sin(direction)
    out = torch.stack([x, y, vx, vy, torch.cos(psi), torch.sin(psi)], 0)
    return torch.movedim(out.to(dtype), 0, -1), torch.movedim(s_next.to(dtype), 0, -1)


PACKED_COEFFICIENTS = ("gain", "yaw_cmd", "yaw_act", "keep", "roll", "slip", "q")
"""The ``step_coefficients`` ``greybox_step_unrolled`` reads, in the order ``greybox_step_packed`` takes them."""


def greybox_step_packed(coefficients: torch.Tensor, observation: torch.Tensor, action: torch.Tensor,
                        actuator: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig()
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """``greybox_step_unrolled`` with its coefficients stacked in one tensor ``[7, ...]``
    (``PACKED_COEFFICIENTS``): what the compiled rollouts call, one input to guard instead of
    seven (a compiled call's fixed cost, ~60 us on a CPU, is most of a step for one lot)."""
    co = dict(zip(PACKED_COEFFICIENTS, coefficients.unbind(0), strict=True))
    return greybox_step_unrolled(None, observation, action, actuator, config, coefficients=co)


TRACKING_GAIN_NAMES = ("position", "speed", "heading")
"""The gains of :func:`tracking_actions`, in the order its ``gains`` take them."""


def tracking_actions(actions: torch.Tensor, states: torch.Tensor, gains: torch.Tensor) -> torch.Tensor:
    """Each member's commands ``[K, N, 2]`` when it follows member 0's trajectory with feedback:
    the shared ``actions [K, N, 2]`` plus ``gains [3]`` (``TRACKING_GAIN_NAMES``) times member 0's lead
    along its heading (m) and in signed speed (m/s) on the acceleration command, and times its
    heading lead (rad, signed by member 0's direction of travel) on the steering command,
    clipped to [-1, 1]. Member 0's own commands are unchanged (its errors are zero).

    Why: the planner re-plans every decision, so the car it drives corrects its errors at the
    next decision; members run open loop instead spread far wider than that closed loop (0.8-2.4 m
    along a bay by a 4 s horizon's end under observation noise, where the set is wide), and a
    plan that brings the estimate to the goal then runs the fastest member into the bay's end.
    Members that track the nominal plan (an ancillary controller, as in tube MPC) keep what
    feedback cannot remove: a member whose brakes are weaker than the estimate's still stops
    later once the commands saturate."""
    ref = states[:1]
    dx, dy = ref[..., 0] - states[..., 0], ref[..., 1] - states[..., 1]
    cos_r, sin_r, cos_k, sin_k = ref[..., 4], ref[..., 5], states[..., 4], states[..., 5]
    lead = dx * cos_r + dy * sin_r
    ref_speed = speed_from_observation(ref)
    speed_lead = ref_speed - speed_from_observation(states)
    heading_lead = torch.atan2(sin_r * cos_k - cos_r * sin_k, cos_r * cos_k + sin_r * sin_k)
    accel = actions[..., 0] + gains[0] * lead + gains[1] * speed_lead
    steer = actions[..., 1] + gains[2] * torch.sign(ref_speed) * heading_lead
    return torch.stack([accel.clamp(-1.0, 1.0), steer.clamp(-1.0, 1.0)], -1)


def hold_reserve(actions: torch.Tensor, reserve: float) -> torch.Tensor:
    """``actions [..., 2]`` with the acceleration command held within ±(1 - ``reserve``).

    Why: with tracking members, the feedback of a member that brakes weaker than the estimate
    asks for more than the plan's command, up to full; a plan predicted to stop on the whole
    command range then leaves the real car (which has only the plan's command, weakened on
    average by the env's clip under action noise) nothing to stop with. Tube MPC pairs its
    ancillary controller with such tightened input bounds for the nominal plan; the first
    step, the command the car executes, keeps the whole range (the re-planning that follows
    is the real car's feedback)."""
    limit = 1.0 - reserve
    return torch.stack([actions[..., 0].clamp(-limit, limit), actions[..., 1]], -1)


def greybox_rollout_packed(coefficients: torch.Tensor, observation: torch.Tensor, actuator: torch.Tensor,
                           actions: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                           tracking: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``greybox_step_packed`` over a whole horizon as one ``scan``: ``observation [K, N, 6]``
    and ``actuator [K, N, 2]`` (best as channel-major views), ``actions [H, 2, N]`` (each step's
    commands channel-first, shared by the K members) -> the states ``[H, K, N, 6]`` and the
    last actuator state ``[K, N, 2]``.

    What the compiled rollouts call: compiled, the H steps are one loop inside one generated
    call instead of H calls, each of which costs a CPU ~40-60 us before any arithmetic (more
    than the step itself for one lot). ``scan`` is a prototype operator of torch (its compiled
    form is tested against the stepwise rollout on the tested torch release). ``tracking``: the
    members follow member 0 with :func:`tracking_actions`'s gains (None: open loop).
    """
    from torch._higher_order_ops import scan

    k, n = observation.shape[0], observation.shape[1]
    # the carry keeps the step's channel-major layout, so the loop starts in it too
    observation, actuator = _channel_major(observation), _channel_major(actuator)

    def body(carry, action):
        state, memory = carry
        commands = action.T[None].expand(k, n, 2)
        if tracking is not None:
            commands = tracking_actions(commands, state, tracking)
        state, memory = greybox_step_packed(coefficients, state, commands, memory, config)
        # scan's outputs may not alias each other or its inputs
        return (state.clone(), memory.clone()), state.clone()

    (_, memory), states = scan(body, (observation, actuator), actions)
    return states, memory


# --------------------------------------------------------------------------------------------
# Offline fit from a dataset of transitions
# --------------------------------------------------------------------------------------------
def episodes_from_dataset(dataset: TensorDictBase, continuity_tol: float = 1e-5) -> dict[str, torch.Tensor]:
    """The dataset's transitions as padded episodes ``[E, T, ...]`` in time order.

    Rows are grouped by ``episode`` (a stable sort keeps collection order) and a group is
    split wherever ``observation`` does not continue the previous ``("next", "observation")``,
    so the previous action (and the actuator state) is always that of the same car's past.
    Returns ``observation``, ``action``, ``next_observation``, ``valid [E, T]`` and, when the
    dataset has it, ``crashed [E, T]``.
    """
    if not isinstance(dataset, TensorDictBase):
        raise TypeError(f"dataset must be a TensorDict, got {type(dataset).__name__}")
    keys = dataset.keys(include_nested=True, leaves_only=True)
    for key in ("observation", "action", ("next", "observation"), "episode"):
        if key not in keys:
            raise ValueError(f"dataset lacks key {key!r}")
    episode = dataset.get("episode")
    order = torch.sort(episode, stable=True).indices
    obs = dataset.get("observation")[order].to(torch.float64)
    act = dataset.get("action")[order].to(torch.float64)
    nxt = dataset.get(("next", "observation"))[order].to(torch.float64)
    ep = episode[order]
    crashed = dataset.get(("next", "crashed"))[order].reshape(-1) if ("next", "crashed") in keys else None
    start = torch.ones(len(ep), dtype=torch.bool)
    if len(ep) > 1:
        same = ep[1:] == ep[:-1]
        continues = (obs[1:] - nxt[:-1]).abs().amax(-1) <= continuity_tol
        start[1:] = ~(same & continues)
    seg = torch.cumsum(start.long(), 0) - 1
    num = int(seg[-1]) + 1 if len(seg) else 0
    first = torch.nonzero(start).reshape(-1)
    pos = torch.arange(len(ep)) - first[seg]
    length = int(pos.max()) + 1 if len(pos) else 0
    out = {}
    for name, value in (("observation", obs), ("action", act), ("next_observation", nxt)):
        padded = value.new_zeros(num, length, value.shape[-1])
        padded[seg, pos] = value
        out[name] = padded
    valid = torch.zeros(num, length, dtype=torch.bool)
    valid[seg, pos] = True
    out["valid"] = valid
    if crashed is not None:
        c = torch.zeros(num, length, dtype=torch.bool)
        c[seg, pos] = crashed.bool()
        out["crashed"] = c
    return out


def actuator_states(actions: torch.Tensor, q: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                    initial: torch.Tensor | None = None) -> torch.Tensor:
    """Actuator state at the start of every decision ``[E, T, 2]`` for actions ``[E, T, 2]``.

    ``s_0`` = ``initial`` (zero: the simulator resets its actuators with the episode),
    ``s_{t+1} = c_t + (s_t - c_t) q^n``. ``q`` is a scalar or ``[E]``.
    """
    if actions.dim() != 3 or actions.shape[-1] != 2:
        raise ValueError(f"actions must be [E, T, 2], got {tuple(actions.shape)}")
    c = actions.clamp(-1.0, 1.0)
    r = (torch.as_tensor(q, dtype=c.dtype) ** config.substeps).expand(c.shape[0])[:, None]
    s = c.new_zeros(c.shape[0], 2) if initial is None else initial.to(c.dtype)
    out = []
    for t in range(c.shape[1]):  # a recursion in time, batched over episodes
        out.append(s)
        s = c[:, t] + (s - c[:, t]) * r
    return torch.stack(out, 1) if out else c.new_zeros(c.shape)


@dataclass
class GreyBoxFit:
    """The offline estimate: the prior for every episode's online estimator."""

    estimator: ConfidenceEllipsoid
    """Batch-1 ridge estimator on noise-scaled rows (unit noise)."""
    noise_scale: torch.Tensor
    """Per-channel noise scale ``[3]`` the rows were divided by (speed m/s^2, yaw rad/s, slip m/s)."""
    config: GreyBoxConfig = field(default_factory=GreyBoxConfig)
    prior: GenericCar = field(default_factory=GenericCar)
    residual_rms: torch.Tensor | None = None
    """Per-channel RMS of the final fit's residuals (unscaled)."""
    step_error: torch.Tensor | None = None
    """One-step error bound ``[6]`` of the fitted car (``STEP_ERROR_DIMS``): what the physics
    misses, for the interval predictor to add each step."""

    @property
    def theta(self) -> torch.Tensor:
        return self.estimator.theta[0]

    def physical(self) -> dict[str, float]:
        return {k: float(v) for k, v in physical_parameters(self.theta, self.config).items()}


def _scaled_rows(phi, y, valid, noise_scale):
    scale = noise_scale.to(phi.dtype)
    return phi / scale[:, None], y / scale, valid


def _pseudo_linear_fit(ep: dict, config: GreyBoxConfig, prior: GenericCar, lam: float, bound: float,
                       iterations: int, scale: torch.Tensor | None, noise_inflation: float, noise_floor,
                       per_episode: bool):
    """Iterate lag -> actuator states -> rows -> ridge solve; one estimator, or one per episode."""
    mask = ep["valid"] & ~ep.get("crashed", torch.zeros_like(ep["valid"]))
    e = mask.shape[0]
    b = e if per_episode else 1
    theta_prior = prior.theta(config)
    theta = theta_prior.expand(b, NUM_PARAMS).clone()

    def solve(phi, y, valid, chan_scale):
        est = ConfidenceEllipsoid(NUM_PARAMS, b, lam=lam, sigma=1.0, bound=bound, prior_mean=theta_prior)
        p, t, v = _scaled_rows(phi, y, valid, chan_scale)
        est.fit(p.reshape(b, -1, NUM_PARAMS), t.reshape(b, -1), v.reshape(b, -1))
        return est

    q_prev = None
    for _ in range(iterations):
        q = filter_rate(theta, config).expand(e) if not per_episode else filter_rate(theta, config)
        if q_prev is not None and bool(((q - q_prev).abs() < 1e-7).all()):
            break  # the lag (hence every actuator state) no longer moves: converged
        q_prev = q
        act_state = actuator_states(ep["action"], q, config)
        phi, y, valid = transition_features(ep["observation"], ep["action"], ep["next_observation"],
                                            act_state, q[:, None].expand(mask.shape), config)
        valid = valid & mask[..., None]
        if scale is None:
            first = solve(phi, y, valid, torch.ones(3, dtype=torch.float64))
            res = (y - (phi * first.theta[:, None, None] if per_episode else phi * first.theta[0]).sum(-1)) * valid
            rms = torch.sqrt((res ** 2).sum((0, 1)) / valid.sum((0, 1)).clamp(min=1))
            chan_scale = torch.maximum(rms * noise_inflation, torch.tensor(noise_floor, dtype=torch.float64))
        else:
            chan_scale = scale
        est = solve(phi, y, valid, chan_scale)
        theta = est.theta
    fitted = theta[:, None, None] if per_episode else theta[0]
    res = (y - (phi * fitted).sum(-1)) * valid
    rms = torch.sqrt((res ** 2).sum((0, 1)) / valid.sum((0, 1)).clamp(min=1))
    return est, chan_scale, rms


def calibrate_step_error(calibration: TensorDictBase, config: GreyBoxConfig = GreyBoxConfig(),
                         prior: GenericCar = GenericCar(), quantile: float = 1.0, inflation: float = 1.5,
                         iterations: int = 20) -> torch.Tensor:
    """One-step error bound ``[6]`` of a car the model has identified, over many cars.

    Each episode of ``calibration`` (e.g. cars drawn from the unknown-car ranges) gets its own
    fit (one batched solve), and the bound is the ``quantile`` of every episode's one-step
    errors under its own estimate, times ``inflation``: what the physics misses, whatever the
    car, as opposed to what a wrong estimate costs (the set's job).
    """
    if not (isinstance(quantile, (int, float)) and 0.0 < quantile <= 1.0):
        raise ValueError(f"quantile must be in (0, 1], got {quantile!r}")
    return torch.quantile(calibration_step_errors(calibration, config, prior, iterations), quantile, dim=0) * inflation


def calibration_step_errors(calibration: TensorDictBase, config: GreyBoxConfig = GreyBoxConfig(),
                            prior: GenericCar = GenericCar(), iterations: int = 20) -> torch.Tensor:
    """``|prediction - truth|`` ``[M, 6]`` (``STEP_ERROR_DIMS``) of every valid calibration
    transition under its own episode's fit (one batched solve): what ``calibrate_step_error``
    takes a quantile of, and whose root mean square is a Kalman filter's process noise."""
    ep = episodes_from_dataset(calibration)
    est, _, _ = _pseudo_linear_fit(ep, config, prior, 1.0, 5.0, iterations, None, 1.0, (0.02, 0.005, 0.005), True)
    return one_step_errors(est.theta[:, None], ep, config)


def fit_greybox(dataset: TensorDictBase, config: GreyBoxConfig = GreyBoxConfig(),
                prior: GenericCar = GenericCar(), lam: float = 1.0, bound: float = 5.0,
                iterations: int = 20, noise_scale: torch.Tensor | None = None,
                noise_inflation: float = 1.0, noise_floor: tuple[float, float, float] = (0.02, 0.005, 0.005),
                calibration: TensorDictBase | None = None, error_quantile: float = 1.0,
                error_inflation: float = 1.5) -> GreyBoxFit:
    """Fit ``theta`` on a dataset of transitions (``torchrl_park.data`` layout).

    Pseudo-linear least squares: actuator states from the current lag estimate (the prior's at
    first), rows, ridge solve towards the prior car, new lag; until the lag stops moving, at
    most ``iterations`` rounds. Unless
    ``noise_scale`` is given, each channel's noise scale is its residual RMS after a first
    unit-scaled solve, times ``noise_inflation`` and at least ``noise_floor``. ``bound`` is S,
    the a-priori bound on ``||theta - prior.theta()||``. Crashed transitions are left out.
    ``step_error`` is the ``error_quantile`` of the one-step errors times ``error_inflation``:
    of the fitted car on the fit data, or, given ``calibration`` (held-out episodes, e.g. of
    other cars), of each calibration episode's own fit (``calibrate_step_error``).
    """
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be an int >= 1, got {iterations!r}")
    if not (isinstance(noise_inflation, (int, float)) and noise_inflation > 0):
        raise ValueError(f"noise_inflation must be > 0, got {noise_inflation!r}")
    if not (isinstance(error_quantile, (int, float)) and 0.0 < error_quantile <= 1.0):
        raise ValueError(f"error_quantile must be in (0, 1], got {error_quantile!r}")
    ep = episodes_from_dataset(dataset)
    scale = None if noise_scale is None else torch.as_tensor(noise_scale, dtype=torch.float64)
    if scale is not None and scale.shape != (3,):
        raise ValueError(f"noise_scale must have shape [3], got {tuple(scale.shape)}")
    est, chan_scale, rms = _pseudo_linear_fit(ep, config, prior, lam, bound, iterations, scale, noise_inflation,
                                              noise_floor, per_episode=False)
    if calibration is None:
        errors = one_step_errors(est.theta[0], ep, config)
        step_error = torch.quantile(errors, error_quantile, dim=0) * error_inflation
    else:
        step_error = calibrate_step_error(calibration, config, prior, error_quantile, error_inflation, iterations)
    return GreyBoxFit(estimator=est, noise_scale=chan_scale, config=config, prior=prior, residual_rms=rms,
                      step_error=step_error)


def one_step_errors(theta: torch.Tensor, episodes: dict[str, torch.Tensor],
                    config: GreyBoxConfig = GreyBoxConfig()) -> torch.Tensor:
    """``|prediction - truth|`` per ``STEP_ERROR_DIMS`` ``[M, 6]`` over the valid, contact-free
    transitions of padded ``episodes``, actuators filtered with ``theta``'s lag. ``theta`` is
    ``[7]`` or ``[E, 1, 7]`` (one car per episode)."""
    q = filter_rate(theta, config)  # [] for one car, [E, 1] for one car per episode
    s = actuator_states(episodes["action"], q.reshape(-1) if q.dim() else q, config)
    pred, _ = greybox_step(theta, episodes["observation"], episodes["action"], s, config, q)
    truth = episodes["next_observation"]
    d_psi = torch.atan2(pred[..., 5] * truth[..., 4] - pred[..., 4] * truth[..., 5],
                        pred[..., 4] * truth[..., 4] + pred[..., 5] * truth[..., 5])
    d_v = speed_from_observation(pred) - speed_from_observation(truth)
    err = torch.stack([pred[..., 0] - truth[..., 0], pred[..., 1] - truth[..., 1], d_psi, d_v,
                       pred[..., 2] - truth[..., 2], pred[..., 3] - truth[..., 3]], -1).abs()
    ok = episodes["valid"] & ~episodes.get("crashed", torch.zeros_like(episodes["valid"]))
    return err[ok]


# --------------------------------------------------------------------------------------------
# The model set (Ensemble convention)
# --------------------------------------------------------------------------------------------
def _channel_major(x: torch.Tensor) -> torch.Tensor:
    """``x [..., C]`` as a view of a channel-first copy (each channel one dense vector), or ``x``
    itself where it already is one."""
    if x[..., 0].is_contiguous() and x.stride(-1) == x[..., 0].numel():
        return x
    return torch.movedim(torch.movedim(x, -1, 0).contiguous(), 0, -1)


class GreyBoxModelSet(nn.Module):
    """K grey-box cars per env row, in the ``Ensemble`` convention of ``models.ensemble``.

    ``theta [K, B, 7]``: member k of env row b. ``forward(state, action) -> [K, N, 6]`` where the
    N rows of a planner's flattened candidate batch belong to env row ``r // (N / B)``
    (``rollout_members``' layout). The actuator state is carried inside: a shared state
    ``[N, 6]`` starts a rollout from the stored per-row actuator state (``set_actuator``, what the
    online estimator tracks), a per-member state ``[K, N, 6]`` continues it, each member
    filtering its own commands with its own lag. ``step`` is the stateless form. ``tracking``
    (three gains, ``TRACKING_GAIN_NAMES``): members continuing a rollout follow member 0's
    trajectory with feedback (:func:`tracking_actions`) instead of running the shared commands
    open loop; None: open loop. ``reserve``: after a rollout's first step the shared
    acceleration commands are held within ±(1 - reserve) (:func:`hold_reserve`); 0: the whole range.
    """

    def __init__(self, theta: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                 actuator: torch.Tensor | None = None, tracking: tuple[float, float, float] | None = None,
                 reserve: float = 0.0):
        super().__init__()
        if not torch.is_tensor(theta):
            raise TypeError(f"theta must be a tensor, got {type(theta).__name__}")
        if theta.dim() == 2:
            theta = theta[:, None]
        if theta.dim() != 3 or theta.shape[-1] != NUM_PARAMS:
            raise ValueError(f"theta must be [K, B, {NUM_PARAMS}] or [K, {NUM_PARAMS}], got {tuple(theta.shape)}")
        self.config = config
        self.num_members, self.batch_size = theta.shape[0], theta.shape[1]
        self.tracking = check_tracking(tracking)
        self.reserve = check_reserve(reserve)
        theta = theta.to(torch.float64)
        self.register_buffer("theta", theta)
        self.register_buffer("q", filter_rate(theta, config))
        self.register_buffer("actuator", theta.new_zeros(self.batch_size, 2))
        if actuator is not None:
            self.set_actuator(actuator)
        self._memory: torch.Tensor | None = None
        self._coefficients: tuple[int, dict] | None = None
        self._packed: torch.Tensor | None = None  # the compiled kernel's [7, K, N] coefficients

    def set_actuator(self, actuator: torch.Tensor) -> None:
        """The actuator state ``[B, 2]`` each env row's rollouts start from."""
        if not torch.is_tensor(actuator) or actuator.shape != (self.batch_size, 2):
            raise ValueError(f"actuator must be a tensor [{self.batch_size}, 2], got "
                             f"{getattr(actuator, 'shape', type(actuator).__name__)}")
        self.actuator = actuator.to(self.theta)
        self._memory = None

    def _rows(self, n: int, what: torch.Tensor) -> torch.Tensor:
        """Per-env-row tensor ``[K, B, ...]`` -> per candidate row ``[K, N, ...]``."""
        if n % self.batch_size:
            raise ValueError(f"state has {n} rows, not a multiple of the model set's batch {self.batch_size}")
        rep = n // self.batch_size
        return what[:, :, None].expand(what.shape[0], self.batch_size, rep, *what.shape[2:]).reshape(
            what.shape[0], n, *what.shape[2:])

    def step(self, state: torch.Tensor, action: torch.Tensor, actuator: torch.Tensor, kernel=None
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """``state [N, 6] | [K, N, 6]``, ``action [N, 2]``, ``actuator [N, 2] | [K, N, 2]`` ->
        ``([K, N, 6], [K, N, 2])``; ``kernel``: None for the eager ``greybox_step``, or a
        compiled ``greybox_step_packed``."""
        if state.shape[-1] != 6 or state.dim() not in (2, 3):
            raise ValueError(f"state must be [N, 6] or [K, N, 6], got {tuple(state.shape)}")
        if state.dim() == 3 and state.shape[0] != self.num_members:
            raise ValueError(f"per-member state must lead with K={self.num_members}, got {tuple(state.shape)}")
        n = state.shape[-2]
        if action.shape != (n, 2):
            raise ValueError(f"action must be [{n}, 2], got {tuple(action.shape)}")
        k = self.num_members
        tracking = self._tracking_gains() if state.dim() == 3 else None  # a shared state has no lead
        state = state.expand(k, n, 6)
        actuator = actuator.to(state.dtype).expand(k, n, 2)
        commands = action.expand(k, n, 2) if tracking is None else tracking_actions(
            action.expand(k, n, 2), state, tracking.to(state.dtype))
        if kernel is None:
            return greybox_step(None, state, commands, actuator, self.config,
                                coefficients=self._step_coefficients(n))
        # A compiled kernel computes in float64 as the eager step does (float32 arithmetic
        # inside the step was 10-15% faster, but its rounding, amplified by the closed loop,
        # parted compiled episodes from eager ones) and gets each channel as a dense row vector
        # (see greybox_step_unrolled; its outputs already are, so only a rollout's first step
        # and its actions are copied).
        commands = _channel_major(action).expand(k, n, 2) if tracking is None else _channel_major(commands)
        return kernel(self._packed_coefficients(n), _channel_major(state), commands, _channel_major(actuator),
                      self.config)

    def _tracking_gains(self) -> torch.Tensor | None:
        return None if self.tracking is None else torch.tensor(self.tracking, dtype=torch.float64,
                                                                device=self.theta.device)

    def _step_coefficients(self, n: int) -> dict:
        """``step_coefficients`` of the set's cars on N candidate rows, cached per N."""
        if self._coefficients is None or self._coefficients[0] != n:
            theta = self._rows(n, self.theta)
            q = self._rows(n, self.q[..., None])[..., 0]
            self._coefficients = (n, step_coefficients(theta, self.config, q))
            self._packed = None
        return self._coefficients[1]

    def _packed_coefficients(self, n: int) -> torch.Tensor:
        """The compiled kernels' ``[7, K, N]`` float64 coefficients (``PACKED_COEFFICIENTS``)."""
        co = self._step_coefficients(n)
        if self._packed is None:
            self._packed = torch.stack([co[name] for name in PACKED_COEFFICIENTS])
        return self._packed

    def forward(self, state: torch.Tensor, action: torch.Tensor, kernel=None) -> torch.Tensor:
        n = state.shape[-2]
        fresh = state.dim() == 2 or self._memory is None or self._memory.shape[1] != n
        memory = self._rows(n, self.actuator[None])[0] if fresh else self._memory
        if state.dim() == 3 and self.reserve > 0:  # a rollout's later steps
            action = hold_reserve(action, self.reserve)
        out, self._memory = self.step(state, action, memory, kernel)
        return out

    def compiled_forward(self, state: torch.Tensor, action: torch.Tensor, compile_fn) -> torch.Tensor:
        """``forward`` with only the pure step kernel compiled, in its unrolled form
        (``compile_fn(greybox_step_packed)``, vectorised across the rows; float64 inside, the
        states' dtype out, as the eager step): the actuator state the
        set carries between calls and its per-row coefficients stay eager, so one graph serves
        every set and batch size (``planning.compiled``)."""
        return self.forward(state, action, kernel=compile_fn(greybox_step_packed))

    def compiled_rollout(self, state: torch.Tensor, actions: torch.Tensor, compile_fn) -> torch.Tensor:
        """The predicted states ``[H, K, N, 6]`` of ``actions [H, N, 2]`` from a shared state
        ``[N, 6]`` and the stored actuator state, in one compiled call of the whole horizon
        (``compile_fn(greybox_rollout_packed)``; ``planning.compiled``). Leaves the actuator
        state after the last step carried, as H ``forward`` calls would."""
        if state.dim() != 2 or state.shape[-1] != 6:
            raise ValueError(f"state must be a shared [N, 6], got {tuple(state.shape)}")
        n, k = state.shape[0], self.num_members
        if actions.dim() != 3 or actions.shape[1:] != (n, 2):
            raise ValueError(f"actions must be [H, {n}, 2], got {tuple(actions.shape)}")
        memory = self._rows(n, self.actuator[None])[0].to(state.dtype)
        if self.reserve > 0:  # as forward: the first step keeps the whole range
            actions = torch.cat([actions[:1], hold_reserve(actions[1:], self.reserve)])
        states, self._memory = compile_fn(greybox_rollout_packed)(
            self._packed_coefficients(n), _channel_major(state.expand(k, n, 6)),
            _channel_major(memory.expand(k, n, 2)), actions.to(state.dtype).transpose(1, 2).contiguous(),
            self.config, self._tracking_gains())
        return states


def check_tracking(tracking) -> tuple[float, float, float] | None:
    """``tracking`` as three finite gains >= 0 (``TRACKING_GAIN_NAMES``), or None; a ValueError naming it otherwise."""
    if tracking is None:
        return None
    values = tuple(tracking) if isinstance(tracking, (tuple, list)) else None
    if values is None or len(values) != len(TRACKING_GAIN_NAMES) or not all(
            isinstance(g, (int, float)) and not isinstance(g, bool) and math.isfinite(g) and g >= 0 for g in values):
        raise ValueError(f"tracking must be None or {len(TRACKING_GAIN_NAMES)} finite gains >= 0 "
                         f"{TRACKING_GAIN_NAMES}, got {tracking!r}")
    return tuple(float(g) for g in values)


def check_reserve(reserve) -> float:
    """``reserve`` as a number in [0, 1); a ValueError naming it otherwise."""
    if isinstance(reserve, bool) or not isinstance(reserve, (int, float)) or not 0.0 <= reserve < 1.0:
        raise ValueError(f"reserve must be a number in [0, 1) (the acceleration command held within "
                         f"±(1 - reserve) after a rollout's first step), got {reserve!r}")
    return float(reserve)


# --------------------------------------------------------------------------------------------
# Interval predictor through the car model
# --------------------------------------------------------------------------------------------
def param_boxes(theta_lo: torch.Tensor, theta_hi: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig()):
    """The clamped parameter box ``(lo, hi) [..., 7]`` and the sound box of its filter rates ``(q_lo, q_hi)``."""
    lo, hi = clamp_theta(theta_lo.to(torch.float64)), clamp_theta(theta_hi.to(torch.float64))
    if bool((lo > hi).any()):
        raise ValueError("theta_lo exceeds theta_hi somewhere")
    # w = t1 / (t0 + t1) rises with t1 and falls with t0 (both >= 0 after the clamp).
    w_lo = lo[..., 1] / (hi[..., 0] + lo[..., 1])
    w_hi = hi[..., 1] / (lo[..., 0] + hi[..., 1])
    q = (_q_of_weight(w_lo, config.substeps, upper=False), _q_of_weight(w_hi, config.substeps, upper=True))
    return (lo, hi), q


def _signed_speed_box(vx: Interval, vy: Interval, cos_h: Interval, sin_h: Interval) -> Interval:
    magnitude = iv.norm_of_box(vx, vy)
    forward = iv.add(iv.mul(vx, cos_h), iv.mul(vy, sin_h))
    return (torch.where(forward[0] >= 0, magnitude[0], -magnitude[1]),
            torch.where(forward[1] < 0, -magnitude[0], magnitude[1]))


def interval_state(obs_lo: torch.Tensor, obs_hi: torch.Tensor, actuator_lo: torch.Tensor,
                   actuator_hi: torch.Tensor) -> dict[str, Interval]:
    """The internal interval state (x, y, heading, signed speed, actuators) of an observation box."""
    iv.check_interval(obs_lo, obs_hi, "observation")
    iv.check_interval(actuator_lo, actuator_hi, "actuator")
    lo, hi = obs_lo.to(torch.float64), obs_hi.to(torch.float64)
    part = {i: (lo[..., i], hi[..., i]) for i in range(6)}
    point = bool((lo == hi).all())
    if point:  # exact heading and speed of a point observation
        psi = _heading(lo)
        v = speed_from_observation(lo)
        heading, speed = (psi, psi), (v, v)
    else:
        heading = iv.angle_of_box(part[4], part[5])
        speed = _signed_speed_box(part[2], part[3], part[4], part[5])
    a_lo, a_hi = actuator_lo.to(torch.float64), actuator_hi.to(torch.float64)
    return {"x": part[0], "y": part[1], "psi": heading, "v": speed,
            "s_acc": (a_lo[..., 0], a_hi[..., 0]), "s_steer": (a_lo[..., 1], a_hi[..., 1])}


def interval_step(theta_box: Interval, q_box: Interval, state: dict[str, Interval], act_lo: torch.Tensor,
                  act_hi: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                  step_error: torch.Tensor | None = None) -> tuple[dict[str, Interval], Interval]:
    """Sound one-decision step of ``greybox_step`` over boxes of parameters (``theta_box``,
    already clamped, with its filter-rate box ``q_box``), internal state and actions.

    Returns the next internal state and the observation box ``(lo, hi) [..., 6]``. Carrying the
    heading and speed as intervals (not cos/sin and velocity boxes) is what keeps it tight.
    ``step_error [..., 6]`` (x, y, heading, speed, vx, vy: ``STEP_ERROR_DIMS``) widens every
    step by the model's calibrated one-step error; without it the box covers the model only.
    """
    (t_lo, t_hi), (q_lo, q_hi) = theta_box, q_box
    th = {i: (t_lo[..., i], t_hi[..., i]) for i in range(NUM_PARAMS)}
    n, dt = config.substeps, config.dt
    h = dt / n
    a_lo, a_hi = act_lo.to(torch.float64).clamp(-1.0, 1.0), act_hi.to(torch.float64).clamp(-1.0, 1.0)
    c_acc, c_steer = (a_lo[..., 0], a_hi[..., 0]), (a_lo[..., 1], a_hi[..., 1])
    gain = iv.add(th[0], th[1])
    yaw_c = iv.monotone(lambda u: _yaw_feature(u, config), c_steer)
    yaw_s = iv.monotone(lambda u: _yaw_feature(u, config), state["s_steer"])
    yaw_per_speed = iv.add(iv.mul(th[4], yaw_c), iv.mul(th[5], yaw_s))
    keep = (1.0 - h * th[2][1], 1.0 - h * th[2][0])
    roll_lo, roll_hi = h * th[3][0], h * th[3][1]

    def rolling(v, roll):
        return torch.sign(v) * torch.clamp(v.abs() - roll, min=0.0)

    def limit(v):
        return torch.clamp(v, -config.max_reverse_speed, config.max_speed)

    x, y, psi, v = state["x"], state["y"], state["psi"], state["v"]
    ds_acc, ds_steer = iv.sub(state["s_acc"], c_acc), iv.sub(state["s_steer"], c_steer)
    qk = (torch.ones_like(q_lo), torch.ones_like(q_hi))
    for _ in range(n):
        qk = (qk[0] * q_lo, qk[1] * q_hi)  # q >= 0: q^k is monotone in q
        steer = iv.add(c_steer, iv.mul(ds_steer, qk))
        accel = iv.mul(gain, iv.add(c_acc, iv.mul(ds_acc, qk)))
        v = iv.add(iv.mul(v, keep), iv.scale(accel, h))
        # Non-decreasing in v; in the resistance it falls for v > 0 and rises for v < 0.
        v = (torch.where(v[0] > 0, rolling(v[0], roll_hi), rolling(v[0], roll_lo)),
             torch.where(v[1] >= 0, rolling(v[1], roll_lo), rolling(v[1], roll_hi)))
        v = iv.monotone(limit, v)
        slip = iv.monotone(lambda u: _slip_feature(u, config), steer)
        direction = iv.add(psi, iv.monotone(torch.atan, iv.mul(th[6], slip)))
        cos_d, sin_d = iv.cos(direction), iv.sin(direction)
        x = iv.add(x, iv.scale(iv.mul(v, cos_d), h))
        y = iv.add(y, iv.scale(iv.mul(v, sin_d), h))
        psi = iv.add(psi, iv.scale(iv.mul(v, yaw_per_speed), h))
    s_acc = iv.add(c_acc, iv.mul(ds_acc, qk))
    s_steer = iv.add(c_steer, iv.mul(ds_steer, qk))
    vx, vy = iv.mul(v, cos_d), iv.mul(v, sin_d)
    if step_error is not None:  # what the physics misses, calibrated on data (see fit_greybox)
        e = step_error.to(torch.float64)

        def grow(a, i):
            return a[0] - e[..., i], a[1] + e[..., i]

        x, y, psi, v = grow(x, 0), grow(y, 1), grow(psi, 2), grow(v, 3)
        vx, vy = grow(vx, 4), grow(vy, 5)
    cos_p, sin_p = iv.cos(psi), iv.sin(psi)
    parts = (x, y, vx, vy, cos_p, sin_p)
    obs = (torch.stack([p[0] for p in parts], -1), torch.stack([p[1] for p in parts], -1))
    nxt = {"x": x, "y": y, "psi": psi, "v": v, "s_acc": s_acc, "s_steer": s_steer}
    return nxt, obs


def interval_rollout(theta_lo: torch.Tensor, theta_hi: torch.Tensor, obs_lo: torch.Tensor, obs_hi: torch.Tensor,
                     actions: torch.Tensor, actuator_lo: torch.Tensor, actuator_hi: torch.Tensor,
                     config: GreyBoxConfig = GreyBoxConfig(), actions_hi: torch.Tensor | None = None,
                     step_error: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes ``lo, hi [..., H, 6]`` containing every trajectory of every car in the parameter box
    ``theta_lo/hi [..., 7]`` from every state in the box, along ``actions [..., H, 2]`` (or the
    action box ``actions .. actions_hi``), each step widened by ``step_error`` when given."""
    if actions.dim() < 2 or actions.shape[-1] != 2:
        raise ValueError(f"actions must be [..., H, 2], got {tuple(actions.shape)}")
    hi_actions = actions if actions_hi is None else actions_hi
    if hi_actions.shape != actions.shape:
        raise ValueError(f"actions_hi must be {tuple(actions.shape)}, got {tuple(hi_actions.shape)}")
    theta_box, q_box = param_boxes(theta_lo, theta_hi, config)
    state = interval_state(obs_lo, obs_hi, actuator_lo, actuator_hi)
    los, his = [], []
    for t in range(actions.shape[-2]):
        state, (lo, hi) = interval_step(theta_box, q_box, state, actions[..., t, :], hi_actions[..., t, :], config,
                                        step_error)
        los.append(lo)
        his.append(hi)
    return torch.stack(los, -2).to(obs_lo.dtype), torch.stack(his, -2).to(obs_lo.dtype)


class GreyBoxIntervalPredictor(nn.Module):
    """The parameter box ``[B, 7]`` of each env row as a planner-side interval model.

    ``rollout(observation [N, 6], actions [N, H, 2])`` gives sound boxes ``[N, H, 6]`` (rows of
    env row ``r // (N / B)``); ``forward_interval`` is the one-step form on 6-d boxes used by
    ``IntervalPlanner`` (looser: it re-derives heading and speed from the box every step).
    """

    def __init__(self, theta_lo: torch.Tensor, theta_hi: torch.Tensor, config: GreyBoxConfig = GreyBoxConfig(),
                 actuator: torch.Tensor | None = None, actuator_hi: torch.Tensor | None = None,
                 step_error: torch.Tensor | None = None):
        super().__init__()
        if theta_lo.shape != theta_hi.shape or theta_lo.dim() != 2 or theta_lo.shape[-1] != NUM_PARAMS:
            raise ValueError(f"theta_lo/theta_hi must both be [B, {NUM_PARAMS}], got {tuple(theta_lo.shape)} "
                             f"and {tuple(theta_hi.shape)}")
        self.config = config
        self.batch_size = theta_lo.shape[0]
        self.register_buffer("theta_lo", theta_lo.to(torch.float64))
        self.register_buffer("theta_hi", theta_hi.to(torch.float64))
        act = torch.zeros(self.batch_size, 2, dtype=torch.float64) if actuator is None else actuator.to(torch.float64)
        act_hi = act if actuator_hi is None else actuator_hi.to(torch.float64)
        if act.shape != (self.batch_size, 2) or act_hi.shape != act.shape:
            raise ValueError(f"actuator and actuator_hi must be [{self.batch_size}, 2], got {tuple(act.shape)}")
        self.register_buffer("actuator", act)
        self.register_buffer("actuator_hi", act_hi)
        err = None if step_error is None else torch.as_tensor(step_error, dtype=torch.float64)
        if err is not None and err.shape != (len(STEP_ERROR_DIMS),):
            raise ValueError(f"step_error must have shape [{len(STEP_ERROR_DIMS)}], got {tuple(err.shape)}")
        self.step_error = err

    def _rows(self, n: int, what: torch.Tensor) -> torch.Tensor:
        if n % self.batch_size:
            raise ValueError(f"{n} rows is not a multiple of the batch {self.batch_size}")
        return what.repeat_interleave(n // self.batch_size, dim=0)

    def rollout(self, observation: torch.Tensor, actions: torch.Tensor,
                observation_hi: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        n = observation.shape[0]
        if actions.dim() != 3 or actions.shape[0] != n:
            raise ValueError(f"actions must be [{n}, H, 2], got {tuple(actions.shape)}")
        hi = observation if observation_hi is None else observation_hi
        return interval_rollout(self._rows(n, self.theta_lo), self._rows(n, self.theta_hi), observation, hi,
                                actions, self._rows(n, self.actuator), self._rows(n, self.actuator_hi),
                                self.config, step_error=self.step_error)

    def forward_interval(self, obs_lo, obs_hi, act_lo, act_hi):
        n = obs_lo.shape[0]
        theta_box, q_box = param_boxes(self._rows(n, self.theta_lo), self._rows(n, self.theta_hi), self.config)
        # Without a carried actuator state every admissible state is possible.
        one = torch.ones(n, 2, dtype=torch.float64, device=obs_lo.device)
        state = interval_state(obs_lo, obs_hi, -one, one)
        _, (lo, hi) = interval_step(theta_box, q_box, state, act_lo, act_hi, self.config, self.step_error)
        return lo.to(obs_lo.dtype), hi.to(obs_lo.dtype)


# --------------------------------------------------------------------------------------------
# The LPV interval predictor (Efimov et al.; highway_env.interval.LPV), batched
# --------------------------------------------------------------------------------------------
def lpv_interval_step(x_lo: torch.Tensor, x_hi: torch.Tensor, a0: torch.Tensor, da: torch.Tensor,
                      b: torch.Tensor, u: torch.Tensor, d: torch.Tensor, omega_lo: torch.Tensor,
                      omega_hi: torch.Tensor, dt: float) -> Interval:
    """One Euler step of the interval predictor for ``dx = (A0 + sum_i l_i dA_i) x + B u + D w``,
    ``l`` in the simplex, ``w`` in ``[omega_lo, omega_hi]``, with Metzler ``A0``.

    Shapes: ``x [..., n]``, ``a0 [..., n, n]``, ``da [..., V, n, n]`` (the polytope's vertex
    deviations), ``b [..., n, m]``, ``u [..., m]``, ``d [..., n, r]``, ``omega [..., r]``.
    Uses the positive/negative-part bound of the polytopic term, as highway-env's
    ``LPV.step_interval_predictor`` does, for a batch of systems at once.
    """
    def pos(z):
        return z.clamp(min=0.0)

    def neg(z):
        return (-z).clamp(min=0.0)

    def mv(m, v):
        return (m @ v[..., None])[..., 0]

    da_p, da_n = pos(da).sum(-3), neg(da).sum(-3)
    bu = mv(b, u)
    lower = mv(a0, x_lo) - mv(da_p, neg(x_lo)) - mv(da_n, pos(x_hi)) + mv(pos(d), omega_lo) \
        - mv(neg(d), omega_hi) + bu
    upper = mv(a0, x_hi) + mv(da_p, pos(x_hi)) + mv(da_n, neg(x_lo)) + mv(pos(d), omega_hi) \
        - mv(neg(d), omega_lo) + bu
    return x_lo + dt * lower, x_hi + dt * upper


# --------------------------------------------------------------------------------------------
# Reference data: ParkingEnv's free motion without pymunk
# --------------------------------------------------------------------------------------------
def simulate_free_motion(cars, start: torch.Tensor, actions: torch.Tensor, dt: float = 0.1,
                         substeps: int = 5) -> torch.Tensor:
    """Observations ``[E, T+1, 6]`` of E cars driving ``actions [E, T, 2]`` from ``start [E, 3]``
    (x, y, heading; at rest, actuators at zero) in free space.

    The simulator's own arithmetic (``envs.dynamics.plan_substeps`` and the explicit-Euler pose
    update pymunk makes in free motion), so tests and calibration runs get ParkingEnv's
    transitions, lag included, at NumPy speed. ``cars`` is one ``CarDynamics`` or E of them.
    """
    import numpy as np

    from torchrl_park.envs.dynamics import CarDynamics, plan_substeps

    act = actions.detach().cpu().to(torch.float64).clamp(-1.0, 1.0).numpy()
    if act.ndim != 3 or act.shape[-1] != 2:
        raise ValueError(f"actions must be [E, T, 2], got {tuple(actions.shape)}")
    e, steps = act.shape[:2]
    if isinstance(cars, CarDynamics):
        cars = [cars] * e
    cars = list(cars)
    if len(cars) != e or not all(isinstance(c, CarDynamics) for c in cars):
        raise TypeError(f"cars must be a CarDynamics or a list of {e} of them")
    pose = start.detach().cpu().to(torch.float64).numpy().copy()
    if pose.shape != (e, 3):
        raise ValueError(f"start must be [{e}, 3], got {tuple(start.shape)}")
    names = ("wheelbase", "max_steering", "steering_gain", "max_acceleration", "max_speed",
             "max_reverse_speed", "drag", "rolling_resistance", "actuation_lag")
    params = {n: np.array([float(getattr(c, n)) for c in cars]) for n in names}
    speed, accel, steer = np.zeros(e), np.zeros(e), np.zeros(e)
    velocity = np.zeros((e, 2))
    h = dt / substeps
    out = np.zeros((e, steps + 1, 6))

    def record(t):
        out[:, t, :2] = pose[:, :2]
        out[:, t, 2:4] = velocity
        out[:, t, 4], out[:, t, 5] = np.cos(pose[:, 2]), np.sin(pose[:, 2])

    record(0)
    for t in range(steps):
        plan = plan_substeps(speed, accel, steer, act[:, t], params, h, substeps)
        omega = plan.speed * plan.yaw_per_speed
        heading = np.cumsum(np.concatenate([pose[None, :, 2], omega * h]), axis=0)
        direction = heading[:-1] + plan.beta
        pose[:, 0] += h * (plan.speed * np.cos(direction)).sum(0)
        pose[:, 1] += h * (plan.speed * np.sin(direction)).sum(0)
        pose[:, 2] = heading[-1]
        velocity = np.stack([plan.speed[-1] * np.cos(direction[-1]), plan.speed[-1] * np.sin(direction[-1])], -1)
        speed, accel, steer = plan.speed[-1].copy(), plan.accel[-1].copy(), plan.steer[-1].copy()
        record(t + 1)
    return torch.from_numpy(out)


def dataset_from_rollouts(observations: torch.Tensor, actions: torch.Tensor, first_episode: int = 0):
    """A flat dataset TensorDict (``torchrl_park.data`` keys used here) of padded-free rollouts
    ``observations [E, T+1, 6]``, ``actions [E, T, 2]``: one episode per rollout."""
    from tensordict import TensorDict

    e, steps = actions.shape[:2]
    episode = (torch.arange(e)[:, None] + first_episode).expand(e, steps).reshape(-1)
    return TensorDict({
        "observation": observations[:, :-1].reshape(-1, 6),
        "action": actions.reshape(-1, 2).to(observations.dtype),
        "next": {"observation": observations[:, 1:].reshape(-1, 6)},
        "episode": episode.to(torch.int64),
    }, batch_size=[e * steps])


# --------------------------------------------------------------------------------------------
# Plain-data form of a fit (method artifacts cross process boundaries as tensors and dicts)
# --------------------------------------------------------------------------------------------
_ESTIMATOR_TENSORS = ("gram", "gram_inv", "moment", "logdet", "count", "prior_mean")
_ESTIMATOR_NUMBERS = ("dim", "batch_size", "lam", "sigma", "bound")


def fit_to_dict(fit: GreyBoxFit) -> dict:
    """``fit`` as tensors, numbers and dicts only (``fit_from_dict`` rebuilds it exactly)."""
    if not isinstance(fit, GreyBoxFit):
        raise TypeError(f"fit must be a GreyBoxFit, got {type(fit).__name__}")
    est = fit.estimator
    return {
        "estimator": {**{k: getattr(est, k).detach().cpu().clone() for k in _ESTIMATOR_TENSORS},
                      **{k: getattr(est, k) for k in _ESTIMATOR_NUMBERS}},
        "noise_scale": fit.noise_scale.detach().cpu().clone(),
        "config": dict(vars(fit.config)),
        "prior": dict(vars(fit.prior)),
        "residual_rms": None if fit.residual_rms is None else fit.residual_rms.detach().cpu().clone(),
        "step_error": None if fit.step_error is None else fit.step_error.detach().cpu().clone(),
    }


def fit_from_dict(data: dict) -> GreyBoxFit:
    """The ``GreyBoxFit`` of ``fit_to_dict``'s output."""
    if not isinstance(data, dict) or "estimator" not in data:
        raise TypeError(f"data must be fit_to_dict's dict, got {type(data).__name__}")
    e = data["estimator"]
    est = ConfidenceEllipsoid(int(e["dim"]), int(e["batch_size"]), lam=float(e["lam"]), sigma=float(e["sigma"]),
                              bound=float(e["bound"]))
    for k in _ESTIMATOR_TENSORS:
        setattr(est, k, e[k].clone())
    return GreyBoxFit(estimator=est, noise_scale=data["noise_scale"].clone(), config=GreyBoxConfig(**data["config"]),
                      prior=GenericCar(**data["prior"]), residual_rms=data["residual_rms"],
                      step_error=data["step_error"])


# --------------------------------------------------------------------------------------------
# The exact car with its actuator lag (the oracle told the true car)
# --------------------------------------------------------------------------------------------
EXACT_CAR_FIELDS = ("wheelbase", "max_steering", "steering_gain", "max_acceleration", "max_speed",
                    "max_reverse_speed", "drag", "rolling_resistance", "actuation_lag")
"""``CarDynamics`` fields ``ExactCarSet`` reads (the order of ``envs.simulator.PARAM_NAMES``)."""


class ExactCarSet(nn.Module):
    """ParkingEnv's free motion per env row *with* its actuation lag, as a one-member model set.

    ``KinematicBicycleModel`` assumes the actuators sit at the command; a lagged car's
    actuators (acceleration in m/s^2, steering angle in rad, the simulator's own state) are
    carried here exactly as ``envs.dynamics.plan_substeps`` filters them, so a planner told the
    true car (``params``: ``{field: [B]}`` of ``EXACT_CAR_FIELDS``) predicts its free motion
    exactly. Ensemble convention (``num_members = 1``, candidate rows of env row
    ``r // (N / B)``): a shared state ``[N, 6]`` starts a rollout from the stored actuator state
    (``actuator [B, 2]``, advanced with ``advance``), a state ``[1, N, 6]`` continues it.
    """

    num_members = 1

    def __init__(self, params: dict[str, torch.Tensor], dt: float = 0.1, substeps: int = 5,
                 actuator: torch.Tensor | None = None):
        super().__init__()
        missing = [k for k in EXACT_CAR_FIELDS if k not in params]
        if missing:
            raise ValueError(f"params lacks {missing}")
        values = {k: torch.as_tensor(params[k], dtype=torch.float64).reshape(-1) for k in EXACT_CAR_FIELDS}
        b = values["wheelbase"].numel()
        if any(v.numel() != b for v in values.values()):
            raise ValueError("params must all have the same number of rows")
        if not (dt > 0) or isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"dt must be > 0 and substeps an int >= 1, got {dt!r}, {substeps!r}")
        self.dt, self.substeps, self.batch_size = float(dt), substeps, b
        self.params = values
        self.actuator = torch.zeros(b, 2, dtype=torch.float64) if actuator is None else actuator.to(torch.float64)
        if self.actuator.shape != (b, 2):
            raise ValueError(f"actuator must be [{b}, 2], got {tuple(self.actuator.shape)}")
        self._memory: torch.Tensor | None = None

    def _rows(self, n: int, what: torch.Tensor) -> torch.Tensor:
        if n % self.batch_size:
            raise ValueError(f"state has {n} rows, not a multiple of the batch {self.batch_size}")
        return what.repeat_interleave(n // self.batch_size, dim=0)

    def step(self, state: torch.Tensor, action: torch.Tensor, actuator: torch.Tensor, params: dict
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """One decision: ``state [N, 6]``, ``action [N, 2]``, ``actuator [N, 2]``, ``params {k: [N]}``."""
        obs = state.to(torch.float64)
        act = action.to(torch.float64).clamp(-1.0, 1.0)
        p = params
        h = self.dt / self.substeps
        accel_cmd = act[..., 0] * p["max_acceleration"]
        steer_cmd = torch.clamp(act[..., 1] * p["max_steering"] * p["steering_gain"], -p["max_steering"],
                                p["max_steering"])
        lag = p["actuation_lag"]
        lagged = lag > 0
        alpha = 1.0 - torch.exp(-h / torch.where(lagged, lag, torch.ones_like(lag)))
        accel, steer = actuator[..., 0], actuator[..., 1]
        x, y = obs[..., 0], obs[..., 1]
        heading = torch.atan2(obs[..., 5], obs[..., 4])
        speed = speed_from_observation(obs)
        for _ in range(self.substeps):
            accel = torch.where(lagged, accel + alpha * (accel_cmd - accel), accel_cmd)
            steer = torch.where(lagged, steer + alpha * (steer_cmd - steer), steer_cmd)
            speed = speed + h * (accel - p["drag"] * speed)
            speed = torch.sign(speed) * torch.clamp(speed.abs() - h * p["rolling_resistance"], min=0.0)
            speed = torch.clamp(speed, -p["max_reverse_speed"], p["max_speed"])
            tan_d = torch.tan(steer)
            beta = torch.atan(0.5 * tan_d)
            direction = heading + beta
            x = x + h * speed * torch.cos(direction)
            y = y + h * speed * torch.sin(direction)
            heading = heading + h * speed * torch.cos(beta) * tan_d / p["wheelbase"]
        out = torch.stack([x, y, speed * torch.cos(direction), speed * torch.sin(direction), torch.cos(heading),
                           torch.sin(heading)], -1)
        return out.to(state.dtype), torch.stack([accel, steer], -1)

    def advance(self, action: torch.Tensor) -> None:
        """Move the stored actuator state ``[B, 2]`` on by one decision of ``action [B, 2]``."""
        zero = torch.zeros(self.batch_size, 6, dtype=torch.float64)
        zero[:, 4] = 1.0
        _, self.actuator = self.step(zero, action, self.actuator, self.params)
        self._memory = None

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        n = state.shape[-2]
        fresh = state.dim() == 2 or self._memory is None or self._memory.shape[0] != n
        memory = self._rows(n, self.actuator) if fresh else self._memory
        params = {k: self._rows(n, v) for k, v in self.params.items()}
        out, self._memory = self.step(state.reshape(n, 6), action, memory, params)
        return out[None]

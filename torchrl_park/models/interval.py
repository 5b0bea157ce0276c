"""Interval arithmetic primitives: sound boxes ``[lo, hi]`` through the operations our models use.

The interval-hull planner (Leurent et al. 2019) needs, for a box of states and actions, a box
that surely contains every next state. Each function here maps input boxes to an output box
that contains ``f(x)`` for every ``x`` in the input box (interval bound propagation for the
networks, plain interval arithmetic for the bicycle's trig and products). Bounds are loose
(dependencies between variables are forgotten) but never wrong, up to float rounding.
All functions are elementwise/broadcasting, have no data-dependent Python branches (so they
run under ``torch.vmap``) and work on any leading batch shape.
"""

from __future__ import annotations

import math

import torch
from torch import nn

Interval = tuple[torch.Tensor, torch.Tensor]

TWO_PI = 2.0 * math.pi


def check_interval(lo: torch.Tensor, hi: torch.Tensor, name: str = "interval") -> None:
    """Raise ValueError when the bounds have different shapes or are reversed."""
    if torch._C._functorch.is_batchedtensor(lo):
        return  # inside torch.vmap (ensembles): the ensemble checked the unbatched inputs
    if lo.shape != hi.shape:
        raise ValueError(f"{name}: lower shape {tuple(lo.shape)} != upper shape {tuple(hi.shape)}")
    if bool((lo > hi).any()):
        raise ValueError(f"{name}: lower bound exceeds upper bound somewhere")


def add(a: Interval, b: Interval) -> Interval:
    return a[0] + b[0], a[1] + b[1]


def sub(a: Interval, b: Interval) -> Interval:
    return a[0] - b[1], a[1] - b[0]


def scale(a: Interval, c: torch.Tensor | float) -> Interval:
    """``c * a`` for a point ``c`` of any sign."""
    c = torch.as_tensor(c, dtype=a[0].dtype, device=a[0].device)
    p, q = a[0] * c, a[1] * c
    return torch.minimum(p, q), torch.maximum(p, q)


def mul(a: Interval, b: Interval) -> Interval:
    """Product of two intervals: min/max over the four corner products."""
    p1, p2, p3, p4 = a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]
    lo = torch.minimum(torch.minimum(p1, p2), torch.minimum(p3, p4))
    hi = torch.maximum(torch.maximum(p1, p2), torch.maximum(p3, p4))
    return lo, hi


def monotone(fn, a: Interval) -> Interval:
    """Apply a non-decreasing function to both ends (relu, tanh, atan, clamp, ...)."""
    return fn(a[0]), fn(a[1])


def cos(a: Interval) -> Interval:
    """Sound ``cos`` bound on any real interval (handles wrap-around and full turns)."""
    lo, hi = a
    c_lo, c_hi = torch.cos(lo), torch.cos(hi)
    out_lo = torch.minimum(c_lo, c_hi)
    out_hi = torch.maximum(c_lo, c_hi)
    # A maximum (2k*pi) or minimum ((2k+1)*pi) of cos inside [lo, hi] widens the bound to +-1.
    has_max = torch.ceil(lo / TWO_PI) <= torch.floor(hi / TWO_PI)
    has_min = torch.ceil((lo - math.pi) / TWO_PI) <= torch.floor((hi - math.pi) / TWO_PI)
    one = torch.ones_like(out_hi)
    out_hi = torch.where(has_max, one, out_hi)
    out_lo = torch.where(has_min, -one, out_lo)
    return out_lo, out_hi


def sin(a: Interval) -> Interval:
    """``sin(x) = cos(x - pi/2)``."""
    return cos((a[0] - 0.5 * math.pi, a[1] - 0.5 * math.pi))


def linear(a: Interval, weight: torch.Tensor, bias: torch.Tensor | None) -> Interval:
    """Interval bound propagation through ``x @ W.T + b`` (centre/radius form)."""
    centre = 0.5 * (a[0] + a[1])
    radius = 0.5 * (a[1] - a[0])
    out_centre = centre @ weight.transpose(-1, -2)
    if bias is not None:
        out_centre = out_centre + bias
    out_radius = radius @ weight.abs().transpose(-1, -2)
    return out_centre - out_radius, out_centre + out_radius


def linear_module(a: Interval, layer: nn.Linear) -> Interval:
    return linear(a, layer.weight, layer.bias)


def norm_of_box(x: Interval, y: Interval) -> Interval:
    """Range of ``sqrt(x^2 + y^2)`` over the box ``x in X, y in Y``."""
    # Closest point of the box to the origin: clamp 0 into each interval.
    near_x = torch.clamp(torch.zeros_like(x[0]), x[0], x[1])
    near_y = torch.clamp(torch.zeros_like(y[0]), y[0], y[1])
    far_x = torch.maximum(x[0].abs(), x[1].abs())
    far_y = torch.maximum(y[0].abs(), y[1].abs())
    return torch.sqrt(near_x**2 + near_y**2), torch.sqrt(far_x**2 + far_y**2)


def angle_of_box(c: Interval, s: Interval) -> Interval:
    """An interval (not wrapped to [-pi, pi]) of ``atan2(s, c)`` over the box ``c x s``.

    A box that misses the origin subtends an arc of less than pi whose ends are corner
    directions, so the extremes are the corners' angles measured from the box centre's angle.
    A box containing the origin gets the whole circle.
    """
    ref = torch.atan2(0.5 * (s[0] + s[1]), 0.5 * (c[0] + c[1]))
    corners = torch.stack(
        [torch.atan2(s[i], c[j]) for i in (0, 1) for j in (0, 1)], dim=0
    )
    rel = torch.remainder(corners - ref + math.pi, TWO_PI) - math.pi
    lo = ref + rel.min(dim=0).values
    hi = ref + rel.max(dim=0).values
    contains_origin = (c[0] <= 0) & (c[1] >= 0) & (s[0] <= 0) & (s[1] >= 0)
    lo = torch.where(contains_origin, ref - math.pi, lo)
    hi = torch.where(contains_origin, ref + math.pi, hi)
    return lo, hi


def bicycle_interval(obs: Interval, act: Interval, params: dict[str, torch.Tensor], dt: float,
                     substeps: int, velocity_along_heading: bool = False) -> Interval:
    """Sound next-state box of the kinematic bicycle (``modules.bicycle``'s arithmetic).

    ``params`` holds point values (scalars or broadcastable tensors) for ``wheelbase``,
    ``max_steering``, ``steering_gain``, ``max_acceleration``, ``max_speed``,
    ``max_reverse_speed``, ``drag`` and ``rolling_resistance``, all >= 0.
    """
    lo, hi = obs
    a_lo, a_hi = act[0].clamp(-1.0, 1.0), act[1].clamp(-1.0, 1.0)
    x = (lo[..., 0], hi[..., 0])
    y = (lo[..., 1], hi[..., 1])
    vx0 = (lo[..., 2], hi[..., 2])
    vy0 = (lo[..., 3], hi[..., 3])
    cos_h = (lo[..., 4], hi[..., 4])
    sin_h = (lo[..., 5], hi[..., 5])
    heading = angle_of_box(cos_h, sin_h)
    # Signed speed: +|v| when the velocity points forwards, -|v| when backwards.
    magnitude = norm_of_box(vx0, vy0)
    forward = add(mul(vx0, cos_h), mul(vy0, sin_h))
    speed_lo = torch.where(forward[0] >= 0, magnitude[0], -magnitude[1])
    speed_hi = torch.where(forward[1] < 0, -magnitude[0], magnitude[1])
    speed = (speed_lo, speed_hi)
    h = dt / substeps
    p = params
    accel = scale((a_lo[..., 0], a_hi[..., 0]), p["max_acceleration"])
    max_steer = p["max_steering"]
    steer = monotone(lambda v: torch.clamp(v * max_steer * p["steering_gain"], -max_steer, max_steer),
                     (a_lo[..., 1], a_hi[..., 1]))
    tan_delta = monotone(torch.tan, steer)
    beta = monotone(lambda v: torch.atan(0.5 * v), tan_delta)
    cos_beta = cos(beta)
    turn = scale(mul(cos_beta, tan_delta), h / p["wheelbase"])
    roll = h * p["rolling_resistance"]

    def rolling(v):  # pulls towards 0, never past it: non-decreasing in v
        return torch.sign(v) * torch.clamp(v.abs() - roll, min=0.0)

    def limit(v):
        return torch.clamp(v, -p["max_reverse_speed"], p["max_speed"])

    vx, vy = vx0, vy0
    for _ in range(substeps):
        speed = add(scale(speed, 1.0 - h * p["drag"]), scale(accel, h))
        speed = monotone(limit, monotone(rolling, speed))
        direction = add(heading, beta)
        vx = mul(speed, cos(direction))
        vy = mul(speed, sin(direction))
        x = add(x, scale(vx, h))
        y = add(y, scale(vy, h))
        heading = add(heading, mul(speed, turn))
    cos_next, sin_next = cos(heading), sin(heading)
    if velocity_along_heading:  # highway-env's convention (see world_models.bicycle_step)
        vx, vy = mul(speed, cos_next), mul(speed, sin_next)
    parts = (x, y, vx, vy, cos_next, sin_next)
    return (torch.stack([q[0] for q in parts], dim=-1), torch.stack([q[1] for q in parts], dim=-1))


BICYCLE_PARAMS = ("wheelbase", "max_steering", "steering_gain", "max_acceleration", "max_speed",
                  "max_reverse_speed", "drag", "rolling_resistance")


def kinematic_bicycle_interval(model, obs_lo: torch.Tensor, obs_hi: torch.Tensor,
                               act_lo: torch.Tensor, act_hi: torch.Tensor) -> Interval:
    """``forward_interval`` for ``modules.bicycle.KinematicBicycleModel`` (computed in float64)."""
    check_interval(obs_lo, obs_hi, "observation")
    check_interval(act_lo, act_hi, "action")
    dtype = obs_lo.dtype
    params = {name: getattr(model, name).to(torch.float64) for name in BICYCLE_PARAMS}
    lo, hi = bicycle_interval(
        (obs_lo.to(torch.float64), obs_hi.to(torch.float64)),
        (act_lo.to(torch.float64), act_hi.to(torch.float64)),
        params, model.dt, model.substeps,
    )
    return _outward(lo, hi, dtype)


def _outward(lo: torch.Tensor, hi: torch.Tensor, dtype: torch.dtype) -> Interval:
    """Cast to ``dtype`` rounding outwards, so the cast cannot shrink the box."""
    lo_c, hi_c = lo.to(dtype), hi.to(dtype)
    if dtype == lo.dtype:
        return lo_c, hi_c
    lo_c = torch.where(lo_c.to(lo.dtype) > lo, torch.nextafter(lo_c, torch.full_like(lo_c, -math.inf)), lo_c)
    hi_c = torch.where(hi_c.to(hi.dtype) < hi, torch.nextafter(hi_c, torch.full_like(hi_c, math.inf)), hi_c)
    return lo_c, hi_c

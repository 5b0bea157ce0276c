"""Batched oriented-box geometry in torch: corners, separating-axis overlap, inflation.

Boxes use the obstacle layout of the key contract: ``cx, cy, half_length, half_width, cos h,
sin h`` in the last dim. Everything broadcasts over leading dims so a planner can test
``[B, K, N, H]`` predicted footprints against ``[B, M]`` obstacles in one call, with no Python
loop over candidates, members or steps.
"""

from __future__ import annotations

import torch

from torchrl_park.envs.dynamics import CarDynamics


def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """Corners ``[..., 4, 2]`` of ``[..., 6]`` boxes, counter-clockwise from front-left (front-left,
    rear-left, rear-right, front-right): the order of ``torchrl_park.envs.geometry.box_corners``."""
    if boxes.shape[-1] != 6:
        raise ValueError(f"boxes must have last dim 6 (cx, cy, hl, hw, cos, sin), got {tuple(boxes.shape)}")
    cx, cy, hl, hw, c, s = boxes.unbind(-1)
    signs_l = boxes.new_tensor([1.0, -1.0, -1.0, 1.0])
    signs_w = boxes.new_tensor([1.0, 1.0, -1.0, -1.0])
    lx = hl[..., None] * signs_l
    wy = hw[..., None] * signs_w
    x = cx[..., None] + lx * c[..., None] - wy * s[..., None]
    y = cy[..., None] + lx * s[..., None] + wy * c[..., None]
    return torch.stack([x, y], dim=-1)


def ego_boxes(states: torch.Tensor, dynamics: CarDynamics | None = None,
              length: float | None = None, width: float | None = None) -> torch.Tensor:
    """Footprint boxes ``[..., 6]`` of the car at ``[..., 6]`` observations.

    The heading is re-normalised from ``cos h, sin h`` because a learned model need not keep
    them on the unit circle.
    """
    dynamics = dynamics or CarDynamics()
    length = dynamics.length if length is None else length
    width = dynamics.width if width is None else width
    c, s = states[..., 4], states[..., 5]
    norm = torch.sqrt(c * c + s * s).clamp_min(1e-6)
    # a tensor length / width (the compiled scores pass them so) is an input, not a constant
    hl = (0.5 * length).expand_as(c) if torch.is_tensor(length) else torch.full_like(c, 0.5 * length)
    hw = (0.5 * width).expand_as(c) if torch.is_tensor(width) else torch.full_like(c, 0.5 * width)
    return torch.stack([states[..., 0], states[..., 1], hl, hw, c / norm, s / norm], dim=-1)


def boxes_overlap(boxes: torch.Tensor, obstacles: torch.Tensor,
                  mask: torch.Tensor | None = None) -> torch.Tensor:
    """Whether each of ``boxes [..., 6]`` overlaps any real row of ``obstacles [..., M, 6]``.

    ``obstacles`` and ``mask [..., M]`` broadcast against ``boxes[..., None, :]``. A cheap
    test (ego bounding circle vs obstacle rectangle) first keeps only the nearby pairs (in a
    parking lot most pairs are far apart), and the exact separating-axis test runs on those. Touching counts as
    overlap (the safe side). Returns a bool tensor of the broadcast leading shape.
    """
    _check_boxes(boxes, obstacles)
    a = boxes.unsqueeze(-2)
    dx = obstacles[..., 0] - a[..., 0]
    dy = obstacles[..., 1] - a[..., 1]
    # Broad phase: the ego's bounding circle against the obstacle's own rectangle (tight for
    # long thin walls, where a circle around the wall would keep every pair).
    reach = torch.hypot(a[..., 2], a[..., 3])
    bc, bs = obstacles[..., 4], obstacles[..., 5]
    near = (dx * bc + dy * bs).abs_() <= obstacles[..., 2] + reach
    near &= (dy * bc - dx * bs).abs_() <= obstacles[..., 3] + reach
    if mask is not None:
        near = near & mask.to(torch.bool)
    if not bool(near.any()):
        return torch.zeros(near.shape[:-1], dtype=torch.bool, device=near.device)
    index = near.nonzero(as_tuple=True)
    full = (*near.shape, boxes.shape[-1])
    hit = torch.zeros_like(near)
    hit[index] = _separating_axis_overlap(a.expand(full)[index], obstacles.expand(full)[index])
    return hit.any(dim=-1)


def pairwise_overlap(boxes: torch.Tensor, obstacles: torch.Tensor,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """``[..., M]`` bool: does ``boxes[...]`` overlap ``obstacles[..., m]`` (masked rows: False)."""
    _check_boxes(boxes, obstacles)
    hit = _separating_axis_overlap(boxes.unsqueeze(-2), obstacles)
    if mask is not None:
        hit = hit & mask.to(torch.bool)
    return hit


def _check_boxes(boxes, obstacles):
    if boxes.shape[-1] != 6 or obstacles.shape[-1] != 6:
        raise ValueError(
            f"boxes and obstacles need last dim 6, got {tuple(boxes.shape)} and {tuple(obstacles.shape)}"
        )


def _separating_axis_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact rectangle overlap of broadcastable ``a, b [..., 6]`` on the four face normals.

    Written with the relative heading's |cos| and |sin| so no corners are built.
    """
    ax, ay, al, aw, ac, as_ = a.unbind(-1)
    bx, by, bl, bw, bc, bs = b.unbind(-1)
    tx = bx - ax
    ty = by - ay
    rel_c = (ac * bc + as_ * bs).abs()
    rel_s = (as_ * bc - ac * bs).abs()
    sep = (tx * ac + ty * as_).abs() > al + bl * rel_c + bw * rel_s
    sep = sep | ((-tx * as_ + ty * ac).abs() > aw + bl * rel_s + bw * rel_c)
    sep = sep | ((tx * bc + ty * bs).abs() > bl + al * rel_c + aw * rel_s)
    sep = sep | ((-tx * bs + ty * bc).abs() > bw + al * rel_s + aw * rel_c)
    return ~sep


def inflate_boxes(boxes: torch.Tensor, margin_length: torch.Tensor | float,
                  margin_width: torch.Tensor | float | None = None) -> torch.Tensor:
    """Boxes with half-length / half-width grown by the given (broadcastable) margins."""
    if margin_width is None:
        margin_width = margin_length
    out = boxes.clone()
    out[..., 2] = boxes[..., 2] + margin_length
    out[..., 3] = boxes[..., 3] + margin_width
    return out


def footprint_hull_of_state_box(lo: torch.Tensor, hi: torch.Tensor,
                                dynamics: CarDynamics | None = None,
                                length: float | None = None,
                                width: float | None = None) -> torch.Tensor:
    """One oriented box ``[..., 6]`` containing the footprint of every state in ``[lo, hi]``.

    Sound over-approximation used by the interval planner. The centre ranges over an
    axis-aligned rectangle (half sizes rx, ry) and the heading over the angles of the
    ``cos, sin`` sub-box (half spread ``d`` around the mid heading). Rotating the footprint
    by at most ``d`` moves any of its points by at most ``R*d`` (R = half diagonal), and the
    Minkowski sum with the rectangle adds ``rx|cos|+ry|sin|`` / ``rx|sin|+ry|cos|`` to the
    half extents. Every rotation also lies in the square of half side R, so the heading part
    is capped at R. If the ``cos, sin`` box contains the origin the heading is unknown.
    """
    dynamics = dynamics or CarDynamics()
    length = dynamics.length if length is None else length
    width = dynamics.width if width is None else width
    half_l, half_w = 0.5 * length, 0.5 * width
    radius = (half_l * half_l + half_w * half_w) ** 0.5
    mid = 0.5 * (lo + hi)
    rx = 0.5 * (hi[..., 0] - lo[..., 0])
    ry = 0.5 * (hi[..., 1] - lo[..., 1])
    c_lo, c_hi, s_lo, s_hi = lo[..., 4], hi[..., 4], lo[..., 5], hi[..., 5]
    mc, ms = mid[..., 4], mid[..., 5]
    norm = torch.sqrt(mc * mc + ms * ms)
    contains_origin = (c_lo <= 0) & (c_hi >= 0) & (s_lo <= 0) & (s_hi >= 0)
    safe_norm = norm.clamp_min(1e-9)
    uc = torch.where(norm > 1e-9, mc / safe_norm, torch.ones_like(mc))
    us = torch.where(norm > 1e-9, ms / safe_norm, torch.zeros_like(ms))
    # Angle of each corner of the (cos, sin) box relative to the mid heading.
    corner_c = torch.stack([c_lo, c_lo, c_hi, c_hi], dim=-1)
    corner_s = torch.stack([s_lo, s_hi, s_lo, s_hi], dim=-1)
    rel = torch.atan2(corner_s * uc[..., None] - corner_c * us[..., None],
                      corner_c * uc[..., None] + corner_s * us[..., None])
    spread = rel.abs().amax(dim=-1)
    spread = torch.where(contains_origin, torch.full_like(spread, torch.pi), spread)
    hl = torch.minimum(half_l + radius * spread, torch.full_like(spread, radius))
    hw = torch.minimum(half_w + radius * spread, torch.full_like(spread, radius))
    hl = hl + rx * uc.abs() + ry * us.abs()
    hw = hw + rx * us.abs() + ry * uc.abs()
    return torch.stack([mid[..., 0], mid[..., 1], hl, hw, uc, us], dim=-1)

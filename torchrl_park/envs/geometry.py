"""Oriented-box geometry in NumPy for the simulator (success test, obstacle rows).

A box is ``(cx, cy, half_length, half_width, cos h, sin h)``: the layout of the ``obstacles``
and ``goal_slot`` keys. The planners have a batched torch counterpart in
``torchrl_park.planning.geometry``.
"""

from __future__ import annotations

import numpy as np


def make_box(cx: float, cy: float, length: float, width: float, heading: float) -> np.ndarray:
    """A box row from a centre, full length/width and heading (rad)."""
    return np.array([cx, cy, 0.5 * length, 0.5 * width, np.cos(heading), np.sin(heading)])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``[..., 4, 2]`` (counter-clockwise) of boxes ``[..., 6]``."""
    cx, cy, hl, hw, c, s = (boxes[..., i] for i in range(6))
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    lx = local[:, 0] * hl[..., None]
    ly = local[:, 1] * hw[..., None]
    x = cx[..., None] + lx * c[..., None] - ly * s[..., None]
    y = cy[..., None] + lx * s[..., None] + ly * c[..., None]
    return np.stack([x, y], axis=-1)


def points_in_box(points: np.ndarray, box: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
    """Whether points ``[..., P, 2]`` lie inside boxes ``[..., 6]`` (broadcast over ``...``)."""
    dx = points[..., 0] - box[..., None, 0]
    dy = points[..., 1] - box[..., None, 1]
    c, s = box[..., None, 4], box[..., None, 5]
    along = dx * c + dy * s
    across = -dx * s + dy * c
    return (np.abs(along) <= box[..., None, 2] + tolerance) & (np.abs(across) <= box[..., None, 3] + tolerance)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angle wrapped to (-pi, pi]."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def boxes_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Separating-axis test between boxes ``a`` and ``b`` (``[..., 6]``, broadcast).

    Boxes closer than ``margin`` count as overlapping.
    """
    a, b = np.broadcast_arrays(a, b)
    ca, cb = box_corners(a), box_corners(b)  # [..., 4, 2]
    axes = np.stack([a[..., 4:6], np.stack([-a[..., 5], a[..., 4]], -1),
                     b[..., 4:6], np.stack([-b[..., 5], b[..., 4]], -1)], axis=-2)  # [..., 4, 2]
    pa = np.einsum("...kd,...ad->...ak", ca, axes)  # [..., axes, corners]
    pb = np.einsum("...kd,...ad->...ak", cb, axes)
    separated = (pa.max(-1) + margin < pb.min(-1)) | (pb.max(-1) + margin < pa.min(-1))
    return ~separated.any(-1)


def point_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance (m) from points ``[..., P, 2]`` to boxes ``[..., 6]``; 0 inside (broadcast over ``...``)."""
    dx = points[..., 0] - boxes[..., None, 0]
    dy = points[..., 1] - boxes[..., None, 1]
    c, s = boxes[..., None, 4], boxes[..., None, 5]
    along = np.maximum(np.abs(dx * c + dy * s) - boxes[..., None, 2], 0.0)
    across = np.maximum(np.abs(-dx * s + dy * c) - boxes[..., None, 3], 0.0)
    return np.hypot(along, across)


def box_clearance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Gap (m) between boxes ``a`` and ``b`` (``[..., 6]``, broadcast); 0 where they overlap.

    Two disjoint convex polygons are nearest at a corner of one of them, so the gap is the
    least distance of either box's corners to the other box.
    """
    a, b = np.broadcast_arrays(a, b)
    gap = np.minimum(point_box_distance(box_corners(a), b).min(-1),
                     point_box_distance(box_corners(b), a).min(-1))
    return np.where(boxes_overlap(a, b), 0.0, gap)

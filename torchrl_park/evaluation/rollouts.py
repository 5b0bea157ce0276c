"""Cut rollout TensorDicts into episodes and turn them into plain NumPy dicts.

Shared by the Rerun logger and the figures, so both agree on where an episode starts and ends:
a TorchRL rollout is ``[T]`` or ``[B, T]`` (time is the last batch dim) and, with auto-reset
(``break_when_any_done=False``), one row can hold several episodes back to back.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_park import contract
from torchrl_park.envs.geometry import box_corners

EPISODE_MODES = ("all", "first")


def to_numpy(value) -> np.ndarray:
    """A tensor (or array-like) as a float/bool NumPy array on the CPU, detached."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _next_done(rollout: TensorDictBase) -> np.ndarray | None:
    for key in (("next", "done"), ("next", "terminated"), ("next", "truncated")):
        if key in rollout.keys(include_nested=True):
            return to_numpy(rollout.get(key)).reshape(rollout.batch_size).astype(bool)
    return None


def split_rollout(rollout: TensorDictBase, episodes: str = "all") -> list[TensorDictBase]:
    """Episodes of a rollout as a list of ``[T_i]`` TensorDicts, row by row, in time order.

    ``episodes="all"`` cuts every row after each ``("next", "done")``; a trailing segment that
    never finished (``max_steps`` reached) is kept as its own episode. ``"first"`` keeps only
    the part of each row up to its first done, which is right for ``break_when_all_done=True``
    rollouts, where TorchRL pads a finished row by repeating its last step.
    """
    if not isinstance(rollout, TensorDictBase):
        raise TypeError(f"rollout must be a TensorDict, got {type(rollout).__name__}")
    if episodes not in EPISODE_MODES:
        raise ValueError(f"episodes must be one of {EPISODE_MODES}, got {episodes!r}")
    if rollout.batch_dims not in (1, 2):
        raise ValueError(
            f"rollout must have batch dims [T] or [B, T] (time last), got {tuple(rollout.batch_size)}"
        )
    if contract.OBSERVATION not in rollout.keys():
        raise ValueError(f"rollout has no {contract.OBSERVATION!r} key; keys: {sorted(map(str, rollout.keys()))}")
    rows = [rollout] if rollout.batch_dims == 1 else list(rollout.unbind(0))
    out = []
    for row in rows:
        done = _next_done(row)
        length = row.batch_size[0]
        ends = [] if done is None else (np.flatnonzero(done) + 1).tolist()
        if not ends or ends[-1] != length:
            ends.append(length)
        if episodes == "first":
            ends = ends[:1]
        start = 0
        for end in ends:
            if end > start:
                out.append(row[start:end])
            start = end
    return out


def episode_from_rollout(episode: TensorDictBase) -> dict:
    """One ``[T]`` episode TensorDict as the plain dict that :mod:`figures` draws.

    Keys: ``xy`` [T+1, 6] states (every reached state, the final ``("next", "observation")``
    included), ``obstacles`` [M, 6] real rows only, ``goal_slot`` [6] or None, ``success`` bool
    (last ``("next", "is_success")``; False when absent), ``crashed`` bool.
    """
    if episode.batch_dims != 1 or episode.batch_size[0] < 1:
        raise ValueError(f"episode must be a non-empty [T] TensorDict, got {tuple(episode.batch_size)}")
    keys = episode.keys(include_nested=True)
    states = to_numpy(episode.get(contract.OBSERVATION))
    if ("next", contract.OBSERVATION) in keys:
        states = np.concatenate([states, to_numpy(episode.get(("next", contract.OBSERVATION)))[-1:]], 0)
    obstacles = np.zeros((0, contract.BOX_DIM))
    if contract.OBSTACLES in keys:
        obstacles = to_numpy(episode.get(contract.OBSTACLES)[0])
        if contract.OBSTACLES_MASK in keys:
            obstacles = obstacles[to_numpy(episode.get(contract.OBSTACLES_MASK)[0]).astype(bool)]
    goal_slot = to_numpy(episode.get(contract.GOAL_SLOT)[0]) if contract.GOAL_SLOT in keys else None

    def last_flag(name):
        key = ("next", name)
        return bool(to_numpy(episode.get(key)[-1]).any()) if key in keys else False

    return {
        "xy": states,
        "obstacles": obstacles,
        "goal_slot": goal_slot,
        "success": last_flag(contract.IS_SUCCESS),
        "crashed": last_flag(contract.CRASHED),
    }


def episodes_from_rollout(rollout: TensorDictBase, episodes: str = "all") -> list[dict]:
    """Every episode of a ``[T]`` or ``[B, T]`` rollout as a figure-ready dict (see above)."""
    return [episode_from_rollout(ep) for ep in split_rollout(rollout, episodes)]


def box_polygons(boxes: np.ndarray) -> np.ndarray:
    """Closed outlines ``[N, 5, 2]`` of oriented boxes ``[N, 6]`` (cx, cy, half_l, half_w, cos, sin).

    Rerun's ``Boxes2D`` and matplotlib's ``Rectangle`` both need extra work for rotation; a
    five-point closed polygon draws the same in both.
    """
    corners = box_corners(np.asarray(boxes, dtype=np.float64).reshape(-1, contract.BOX_DIM))
    return np.concatenate([corners, corners[:, :1]], axis=1)


def pose_boxes(states: np.ndarray, length: float, width: float) -> np.ndarray:
    """Oriented boxes ``[N, 6]`` of a car footprint at states ``[N, >=6]`` (x, y, vx, vy, cos, sin).

    The heading is renormalised, so a learned model's slightly off-unit (cos, sin) still draws a
    rectangle of the right size.
    """
    states = np.asarray(states, dtype=np.float64).reshape(-1, states.shape[-1])
    heading = np.arctan2(states[:, 5], states[:, 4])
    n = states.shape[0]
    return np.stack([states[:, 0], states[:, 1], np.full(n, length / 2), np.full(n, width / 2),
                     np.cos(heading), np.sin(heading)], -1)

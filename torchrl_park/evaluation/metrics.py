"""Per-episode metrics of evaluation rollouts, their aggregation, and table writers.

A rollout follows the key contract: time is the last batch dim (``[T]`` or ``[B, T]``), the
reached state of step ``t`` is ``("next", ...)``. Only the first episode of each row is scored
(TorchRL pads a finished row of a ``break_when_all_done`` rollout by repeating its last step);
pass ``episodes="all"`` to score auto-reset rows episode by episode.

Positions come from ``achieved_goal`` when present (the true state: an observation-noise
transform perturbs ``observation`` only), else from ``observation``.

Units: time in seconds, positions in metres, headings in degrees. Smoothness is measured on
the *commanded* actions, in normalised action units (full scale = 1): ``steering_change`` is
the mean ``|steer_t - steer_{t-1}|`` per decision, ``jerk`` the mean
``|accel_t - accel_{t-1}| / dt`` per second (multiply by the env's maximum acceleration for
m/s^3). Both envs' commands are normalised the same way, so the numbers compare across methods.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tensordict import TensorDictBase

from torchrl_park import contract as K
from torchrl_park.envs.geometry import box_clearance
from torchrl_park.evaluation.rollouts import EPISODE_MODES, pose_boxes, split_rollout, to_numpy
from torchrl_park.io import atomic_open

IS_SUCCESS_STRICT = K.IS_SUCCESS_STRICT
"""Written by HighwayParkingEnv next to highway-env's loose ``is_success``."""
PLANNING_MS = K.PLANNING_MS
"""Wall time of one planning call (ms), written by the planners."""

_Z_95 = 1.959963984540054  # two-sided 95% normal quantile
NEAR_MISS_CLEARANCE = 0.05
"""Metres. Fixed before any run measured it: half the least slack between a bay and its
parked neighbours (``scenarios``), so a car inside its slot clears a neighbour by more. A
car snug against the wall behind a bay or the kerb beside a gap counts too: it is that close."""
CLEARANCE_FRACTIONS = (0.0, 0.25, 0.5, 0.75)
"""Where between two decisions the clearance is checked: at 3 m/s the car moves 0.3 m per
0.1 s decision, and a corner can cut closer between two checked poses than at either."""


def wilson_interval(successes: int, trials: int, z: float = _Z_95) -> tuple[float, float]:
    """Wilson score interval for a success rate; stays inside [0, 1] and is not degenerate at
    0/n or n/n, unlike the normal approximation, which matters with a few dozen episodes."""
    if trials <= 0:
        raise ValueError(f"trials must be > 0, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # The bounds are exactly 0 at 0/n and 1 at n/n; rounding would otherwise leave 1e-17 residues
    # (a negative error bar that matplotlib rejects).
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high



@dataclass(frozen=True)
class EpisodeMetrics:
    """What one evaluation episode achieved. NaN where a quantity does not apply."""

    success: bool
    """The env's ``is_success`` at the last step (strict on ParkingEnv, loose on highway-env)."""
    success_strict: bool
    """``is_success_strict`` at the last step when the env writes it (highway-env), else ``success``
    (ParkingEnv's ``is_success`` already is the strict test)."""
    collision: bool
    """``crashed`` at any step."""
    timeout: bool
    """Neither success nor collision: the env truncated or the evaluation ran out of steps."""
    near_miss: bool
    """``least_clearance`` below ``NEAR_MISS_CLEARANCE`` (contacts included): a safety signal at
    least as frequent as contacts, which are one or two in a hundred (at 5 cm it fired in 9 of
    420 evaluation episodes of the default's severe cells, 5 of them contacts: docs/RESULTS.md, 0.24)."""
    least_clearance: float
    """Smallest gap (m) between the true footprint and a real obstacle (walls, kerbs and parked
    cars included) over the episode: at each decision and at ``CLEARANCE_FRACTIONS`` of the way
    to the next one (linear in position and heading; 0 on contact). NaN without the
    ``obstacles`` keys, a real obstacle, or a car size."""
    steps: int
    """Decisions taken."""
    time_to_park: float
    """Seconds to the first successful step; NaN when the episode did not succeed."""
    final_position_error: float
    """Distance (m) from the last position to ``desired_goal``; NaN without a goal key."""
    final_heading_error: float
    """|heading - goal heading| at the last step (degrees, in [0, 180]); NaN without a goal."""
    path_length: float
    """Distance driven (m): sum of the step-to-step displacements."""
    steering_change: float
    """Mean |delta steering command| per decision (normalised units); NaN with < 2 steps."""
    jerk: float
    """Mean |delta acceleration command| / dt (normalised units per second); NaN with < 2 steps."""
    episode_return: float
    """Sum of rewards; NaN without ``("next", "reward")``."""
    planning_ms: float
    """Mean planning time per decision (ms) when the rollout has ``planning_ms``, else NaN.
    In a batched evaluation it is the time of the call that planned the whole batch."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


METRIC_FIELDS = tuple(f.name for f in dataclasses.fields(EpisodeMetrics))
TIMING_FIELDS = ("planning_ms",)
"""Fields that depend on the machine's speed, not on the seeds (excluded from equality checks)."""


def _flag(episode: TensorDictBase, name: str) -> np.ndarray | None:
    key = ("next", name)
    if key not in episode.keys(include_nested=True):
        return None
    return to_numpy(episode.get(key)).reshape(episode.batch_size[0], -1).any(-1)


def _heading(states: np.ndarray) -> np.ndarray:
    return np.arctan2(states[..., 5], states[..., 4])


def _least_clearance(episode: TensorDictBase, states: np.ndarray, car_size) -> float:
    """``EpisodeMetrics.least_clearance`` of one episode; ``states [T + 1, 6]``."""
    keys = episode.keys(include_nested=True)
    if car_size is None or K.OBSTACLES not in keys or K.OBSTACLES_MASK not in keys:
        return math.nan
    obstacles = to_numpy(episode.get(K.OBSTACLES)).astype(np.float64)  # [T, M, 6]
    real = to_numpy(episode.get(K.OBSTACLES_MASK)).astype(bool)  # [T, M]
    if not real.any():
        return math.nan
    fractions = np.asarray(CLEARANCE_FRACTIONS)[:, None]
    poses = states[:-1, None] + fractions * (states[1:] - states[:-1])[:, None]  # [T, F, 6]
    poses = np.concatenate([poses, np.repeat(states[-1:, None], len(fractions), 1)], 0)
    obstacles = np.concatenate([obstacles, obstacles[-1:]], 0)  # the last pose sees the last lot
    real = np.concatenate([real, real[-1:]], 0)
    boxes = pose_boxes(poses.reshape(-1, poses.shape[-1]), *car_size).reshape(*poses.shape[:2], -1)
    gaps = box_clearance(boxes[:, :, None], obstacles[:, None])  # [T + 1, F, M]
    return float(np.where(real[:, None], gaps, np.inf).min())


def _mean_abs_diff(values: np.ndarray) -> float:
    return float(np.abs(np.diff(values)).mean()) if values.shape[0] >= 2 else math.nan


def _single_episode(episode: TensorDictBase, dt: float, car_size) -> EpisodeMetrics:
    keys = episode.keys(include_nested=True)
    steps = int(episode.batch_size[0])
    state_key = K.ACHIEVED_GOAL if K.ACHIEVED_GOAL in keys else K.OBSERVATION
    states = to_numpy(episode.get(state_key)).astype(np.float64)
    if ("next", state_key) in keys:
        states = np.concatenate([states[:1], to_numpy(episode.get(("next", state_key)))], 0)
    path_length = float(np.linalg.norm(np.diff(states[:, :2], axis=0), axis=-1).sum())

    success_steps = _flag(episode, K.IS_SUCCESS)
    success = bool(success_steps[-1]) if success_steps is not None else False
    strict_steps = _flag(episode, IS_SUCCESS_STRICT)
    success_strict = bool(strict_steps[-1]) if strict_steps is not None else success
    crashed = _flag(episode, K.CRASHED)
    collision = bool(crashed.any()) if crashed is not None else False
    time_to_park = math.nan
    if success_steps is not None and success_steps.any():
        time_to_park = (int(np.flatnonzero(success_steps)[0]) + 1) * dt

    position_error = heading_error = math.nan
    if K.DESIRED_GOAL in keys:
        goal = to_numpy(episode.get(K.DESIRED_GOAL)[-1]).astype(np.float64)
        final = states[-1]
        position_error = float(np.linalg.norm(final[:2] - goal[:2]))
        delta = _heading(final) - _heading(goal)
        heading_error = float(abs(math.degrees(math.atan2(math.sin(delta), math.cos(delta)))))

    steering_change = jerk = math.nan
    if K.ACTION in keys:
        actions = to_numpy(episode.get(K.ACTION)).astype(np.float64).reshape(steps, -1)
        jerk = _mean_abs_diff(actions[:, 0]) / dt
        steering_change = _mean_abs_diff(actions[:, 1])

    episode_return = math.nan
    if ("next", "reward") in keys:
        episode_return = float(to_numpy(episode.get(("next", "reward"))).astype(np.float64).sum())
    planning_ms = math.nan
    if PLANNING_MS in keys:
        planning_ms = float(to_numpy(episode.get(PLANNING_MS)).astype(np.float64).mean())

    least_clearance = 0.0 if collision else _least_clearance(episode, states, car_size)
    return EpisodeMetrics(
        success=success, success_strict=success_strict, collision=collision,
        timeout=not success and not collision,
        near_miss=collision or bool(least_clearance < NEAR_MISS_CLEARANCE),
        least_clearance=least_clearance, steps=steps, time_to_park=time_to_park,
        final_position_error=position_error, final_heading_error=heading_error,
        path_length=path_length, steering_change=steering_change, jerk=jerk,
        episode_return=episode_return, planning_ms=planning_ms)


def episode_metrics(rollout_td: TensorDictBase, dt: float, episodes: str = "first",
                    car_size: tuple[float, float] | None = None) -> list[EpisodeMetrics]:
    """Metrics of every episode in a ``[T]`` or ``[B, T]`` rollout, row by row.

    ``dt`` is the decision period in seconds (0.1 on ParkingEnv, 0.2 on highway-env).
    ``episodes="first"`` (default) scores only each row's first episode, ignoring the padding
    after its done; ``"all"`` scores every episode of auto-reset rows. ``car_size``: the ego
    footprint's (length, width) in metres (``EnvSpec.car_size``), for ``least_clearance``;
    None leaves it NaN.
    """
    if not isinstance(rollout_td, TensorDictBase):
        raise TypeError(f"rollout_td must be a TensorDict, got {type(rollout_td).__name__}")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number of seconds > 0, got {dt!r}")
    if episodes not in EPISODE_MODES:
        raise ValueError(f"episodes must be one of {EPISODE_MODES}, got {episodes!r}")
    if car_size is not None:
        if (isinstance(car_size, (str, bytes)) or not isinstance(car_size, Sequence) or len(car_size) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                           and math.isfinite(v) and v > 0 for v in car_size)):
            raise ValueError(f"car_size must be None or (length, width) in metres > 0, got {car_size!r}")
        car_size = (float(car_size[0]), float(car_size[1]))
    return [_single_episode(ep, float(dt), car_size) for ep in split_rollout(rollout_td, episodes)]


# ---- aggregation ---------------------------------------------------------------------------
RATE_FIELDS = {"success": "success", "strict_success": "success_strict",
               "collision": "collision", "timeout": "timeout", "near_miss": "near_miss"}
"""Summary name -> EpisodeMetrics bool field; each gets a rate and a 95% Wilson interval."""
SPREAD_FIELDS = ("time_to_park", "final_position_error", "final_heading_error", "path_length",
                 "least_clearance")
"""Reported as median and inter-quartile range (skewed, with outliers)."""
MEAN_FIELDS = ("steering_change", "jerk", "episode_return", "planning_ms")
"""Reported as means."""


def _finite(values: Sequence[float]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    return array[np.isfinite(array)]


def summarize(metrics: Sequence[EpisodeMetrics]) -> dict:
    """Rates with 95% Wilson intervals, medians + IQR of times/errors, means of smoothness.

    Keys: ``episodes``; for each of ``success, strict_success, collision, timeout, near_miss``:
    ``<name>_count``, ``<name>_rate``, ``<name>_ci_low``, ``<name>_ci_high``;
    for each spread field ``<f>_median``, ``<f>_q25``, ``<f>_q75`` (NaN-free values only;
    ``time_to_park`` over the successful episodes); ``<f>_mean`` for the mean fields. A value
    with no finite sample is NaN.
    """
    if isinstance(metrics, EpisodeMetrics) or not isinstance(metrics, Sequence) or not metrics:
        raise ValueError("metrics must be a non-empty list of EpisodeMetrics")
    for i, m in enumerate(metrics):
        if not isinstance(m, EpisodeMetrics):
            raise TypeError(f"metrics[{i}] must be an EpisodeMetrics, got {type(m).__name__}")
    n = len(metrics)
    out: dict = {"episodes": n}
    for name, field in RATE_FIELDS.items():
        count = sum(bool(getattr(m, field)) for m in metrics)
        low, high = wilson_interval(count, n)
        out.update({f"{name}_count": count, f"{name}_rate": count / n,
                    f"{name}_ci_low": low, f"{name}_ci_high": high})
    for field in SPREAD_FIELDS:
        values = _finite([getattr(m, field) for m in metrics])
        if values.size:
            q25, median, q75 = np.percentile(values, [25, 50, 75]).tolist()
        else:
            q25 = median = q75 = math.nan
        out.update({f"{field}_median": median, f"{field}_q25": q25, f"{field}_q75": q75})
    for field in MEAN_FIELDS:
        values = _finite([getattr(m, field) for m in metrics])
        out[f"{field}_mean"] = float(values.mean()) if values.size else math.nan
    return out


def _rate(row: Mapping, name: str) -> str:
    return (f"{100 * row[f'{name}_rate']:.0f}% [{100 * row[f'{name}_ci_low']:.0f}, "
            f"{100 * row[f'{name}_ci_high']:.0f}]")


def _spread(row: Mapping, name: str, digits: int = 1) -> str:
    median = row[f"{name}_median"]
    if median != median:  # NaN
        return "–"
    return f"{median:.{digits}f} [{row[f'{name}_q25']:.{digits}f}, {row[f'{name}_q75']:.{digits}f}]"


def summary_cells(summary: Mapping) -> dict:
    """The human-readable cells of a ``summarize`` dict: rates with CIs, medians [IQR], means."""
    def mean(name, digits=2):
        value = summary[f"{name}_mean"]
        return "–" if value != value else f"{value:.{digits}f}"

    return {
        "success": _rate(summary, "success"), "strict": _rate(summary, "strict_success"),
        "collision": _rate(summary, "collision"), "timeout": _rate(summary, "timeout"),
        "near miss": _rate(summary, "near_miss"),
        "least clearance (m)": _spread(summary, "least_clearance", 2),
        "time to park (s)": _spread(summary, "time_to_park"),
        "pos err (m)": _spread(summary, "final_position_error", 2),
        "heading err (deg)": _spread(summary, "final_heading_error", 1),
        "path (m)": _spread(summary, "path_length", 1),
        "d steer / step": mean("steering_change", 3), "jerk (1/s)": mean("jerk", 2),
        "planning ms": mean("planning_ms", 1),
    }


# ---- writers -------------------------------------------------------------------------------
def _format(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if math.isnan(value):
            return "–"
        if value == 0 or 1e-3 <= abs(value) < 1e5:
            return f"{value:.3g}" if abs(value) < 100 else f"{value:.0f}"
        return f"{value:.2e}"
    return str(value).replace("|", "\\|")


def to_markdown(rows: Sequence[Mapping], columns: Sequence | None = None) -> str:
    """A GitHub markdown table. ``columns`` lists keys, or ``(key, header)`` pairs; None = all
    keys of the first row. Floats get 3 significant digits, NaN shows as an en dash."""
    if isinstance(rows, Mapping) or not isinstance(rows, Sequence):
        raise TypeError(f"rows must be a list of dicts, got {type(rows).__name__}")
    if not rows:
        raise ValueError("rows is empty: nothing to tabulate")
    if columns is None:
        columns = list(rows[0])
    pairs = [(c, c) if isinstance(c, str) else tuple(c) for c in columns]
    for key, _ in pairs:
        missing = [i for i, row in enumerate(rows) if key not in row]
        if missing:
            raise ValueError(f"column {key!r} is missing from rows {missing[:5]}; "
                             f"keys of row {missing[0]}: {sorted(rows[missing[0]])}")
    lines = ["| " + " | ".join(header for _, header in pairs) + " |",
             "|" + "|".join(" --- " for _ in pairs) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(_format(row[key]) for key, _ in pairs) + " |")
    return "\n".join(lines) + "\n"


def write_text_atomic(text: str, path: str | os.PathLike) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder + ``os.replace``."""
    path = Path(path)
    with atomic_open(path, "w", encoding="utf-8", newline="") as handle:
        handle.write(text)
    return path


def write_csv(rows: Sequence[Mapping], path: str | os.PathLike) -> Path:
    """Rows as CSV (columns: every key, in order of first appearance), written atomically.
    Missing values are left empty; NaN is written as ``nan`` (``float()`` reads it back)."""
    if isinstance(rows, Mapping) or not isinstance(rows, Sequence):
        raise TypeError(f"rows must be a list of dicts, got {type(rows).__name__}")
    if not rows:
        raise ValueError("rows is empty: nothing to write")
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), restval="", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(dict(row))
    return write_text_atomic(buffer.getvalue(), path)

"""Matplotlib figures for the reports: loss curves, top-down trajectories, success vs mismatch.

Figures are drawn on a bare ``matplotlib.figure.Figure`` (Agg canvas, no pyplot, no display,
no global state) and written atomically: saved to a temporary file in the target folder, then
moved over the target with ``os.replace``, so a reader never sees half a PNG.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from torchrl_park.evaluation.metrics import wilson_interval
from torchrl_park.evaluation.rollouts import box_polygons, pose_boxes
from torchrl_park.io import atomic_open

CAR_LENGTH, CAR_WIDTH = 4.7, 1.9  # CarDynamics' default footprint (m)


def _save_atomically(fig: Figure, path: str | os.PathLike, dpi: int) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"path must end in '.png', got {str(path)!r}")
    FigureCanvasAgg(fig)
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=dpi, bbox_inches="tight")
    return path


def _finite_series(name: str, values) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-d sequence of numbers, got shape {list(array.shape)}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf at positions {np.flatnonzero(~np.isfinite(array)).tolist()[:5]}")
    return array


# ---- loss curves -----------------------------------------------------------------------------
def plot_loss_curves(histories: Mapping[str, Mapping[str, Sequence[float]]], path, *,
                     title: str = "World-model fitting", dpi: int = 120) -> Path:
    """One line per model and split: ``histories = {name: {"train": [...], "val": [...]}}``.

    ``val`` may be absent or empty; when given it must have one value per ``train`` epoch. The
    y axis is logarithmic when every value is positive (MSE losses span decades).
    """
    if not isinstance(histories, Mapping) or not histories:
        raise ValueError("histories must be a non-empty dict {model name: {'train': [...], 'val': [...]}}")
    series = {}
    for name, history in histories.items():
        if not isinstance(history, Mapping):
            raise TypeError(f"histories[{name!r}] must be a dict with keys 'train' and optionally 'val', "
                            f"got {type(history).__name__}")
        unknown = set(history) - {"train", "val"}
        if unknown:
            raise ValueError(f"histories[{name!r}] has unknown keys {sorted(unknown)}; allowed: ['train', 'val']")
        if "train" not in history:
            raise ValueError(f"histories[{name!r}] has no 'train' list")
        train = _finite_series(f"histories[{name!r}]['train']", history["train"])
        if train.size == 0:
            raise ValueError(f"histories[{name!r}]['train'] is empty")
        val = _finite_series(f"histories[{name!r}]['val']", history.get("val", []))
        if val.size and val.size != train.size:
            raise ValueError(f"histories[{name!r}]: 'val' has {val.size} values but 'train' has {train.size}; "
                             "give one validation loss per epoch (or none)")
        series[str(name)] = (train, val)

    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot()
    colours = _colours(len(series))
    positive = True
    for (name, (train, val)), colour in zip(series.items(), colours, strict=True):
        epochs = np.arange(1, train.size + 1)
        ax.plot(epochs, train, color=colour, label=f"{name} train")
        if val.size:
            ax.plot(epochs, val, color=colour, linestyle="--", label=f"{name} val")
        positive &= bool((train > 0).all() and (val > 0).all())
    if positive:
        ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    return _save_atomically(fig, path, dpi)


# ---- trajectories ----------------------------------------------------------------------------
def _check_episode(where: str, episode) -> dict:
    if not isinstance(episode, Mapping):
        raise TypeError(f"{where} must be a dict with keys 'xy', 'obstacles', 'goal_slot', 'success', "
                        f"got {type(episode).__name__}")
    if "xy" not in episode:
        raise ValueError(f"{where} has no 'xy' path (array [T, 2] or states [T, 6])")
    xy = np.asarray(episode["xy"], dtype=np.float64)
    if xy.ndim != 2 or xy.shape[0] < 1 or xy.shape[1] not in (2, 6):
        raise ValueError(f"{where}['xy'] must have shape [T >= 1, 2] or [T, 6], got {list(xy.shape)}")
    obstacles = np.asarray(episode.get("obstacles", np.zeros((0, 6))), dtype=np.float64)
    if obstacles.size and (obstacles.ndim != 2 or obstacles.shape[1] != 6):
        raise ValueError(f"{where}['obstacles'] must have shape [M, 6], got {list(obstacles.shape)}")
    mask = episode.get("obstacles_mask")
    if mask is not None and obstacles.size:
        mask = np.asarray(mask, dtype=bool).reshape(-1)
        if mask.shape[0] != obstacles.shape[0]:
            raise ValueError(f"{where}['obstacles_mask'] has {mask.shape[0]} rows, obstacles has {obstacles.shape[0]}")
        obstacles = obstacles[mask]
    goal = episode.get("goal_slot")
    if goal is not None:
        goal = np.asarray(goal, dtype=np.float64).reshape(-1)
        if goal.shape != (6,):
            raise ValueError(f"{where}['goal_slot'] must have shape [6], got {list(goal.shape)}")
    return {"xy": xy, "obstacles": obstacles.reshape(-1, 6), "goal_slot": goal,
            "success": bool(episode.get("success", False))}


def _lot_key(ep: dict) -> bytes:
    goal = np.zeros(0) if ep["goal_slot"] is None else ep["goal_slot"]
    return np.round(np.concatenate([ep["obstacles"].reshape(-1), goal]), 2).tobytes()


def _draw_lot(ax, ep: dict) -> None:
    for poly in box_polygons(ep["obstacles"]):
        ax.fill(poly[:, 0], poly[:, 1], facecolor="0.8", edgecolor="0.45", linewidth=0.8, zorder=1)
    if ep["goal_slot"] is not None:
        poly = box_polygons(ep["goal_slot"])[0]
        ax.fill(poly[:, 0], poly[:, 1], facecolor=(0.2, 0.7, 0.3, 0.25), edgecolor="tab:green",
                linewidth=1.5, zorder=2)


def plot_trajectories(episodes, path, *, title: str = "Evaluation episodes (top-down)",
                      car_length: float = CAR_LENGTH, car_width: float = CAR_WIDTH,
                      max_panels: int = 12, dpi: int = 120) -> Path:
    """Top-down lot (obstacles incl. walls as oriented boxes, target slot) and every path.

    ``episodes`` is a list of episode dicts or ``{method: [episode, ...]}`` (one colour per
    method). An episode: ``xy`` [T, 2] positions or [T, 6] states (then the final car
    footprint is drawn too), ``obstacles`` [M, 6] (+ optional ``obstacles_mask``), ``goal_slot``
    [6], ``success`` bool (solid line and a dot at the end; failures are dashed with a cross).
    Episodes on the same lot (same obstacles and slot, e.g. the same seed under several
    methods) share a panel; each distinct lot gets its own, up to ``max_panels`` (the rest are
    counted in the title), because paths drawn over another episode's parked cars mislead.
    :func:`torchrl_park.evaluation.rollouts.episodes_from_rollout` builds these from a rollout.
    """
    if isinstance(episodes, Mapping):
        groups = {str(k): list(v) for k, v in episodes.items()}
    elif isinstance(episodes, Sequence) and not isinstance(episodes, (str, bytes)):
        groups = {"": list(episodes)}
    else:
        raise TypeError(f"episodes must be a list of episode dicts or {{method: list}}, got {type(episodes).__name__}")
    if not groups or not any(groups.values()):
        raise ValueError("episodes is empty: nothing to draw")
    if not (isinstance(max_panels, int) and max_panels >= 1):
        raise ValueError(f"max_panels must be an int >= 1, got {max_panels!r}")
    checked = {m: [_check_episode(f"episodes[{m!r}][{i}]" if m else f"episodes[{i}]", ep)
                   for i, ep in enumerate(eps)] for m, eps in groups.items()}

    lots: dict[bytes, dict] = {}  # lot key -> first episode on it, in first-seen order
    for eps in checked.values():
        for ep in eps:
            lots.setdefault(_lot_key(ep), ep)
    shown = list(lots)[:max_panels]
    cols = math.ceil(math.sqrt(len(shown)))
    rows = math.ceil(len(shown) / cols)
    fig = Figure(figsize=(min(4.5 * cols, 18.0) if cols > 1 else 7.0, min(4.5 * rows, 18.0) if rows > 1 else 7.0))
    axes = {key: fig.add_subplot(rows, cols, i + 1) for i, key in enumerate(shown)}
    for key, ax in axes.items():
        _draw_lot(ax, lots[key])

    handles = []
    for (method, eps), colour in zip(checked.items(), _colours(len(checked)), strict=True):
        for ep in eps:
            ax = axes.get(_lot_key(ep))
            if ax is None:
                continue
            xy = ep["xy"]
            ax.plot(xy[:, 0], xy[:, 1], color=colour, linewidth=1.2, alpha=0.85, zorder=3,
                    linestyle="-" if ep["success"] else "--")
            ax.plot(xy[0, 0], xy[0, 1], marker="s", markersize=3, color=colour, zorder=4)
            ax.plot(xy[-1, 0], xy[-1, 1], marker="o" if ep["success"] else "x", color=colour, zorder=4)
            if xy.shape[1] == 6:
                poly = box_polygons(pose_boxes(xy[-1:], car_length, car_width))[0]
                ax.plot(poly[:, 0], poly[:, 1], color=colour, linewidth=0.8, zorder=4)
        if method:
            parked = sum(e["success"] for e in eps)
            handles.append(Line2D([], [], color=colour, label=f"{method} ({parked}/{len(eps)} parked)"))
    for ax in axes.values():
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(True, alpha=0.2)
    hidden = len(lots) - len(shown)
    fig.suptitle(title + (f" ({hidden} more lot(s) not shown)" if hidden else ""))
    if handles:
        fig.legend(handles=handles, fontsize="small", loc="lower center", ncol=min(len(handles), 4),
                   bbox_to_anchor=(0.5, -0.02))
    fig.tight_layout(rect=(0, 0.04 if handles else 0, 1, 1))
    return _save_atomically(fig, path, dpi)


# ---- success vs mismatch ---------------------------------------------------------------------
_TABLE_KEYS = ("method", "mismatch", "successes", "episodes")


def plot_success_vs_mismatch(table: Sequence[Mapping], path, *, xlabel: str = "model mismatch",
                             title: str = "Success rate vs model mismatch (95% Wilson CI)",
                             dpi: int = 120) -> Path:
    """Success rate per method against mismatch size, with 95% confidence bars.

    ``table`` is a list of rows ``{"method": str, "mismatch": float, "successes": int,
    "episodes": int}`` (the shape of a results.csv); one line per method, sorted by mismatch.
    """
    if isinstance(table, (str, bytes)) or not isinstance(table, Sequence) or not table:
        raise ValueError(f"table must be a non-empty list of rows with keys {list(_TABLE_KEYS)}")
    by_method: dict[str, list[tuple[float, int, int]]] = {}
    for i, row in enumerate(table):
        if not isinstance(row, Mapping):
            raise TypeError(f"table[{i}] must be a dict with keys {list(_TABLE_KEYS)}, got {type(row).__name__}")
        missing = [k for k in _TABLE_KEYS if k not in row]
        if missing:
            raise ValueError(f"table[{i}] is missing {missing}; each row needs {list(_TABLE_KEYS)}")
        mismatch = float(row["mismatch"])
        successes, episodes = row["successes"], row["episodes"]
        if not math.isfinite(mismatch):
            raise ValueError(f"table[{i}]['mismatch'] must be finite, got {row['mismatch']!r}")
        if int(episodes) != episodes or episodes <= 0:
            raise ValueError(f"table[{i}]['episodes'] must be a positive integer, got {episodes!r}")
        if int(successes) != successes or not 0 <= successes <= episodes:
            raise ValueError(f"table[{i}]['successes'] must be an integer in [0, episodes={episodes}], "
                             f"got {successes!r}")
        by_method.setdefault(str(row["method"]), []).append((mismatch, int(successes), int(episodes)))
    for method, rows in by_method.items():
        sizes = [r[0] for r in rows]
        if len(set(sizes)) != len(sizes):
            raise ValueError(f"method {method!r} has several rows for the same mismatch: {sorted(sizes)}")

    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot()
    for (method, rows), colour in zip(by_method.items(), _colours(len(by_method)), strict=True):
        rows.sort()
        x = np.array([r[0] for r in rows])
        rate = np.array([r[1] / r[2] for r in rows])
        bounds = np.array([wilson_interval(r[1], r[2]) for r in rows])
        err = np.stack([rate - bounds[:, 0], bounds[:, 1] - rate])
        ax.errorbar(x, rate, yerr=err, color=colour, marker="o", capsize=3, label=method)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    return _save_atomically(fig, path, dpi)


def _colours(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(max(n, 1))]

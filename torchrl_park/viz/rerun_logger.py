"""Headless Rerun logging of parking rollouts to an ``.rrd`` file (no viewer, no network).

Open the result with ``rerun path/to/rollouts.rrd``. Layout, per episode ``i``::

    episodes/{i}/lot/obstacles      static  closed LineStrips2D, one strip per real obstacle row
    episodes/{i}/lot/goal_slot      static  closed LineStrips2D (from ``goal_slot``)
    episodes/{i}/lot/goal_pose      static  car footprint at ``desired_goal`` (when present)
    episodes/{i}/ego/footprint      step    oriented car polygon, one row per logged step
    episodes/{i}/ego/trail          step    the path so far
    episodes/{i}/plan/chosen        step    the planner's predicted states (``plan_states``)
    episodes/{i}/plan/candidates    step    a few candidate / worst-case member paths
    episodes/{i}/plan/hull          step    interval-hull boxes on (x, y) (``hull_lo``/``hull_hi``)
    episodes/{i}/metrics/{reward,speed,steering,acceleration,planning_ms}   step  Scalars

Each logger owns its own ``rr.RecordingStream`` (never the global one), so several can write
at once. Geometry is logged as it comes; the time series of an episode are buffered and sent
as columns when it ends (``end_episode``, a done row in the callback, or ``close``). The file is written to ``<path>.partial`` and moved into place by :meth:`close`.
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from tensordict import TensorDictBase

from torchrl_park import contract
from torchrl_park.evaluation.rollouts import (
    EPISODE_MODES,
    box_polygons,
    pose_boxes,
    split_rollout,
    to_numpy,
)

# Optional planner outputs the logger draws when a policy writes them (keys of the contract).
# ``plan`` is drawn when it holds states [H, 6]; planned actions [H, 2] are not drawable.
PLAN, PLAN_STATES, CANDIDATE_STATES = contract.PLAN, contract.PLAN_STATES, contract.CANDIDATE_STATES
HULL_LO, HULL_HI, PLANNING_MS = contract.HULL_LO, contract.HULL_HI, contract.PLANNING_MS

STEP_TIMELINE = "step"
METRICS = ("reward", "speed", "steering", "acceleration", "planning_ms")

_COLOURS = {
    "obstacles": (140, 140, 140),
    "goal": (40, 170, 70),
    "ego": (30, 110, 220),
    "trail": (30, 110, 220, 160),
    "plan": (240, 140, 20),
    "candidates": (220, 60, 60, 90),
    "hull": (150, 80, 200, 70),
}


@dataclass
class _Episode:
    """Book-keeping of one open episode: entity prefix, next step, trail and buffered series.

    Scalars are buffered and sent as one column per series when the episode ends: one
    ``send_columns`` instead of a ``log`` call per value is what keeps a step cheap.
    """

    index: int
    step: int = 0
    trail: list = field(default_factory=list)
    series: dict = field(default_factory=dict)  # name -> ([steps], [values])

    def add(self, name: str, step: int, value: float) -> None:
        steps, values = self.series.setdefault(name, ([], []))
        steps.append(step)
        values.append(value)

    @property
    def prefix(self) -> str:
        return f"episodes/{self.index}"


def _signed_speed(state: np.ndarray) -> float:
    vx, vy, cos_h, sin_h = (float(v) for v in state[2:6])
    magnitude = (vx * vx + vy * vy) ** 0.5
    return -magnitude if vx * cos_h + vy * sin_h < 0 else magnitude


def _check_state(name: str, value: np.ndarray) -> np.ndarray:
    if value.shape != (contract.STATE_DIM,):
        raise ValueError(f"{name!r} must have shape [{contract.STATE_DIM}] for one step, got {list(value.shape)}")
    return value


class RolloutLogger:
    """Writes episodes of a parking env (or any env speaking the key contract) to one ``.rrd``.

    Use ``begin_episode`` / ``log_step`` / ``end_episode`` by hand, pass
    ``as_rollout_callback()`` to ``env.rollout(..., callback=...)`` to log while it runs, or
    give a finished rollout to ``log_rollout`` (the complete record: TorchRL never calls the
    callback after the last step, and the default ``break_when_any_done=True`` rollout strips
    the reward from what the callback sees).
    """

    MAX_BLUEPRINT_TABS = 50

    def __init__(self, path: str | os.PathLike, app_id: str = "torchrl_park", *,
                 car_length: float = 4.7, car_width: float = 1.9, max_candidates: int = 8,
                 blueprint: bool = True):
        """``car_length`` / ``car_width`` in metres (CarDynamics' defaults); ``max_candidates``
        caps the candidate trajectories drawn per step (they dominate the file size);
        ``blueprint`` stores a default viewer layout (a tab per episode) when closing."""
        if not (car_length > 0 and car_width > 0):
            raise ValueError(f"car_length and car_width must be > 0, got {car_length}, {car_width}")
        if max_candidates < 0:
            raise ValueError(f"max_candidates must be >= 0, got {max_candidates}")
        self.path = Path(path)
        if self.path.suffix != ".rrd":
            raise ValueError(f"path must end in '.rrd', got {str(path)!r}")
        if not self.path.parent.is_dir():
            raise ValueError(f"folder of path does not exist: {str(self.path.parent)!r}")
        self.car_length, self.car_width = float(car_length), float(car_width)
        self.max_candidates = int(max_candidates)
        self.blueprint = bool(blueprint)
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
        self._rec.save(str(self._partial))
        self._used: set[int] = set()
        self._open_episodes: dict[int, _Episode] = {}
        self._current: _Episode | None = None
        self._closed = False

    # ---- lifecycle -----------------------------------------------------------------------
    def __enter__(self) -> RolloutLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Flush and move the file into place. Idempotent."""
        if self._closed:
            return
        for ep in list(self._open_episodes.values()):
            self._finish(ep)
        self._closed = True
        self._current = None
        if self._used and self.blueprint:
            self._rec.send_blueprint(self._blueprint())
        self._rec.flush()
        self._rec.disconnect()
        os.replace(self._partial, self.path)

    def _blueprint(self) -> rrb.Blueprint:
        """One tab per episode: the lot view beside its time series (the viewer would otherwise
        stack every episode into one 2-D view, as they share the world frame)."""
        tabs = []
        for index in sorted(self._used)[: self.MAX_BLUEPRINT_TABS]:
            p = f"episodes/{index}"
            tabs.append(rrb.Horizontal(
                rrb.Spatial2DView(origin=p, contents=[f"{p}/lot/**", f"{p}/ego/**", f"{p}/plan/**"],
                                  name=f"episode {index}"),
                rrb.TimeSeriesView(origin=f"{p}/metrics", name="metrics"),
                column_shares=[3, 2], name=f"episode {index}",
            ))
        return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)

    @property
    def next_episode_index(self) -> int:
        """The smallest index above every episode logged so far."""
        return max(self._used, default=-1) + 1

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"RolloutLogger for {str(self.path)!r} is closed")

    # ---- single-episode API --------------------------------------------------------------
    def begin_episode(self, index: int | None, first_td: TensorDictBase) -> int:
        """Start episode ``index`` (None: the next free one) and log its static lot geometry
        from an unbatched TensorDict (``obstacles``, ``obstacles_mask``, ``goal_slot``,
        ``desired_goal``; each optional). Returns the index."""
        self._check_open()
        if self._current is not None:
            raise RuntimeError(f"episode {self._current.index} is still open; call end_episode() first")
        self._current = self._open(index, self._static_arrays(first_td))
        return self._current.index

    def log_step(self, td: TensorDictBase) -> None:
        """Log one decision step of the open episode from an unbatched transition TensorDict:
        root ``observation`` (the state the action was taken in), ``action``, optional planner
        keys, and the reward at ``("next", "reward")`` (or root ``reward``)."""
        self._check_open()
        if self._current is None:
            raise RuntimeError("no open episode; call begin_episode(index, first_td) first")
        self._log_transition(self._current, self._step_arrays(td))

    def end_episode(self) -> None:
        """Close the open episode (later steps need a new ``begin_episode``)."""
        if self._current is None:
            raise RuntimeError("no open episode to end")
        self._finish(self._current)
        self._current = None

    # ---- rollouts ------------------------------------------------------------------------
    def as_rollout_callback(self, first_index: int | None = None) -> RolloutCallback:
        """A ``callback(env, td)`` for ``env.rollout``; see :class:`RolloutCallback`."""
        self._check_open()
        return RolloutCallback(self, first_index)

    def log_rollout(self, rollout_td: TensorDictBase, episode_index: int | None = None,
                    episodes: str = "all") -> list[int]:
        """Log a finished ``[T]`` or ``[B, T]`` rollout; every episode in it (each batch row,
        cut at each done, see :func:`split_rollout`) gets consecutive indices from
        ``episode_index`` (None: the next free). Returns the indices used."""
        self._check_open()
        if episodes not in EPISODE_MODES:
            raise ValueError(f"episodes must be one of {EPISODE_MODES}, got {episodes!r}")
        parts = split_rollout(rollout_td, episodes)
        start = self.next_episode_index if episode_index is None else int(episode_index)
        indices = []
        for offset, part in enumerate(parts):
            ep = self._open(start + offset, self._static_arrays(part[0]))
            columns = self._step_arrays(part, steps=part.batch_size[0])
            for t in range(part.batch_size[0]):
                self._log_transition(ep, {k: (v[t] if v is not None else None) for k, v in columns.items()})
            self._finish(ep)
            indices.append(ep.index)
        return indices

    # ---- internals -----------------------------------------------------------------------
    def _open(self, index: int | None, static: dict) -> _Episode:
        index = self.next_episode_index if index is None else index
        if not isinstance(index, (int, np.integer)) or isinstance(index, bool) or index < 0:
            raise ValueError(f"episode index must be an int >= 0, got {index!r}")
        index = int(index)
        if index in self._used:
            raise ValueError(f"episode index {index} was already logged to {str(self.path)!r}")
        self._used.add(index)
        ep = _Episode(index)
        self._open_episodes[index] = ep
        rec, p = self._rec, ep.prefix
        obstacles = static.get("obstacles")
        if obstacles is not None and len(obstacles):
            rec.log(f"{p}/lot/obstacles", rr.LineStrips2D(box_polygons(obstacles), colors=_COLOURS["obstacles"]),
                    static=True)
        if static.get("goal_slot") is not None:
            rec.log(f"{p}/lot/goal_slot", rr.LineStrips2D(box_polygons(static["goal_slot"]),
                                                          colors=_COLOURS["goal"]), static=True)
        if static.get("desired_goal") is not None:
            goal = box_polygons(pose_boxes(static["desired_goal"][None], self.car_length, self.car_width))
            rec.log(f"{p}/lot/goal_pose", rr.LineStrips2D(goal, colors=_COLOURS["goal"]), static=True)
        return ep

    def _finish(self, ep: _Episode) -> None:
        """Send the episode's buffered time series and forget it."""
        for name, (steps, values) in ep.series.items():
            self._rec.send_columns(f"{ep.prefix}/metrics/{name}",
                                   indexes=[rr.TimeColumn(STEP_TIMELINE, sequence=steps)],
                                   columns=rr.Scalars.columns(scalars=values))
        ep.series.clear()
        self._open_episodes.pop(ep.index, None)

    @staticmethod
    def _static_arrays(td: TensorDictBase) -> dict:
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"expected a TensorDict, got {type(td).__name__}")
        if td.batch_dims != 0:
            raise ValueError(
                f"expected an unbatched TensorDict, got batch_size {tuple(td.batch_size)}; use "
                "log_rollout or as_rollout_callback for batched data"
            )
        keys = td.keys()
        out = {}
        if contract.OBSTACLES in keys:
            obstacles = to_numpy(td.get(contract.OBSTACLES))
            if obstacles.ndim != 2 or obstacles.shape[-1] != contract.BOX_DIM:
                raise ValueError(f"{contract.OBSTACLES!r} must have shape [M, {contract.BOX_DIM}], "
                                 f"got {list(obstacles.shape)}")
            if contract.OBSTACLES_MASK in keys:
                mask = to_numpy(td.get(contract.OBSTACLES_MASK)).astype(bool).reshape(-1)
                if mask.shape[0] != obstacles.shape[0]:
                    raise ValueError(f"{contract.OBSTACLES_MASK!r} has {mask.shape[0]} rows but "
                                     f"{contract.OBSTACLES!r} has {obstacles.shape[0]}")
                obstacles = obstacles[mask]
            out["obstacles"] = obstacles
        for key in (contract.GOAL_SLOT, contract.DESIRED_GOAL):
            if key in keys:
                out[key] = _check_state(key, to_numpy(td.get(key)).reshape(-1))
        return out

    @staticmethod
    def _step_arrays(td: TensorDictBase, steps: int | None = None) -> dict:
        """Pull every key the logger draws out of ``td`` as NumPy, once (``steps``: a [T] td)."""
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"expected a TensorDict, got {type(td).__name__}")
        expected = () if steps is None else (steps,)
        if tuple(td.batch_size) != expected:
            raise ValueError(
                f"expected batch_size {expected}, got {tuple(td.batch_size)}; log_step takes one "
                "unbatched step (use log_rollout or as_rollout_callback for batched data)"
            )
        keys = td.keys(include_nested=True)
        if contract.OBSERVATION not in keys:
            raise ValueError(f"TensorDict has no {contract.OBSERVATION!r} key; keys: {sorted(map(str, keys))}")

        def get(key, trailing):
            if key not in keys:
                return None
            value = to_numpy(td.get(key))
            if trailing is not None and value.shape[len(expected):][-len(trailing):] != trailing:
                raise ValueError(f"{key!r} must end in shape {list(trailing)}, got {list(value.shape)}")
            return value

        observation = get(contract.OBSERVATION, (contract.STATE_DIM,))
        if observation.shape != expected + (contract.STATE_DIM,):
            raise ValueError(f"{contract.OBSERVATION!r} must have shape {list(expected + (contract.STATE_DIM,))}, "
                             f"got {list(observation.shape)}")
        reward = get(("next", "reward"), None)
        if reward is None:
            reward = get("reward", None)
        plan = get(PLAN_STATES, (contract.STATE_DIM,))
        if plan is None:
            raw = get(PLAN, None)
            plan = raw if raw is not None and raw.shape[-1] == contract.STATE_DIM else None
        planning_ms = get(PLANNING_MS, None)
        lo, hi = get(HULL_LO, (contract.STATE_DIM,)), get(HULL_HI, (contract.STATE_DIM,))
        if (lo is None) != (hi is None):
            raise ValueError(f"{HULL_LO!r} and {HULL_HI!r} must be given together")
        return {
            "observation": observation,
            "action": get(contract.ACTION, (contract.ACTION_DIM,)),
            "reward": None if reward is None else reward.reshape(expected + (-1,))[..., 0],
            "plan": plan,
            "candidates": get(CANDIDATE_STATES, (contract.STATE_DIM,)),
            "hull_lo": lo,
            "hull_hi": hi,
            "planning_ms": None if planning_ms is None else planning_ms.reshape(expected + (-1,))[..., 0],
            "set": _set_arrays(get),
        }

    def _log_transition(self, ep: _Episode, step: dict) -> None:
        """State, decision and reward of one step at ``ep.step``; then advance."""
        self._log_state(ep, ep.step, step["observation"])
        self._log_decision(ep, ep.step, step)
        if step["reward"] is not None:
            ep.add("reward", ep.step, float(step["reward"]))
        ep.step += 1

    def _log_state(self, ep: _Episode, t: int, state: np.ndarray) -> None:
        rec, p = self._rec, ep.prefix
        rec.set_time(STEP_TIMELINE, sequence=t)
        box = pose_boxes(state[None], self.car_length, self.car_width)
        rec.log(f"{p}/ego/footprint", rr.LineStrips2D(box_polygons(box), colors=_COLOURS["ego"]))
        ep.trail.append((float(state[0]), float(state[1])))
        rec.log(f"{p}/ego/trail", rr.LineStrips2D([ep.trail], colors=_COLOURS["trail"]))
        ep.add("speed", t, _signed_speed(state))

    def _log_decision(self, ep: _Episode, t: int, step: dict) -> None:
        rec, p = self._rec, ep.prefix
        rec.set_time(STEP_TIMELINE, sequence=t)
        action = step["action"]
        if action is not None:
            ep.add("acceleration", t, float(action[0]))
            ep.add("steering", t, float(action[1]))
        if step["planning_ms"] is not None:
            ep.add("planning_ms", t, float(step["planning_ms"]))
        if step["plan"] is not None:
            plan = step["plan"].reshape(-1, contract.STATE_DIM)
            rec.log(f"{p}/plan/chosen", rr.LineStrips2D([plan[:, :2]], colors=_COLOURS["plan"]))
        candidates = step["candidates"]
        if candidates is not None and self.max_candidates:
            candidates = candidates.reshape(-1, candidates.shape[-2], contract.STATE_DIM)[: self.max_candidates]
            rec.log(f"{p}/plan/candidates", rr.LineStrips2D(candidates[..., :2], colors=_COLOURS["candidates"]))
        if step.get("set") is not None:  # the robust-adaptive planner's parameter set
            theta, lo_p, hi_p = step["set"].reshape(-1, 3, len(SET_PARAM_NAMES))[-1]
            for name, value, low, high in zip(SET_PARAM_NAMES, theta, lo_p, hi_p, strict=True):
                ep.add(f"set/{name}/estimate", t, float(value))
                ep.add(f"set/{name}/lo", t, float(low))
                ep.add(f"set/{name}/hi", t, float(high))
        if step["hull_lo"] is not None:
            lo = step["hull_lo"].reshape(-1, contract.STATE_DIM)[:, :2]
            hi = step["hull_hi"].reshape(-1, contract.STATE_DIM)[:, :2]
            if lo.shape != hi.shape or (hi < lo).any():
                raise ValueError(f"{HULL_HI!r} must match {HULL_LO!r} in shape and be >= it on x, y")
            rec.log(f"{p}/plan/hull", rr.Boxes2D(mins=lo, sizes=hi - lo, colors=_COLOURS["hull"]))


SET_PARAM_NAMES = ("accel_cmd", "accel_act", "drag", "rolling", "yaw_cmd", "yaw_act", "slip_gain")
"""The grey-box parameters of ``set_theta`` (``models.greybox.PARAM_NAMES``; tested equal)."""


def _set_arrays(get):
    """The ``set_theta*`` keys stacked ``[..., 3, 7]`` (estimate, lo, hi); None when absent."""
    keys = (contract.SET_THETA, contract.SET_THETA_LO, contract.SET_THETA_HI)
    values = [get(key, (len(SET_PARAM_NAMES),)) for key in keys]
    if all(v is None for v in values):
        return None
    if any(v is None for v in values):
        raise ValueError(f"{keys} must be given together")
    return np.stack(values, -2)  # [..., 3, 7]: estimate, lo, hi


class RolloutCallback:
    """``callback(env, td)`` for ``EnvBase.rollout`` (TorchRL 0.15 calls it after each step
    but the last).

    What it is handed depends on the rollout mode, and it logs both correctly:

    * ``break_when_any_done=True`` (default): the td after ``step_mdp``: root ``observation`` is
      the *reached* state s_{t+1}, ``action`` and planner keys belong to step t, and the reward
      is gone. The action/plan are logged at step t and the footprint at step t+1, so a
      T-step rollout gives footprints for steps 1..T-1.
    * ``break_when_any_done=False``: the full transition (root s_t, ``("next", ...)``); steps
      0..T-2 are logged with their rewards, and a done row starts a new episode at the next call.

    A batched env ([B]) logs each row as its own episode. For the complete record, log the
    returned rollout with ``RolloutLogger.log_rollout`` instead.
    """

    def __init__(self, logger: RolloutLogger, first_index: int | None = None):
        self.logger = logger
        self._first_index = first_index
        self._episodes: dict[int, _Episode] = {}
        self._seen_rows: set[int] = set()

    def _episode(self, row: int, td: TensorDictBase) -> _Episode:
        """The open episode of batch row ``row``; its first one is ``first_index + row``, later
        ones (after a done) take the next free index."""
        ep = self._episodes.get(row)
        if ep is None:
            index = None
            if self._first_index is not None and row not in self._seen_rows:
                index = self._first_index + row
            self._seen_rows.add(row)
            ep = self.logger._open(index, self.logger._static_arrays(td))
            self._episodes[row] = ep
        return ep

    def __call__(self, env, td: TensorDictBase) -> None:
        self.logger._check_open()
        if td.batch_dims > 1:
            raise ValueError(f"callback expects an env with batch_size () or [B], got {tuple(td.batch_size)}")
        rows = [(0, td)] if td.batch_dims == 0 else list(enumerate(td.unbind(0)))
        transition = "next" in td.keys()
        for row, sub in rows:
            ep = self._episode(row, sub)
            step = self.logger._step_arrays(sub)
            if transition:
                self.logger._log_transition(ep, step)
                done = sub.get(("next", "done"), None)
                if done is not None and bool(done.any()):
                    self.logger._finish(self._episodes.pop(row))
            else:
                self.logger._log_decision(ep, ep.step, step)
                if step["reward"] is not None:
                    ep.add("reward", ep.step, float(step["reward"]))
                self.logger._log_state(ep, ep.step + 1, step["observation"])
                ep.step += 1

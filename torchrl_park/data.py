"""Transition datasets for world-model fitting: collection, episode split, atomic save/load.

Collection goes through a TorchRL ``Collector`` (the 0.15 name of ``SyncDataCollector``) into a
``ReplayBuffer`` on a ``LazyTensorStorage``; the dataset itself is a flat TensorDict of batch
``[N]`` so that it can be split, saved and handed to any trainer:

``observation [N,6]``, ``action [N,2]``, ``("next","observation") [N,6]``,
``("next","reward"|"done"|"terminated"|"truncated") [N,1]``, ``episode [N] int64`` (unique over
the whole dataset) and, when the env writes them, ``desired_goal``, ``goal_slot``,
``obstacles``/``obstacles_mask``, ``("next", "is_success"|"crashed")``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from torchrl_park import contract as K
from torchrl_park.io import atomic_open

FORMAT = "torchrl_park.dataset"
"""Marker stored in every dataset file."""
FORMAT_VERSION = 1
"""Bumped whenever the on-disk layout changes."""
EPISODE = K.EPISODE

REQUIRED_KEYS: dict[tuple[str, ...], tuple[tuple[int, ...], tuple[torch.dtype, ...]]] = {
    (K.OBSERVATION,): ((K.STATE_DIM,), (torch.float32, torch.float64)),
    (K.ACTION,): ((K.ACTION_DIM,), (torch.float32, torch.float64)),
    ("next", K.OBSERVATION): ((K.STATE_DIM,), (torch.float32, torch.float64)),
    ("next", "reward"): ((1,), (torch.float32, torch.float64)),
    ("next", "done"): ((1,), (torch.bool,)),
    ("next", "terminated"): ((1,), (torch.bool,)),
    (EPISODE,): ((), (torch.int64,)),
}
"""Key -> (per-transition shape, allowed dtypes) that every dataset holds."""
OPTIONAL_KEYS: tuple[tuple[str, ...], ...] = (
    (K.DESIRED_GOAL,),
    (K.GOAL_SLOT,),
    (K.OBSTACLES,),
    (K.OBSTACLES_MASK,),
    ("next", "truncated"),
    ("next", K.IS_SUCCESS),
    ("next", "is_success_strict"),
    ("next", K.CRASHED),
)
"""Kept when the env writes them; everything else the collector writes is dropped."""


# ----------------------------------------------------------------------------------------------
# Random policy with action repeat (as highway-env's model-based notebook collects)
# ----------------------------------------------------------------------------------------------
class RandomActionRepeat(TensorDictModuleBase):
    """Uniform actions in [low, high], each held for ``action_repeat`` consecutive steps.

    Draws from its own seeded ``torch.Generator`` so that a dataset depends on the seed only.
    Like the notebook, the hold counter runs across episode boundaries.
    """

    in_keys = []
    out_keys = [K.ACTION]

    def __init__(self, low: torch.Tensor, high: torch.Tensor, action_repeat: int, seed: int):
        super().__init__()
        if not isinstance(action_repeat, int) or action_repeat < 1:
            raise ValueError(f"action_repeat must be an int >= 1, got {action_repeat!r}")
        self.low, self.high = low, high
        self.action_repeat = action_repeat
        self.generator = torch.Generator().manual_seed(int(seed))
        self._held: torch.Tensor | None = None
        self._age: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        low, high = self.low.cpu(), self.high.cpu()
        shape = (*batch, low.shape[-1])
        fresh = low + (high - low) * torch.rand(shape, generator=self.generator)
        if self._held is None or self._held.shape != fresh.shape:
            self._held, self._age = fresh, torch.zeros(batch, dtype=torch.long)
        else:
            renew = self._age >= self.action_repeat
            self._held = torch.where(renew.unsqueeze(-1), fresh, self._held)
            self._age = torch.where(renew, torch.zeros_like(self._age), self._age)
        self._age = self._age + 1
        tensordict.set(K.ACTION, self._held.to(tensordict.device or "cpu"))
        return tensordict


# ----------------------------------------------------------------------------------------------
# Collection
# ----------------------------------------------------------------------------------------------
def _make_env(env_or_factory: EnvBase | Callable[[], EnvBase]) -> tuple[EnvBase, bool]:
    if isinstance(env_or_factory, EnvBase):
        return env_or_factory, False
    if callable(env_or_factory):
        env = env_or_factory()
        if not isinstance(env, EnvBase):
            raise TypeError(f"env factory must return a TorchRL EnvBase, got {type(env)}")
        return env, True
    raise TypeError(f"env_or_factory must be an EnvBase or a callable returning one, got "
                    f"{type(env_or_factory)}")


def collect_transitions(env_or_factory: EnvBase | Callable[[], EnvBase], num_transitions: int,
                        seed: int, action_repeat: int = 2, policy: Callable | None = None,
                        frames_per_batch: int = 500, progress: bool = True) -> TensorDict:
    """Collect exactly ``num_transitions`` transitions into a flat dataset TensorDict ``[N]``.

    ``policy`` (any TensorDict module writing ``action``, e.g. a planner wrapped in TorchRL's
    exploration noise) replaces the random action-repeat policy. The env is seeded with
    ``seed`` before its first reset and the random policy draws from ``seed``, so the same
    seed gives the same dataset. ``episode`` comes from the collector's trajectory ids, which
    are unique across sub-envs and batches.
    """
    if isinstance(num_transitions, bool) or not isinstance(num_transitions, int) \
            or num_transitions < 1:
        raise ValueError(f"num_transitions must be an int >= 1, got {num_transitions!r}")
    if not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")
    env, owned = _make_env(env_or_factory)
    n_envs = max(1, math.prod(env.batch_size))
    frames_per_batch = max(n_envs, (min(frames_per_batch, num_transitions) // n_envs) * n_envs)
    total_frames = math.ceil(num_transitions / frames_per_batch) * frames_per_batch
    env.set_seed(seed)
    user_policy = policy is not None
    if policy is None:
        spec = env.full_action_spec[env.action_key]
        policy = RandomActionRepeat(spec.space.low, spec.space.high, action_repeat, seed)
    torch.manual_seed(seed)  # for policies that sample from the global generator
    # A user policy (possibly recurrent) gets the env transforms it needs (InitTracker, primers)
    # appended by the collector; ours needs none.
    collector = Collector(env, policy, frames_per_batch=frames_per_batch,
                          total_frames=total_frames,
                          auto_register_policy_transforms=user_policy)
    buffer = ReplayBuffer(storage=LazyTensorStorage(num_transitions), batch_size=1)
    try:
        with tqdm(total=num_transitions, desc="collecting transitions", unit="tr",
                  disable=not progress) as bar:
            for batch in collector:
                flat = _to_dataset_layout(batch.reshape(-1))
                flat = flat[: num_transitions - len(buffer)]
                buffer.extend(flat)
                bar.update(len(flat))
                if len(buffer) >= num_transitions:
                    break
    finally:
        collector.shutdown(close_env=owned)
    data = buffer[:]
    check_dataset_layout(data)
    return data


def _to_dataset_layout(batch: TensorDictBase) -> TensorDict:
    out = TensorDict({}, batch_size=batch.batch_size)
    for key in REQUIRED_KEYS:
        if key == (EPISODE,):
            continue
        out.set(key, batch.get(key).clone())
    out.set(EPISODE, batch.get(("collector", "traj_ids")).clone().to(torch.int64))
    present = batch.keys(include_nested=True, leaves_only=True)
    for key in OPTIONAL_KEYS:
        if key in present or (len(key) == 1 and key[0] in present):
            out.set(key, batch.get(key).clone())
    return out


# ----------------------------------------------------------------------------------------------
# Layout check, split, replay buffer
# ----------------------------------------------------------------------------------------------
def check_dataset_layout(td: TensorDictBase, finite: bool = True) -> None:
    """Raise ValueError naming the first key with a missing entry, wrong shape or dtype.

    ``finite=True`` also refuses NaN/inf in any floating-point key (``check_finite``): one
    such row silently turns every training loss into NaN.
    """
    if not isinstance(td, TensorDictBase):
        raise ValueError(f"a dataset is a TensorDict, got {type(td)}")
    if td.batch_dims != 1:
        raise ValueError(f"a dataset has batch size [N], got {list(td.batch_size)}")
    keys = td.keys(include_nested=True, leaves_only=True)
    for key, (shape, dtypes) in REQUIRED_KEYS.items():
        name = key if len(key) > 1 else key[0]
        if name not in keys:
            raise ValueError(f"dataset lacks key {name!r}; required: "
                             f"{[k if len(k) > 1 else k[0] for k in REQUIRED_KEYS]}")
        value = td.get(key)
        if tuple(value.shape[1:]) != shape or value.dtype not in dtypes:
            raise ValueError(f"dataset key {name!r} must have shape [N, {', '.join(map(str, shape))}]"
                             f" and dtype in {list(dtypes)}, got {list(value.shape)} {value.dtype}")
    if finite:
        check_finite(td)


def check_finite(td: TensorDictBase, what: str = "dataset") -> None:
    """Raise ValueError if any floating-point entry of ``td`` ``[N, ...]`` is NaN or inf.

    The message gives the number of non-finite values, how many transitions hold one, and the
    first such transition (lowest index) with its key, so the bad rows can be found and dropped.
    """
    n = td.shape[0] if td.batch_dims else 1
    total, rows, first = 0, None, None
    for key in td.keys(include_nested=True, leaves_only=True):
        value = td.get(key)
        if not (isinstance(value, torch.Tensor) and value.is_floating_point()):
            continue
        bad = ~torch.isfinite(value)
        if not bool(bad.any()):
            continue
        per_row = bad.reshape(n, -1).any(-1)
        index = int(per_row.nonzero()[0, 0])
        total += int(bad.sum())
        rows = per_row if rows is None else rows | per_row
        if first is None or index < first[0]:
            first = (index, key if isinstance(key, str) or len(key) > 1 else key[0])
    if first is not None:
        raise ValueError(f"{what} holds {total} non-finite (NaN/inf) value(s) in "
                         f"{int(rows.sum())} of {n} transitions; the first is transition "
                         f"{first[0]}, key {first[1]!r}: drop or repair those transitions")


def split_by_episode(td: TensorDictBase, val_fraction: float, seed: int
                     ) -> tuple[TensorDict, TensorDict]:
    """Split into (train, validation) by whole episodes: no episode is in both.

    A random ``val_fraction`` of the episodes (at least one when ``val_fraction > 0`` and there
    are two or more) goes to validation; the order of transitions is kept.
    """
    check_dataset_layout(td)
    if not (isinstance(val_fraction, (int, float)) and 0.0 <= val_fraction < 1.0):
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    episodes = torch.unique(td.get(EPISODE))
    n_val = round(val_fraction * len(episodes))
    if val_fraction > 0 and len(episodes) >= 2:
        n_val = min(max(n_val, 1), len(episodes) - 1)
    order = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(int(seed)))
    val_episodes = episodes[order[:n_val]]
    is_val = torch.isin(td.get(EPISODE), val_episodes)
    return td[~is_val].clone(), td[is_val].clone()


def to_replay_buffer(td: TensorDictBase, batch_size: int | None = None,
                     device: str | torch.device = "cpu", seed: int | None = None) -> ReplayBuffer:
    """A TorchRL ``ReplayBuffer`` on a ``LazyTensorStorage`` holding the whole dataset.

    ``seed`` gives the buffer its own generator, so sampled mini-batches repeat run to run.
    """
    check_dataset_layout(td)
    generator = None if seed is None else torch.Generator().manual_seed(int(seed))
    buffer = ReplayBuffer(storage=LazyTensorStorage(len(td), device=device),
                          batch_size=batch_size, generator=generator)
    buffer.extend(td)
    return buffer


# ----------------------------------------------------------------------------------------------
# Save / load
# ----------------------------------------------------------------------------------------------
def save_dataset(td: TensorDictBase, path: str | os.PathLike) -> Path:
    """Write atomically: a temp file in the same folder, fsync, then ``os.replace``.

    A crash mid-write leaves any earlier file at ``path`` untouched.
    """
    check_dataset_layout(td)
    path = Path(path)
    leaves = td.keys(include_nested=True, leaves_only=True)
    keys = [list(k) if isinstance(k, tuple) else [k] for k in leaves]
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "num_transitions": len(td),
        "keys": keys,
        "tensors": [td.get(tuple(k)).detach().cpu().contiguous() for k in keys],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)
    return path


def load_dataset(path: str | os.PathLike) -> TensorDict:
    """Load a file written by :func:`save_dataset`; ValueError if it is not one, or is damaged."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        from torchrl_park.models.checkpoint import torch_load_error_reason

        # torch's own text may advise weights_only=False (unsafe for a hostile file): not shown.
        raise ValueError(f"{path} is not a readable torchrl_park dataset: "
                         f"{torch_load_error_reason(err)}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a torchrl_park dataset (no {FORMAT!r} format marker)")
    if payload.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: dataset format version {payload.get('version')!r} is not "
                         f"supported; this code reads version {FORMAT_VERSION}")
    keys, tensors, n = payload.get("keys"), payload.get("tensors"), payload.get("num_transitions")
    if not (isinstance(keys, list) and isinstance(tensors, list) and len(keys) == len(tensors)
            and isinstance(n, int)):
        raise ValueError(f"{path}: dataset layout is damaged (keys/tensors/num_transitions)")
    if n < 0:
        raise ValueError(f"{path}: dataset layout is damaged (num_transitions = {n})")
    td = TensorDict({}, batch_size=[n])
    for key, value in zip(keys, tensors, strict=True):
        if not (isinstance(key, list) and key and all(isinstance(k, str) for k in key)):
            raise ValueError(f"{path}: dataset layout is damaged (key {key!r} is not a list of "
                             f"names)")
        if not (isinstance(value, torch.Tensor) and value.ndim >= 1 and value.shape[0] == n):
            raise ValueError(f"{path}: dataset key {key} does not hold {n} transitions")
        td.set(tuple(key), value)
    try:
        check_dataset_layout(td)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return td


def synthetic_bicycle_dataset(num_episodes: int, steps: int, action_repeat: int = 2, seed: int = 0,
                              model=None) -> TensorDict:
    """Free-space episodes of the env's exact bicycle under random repeated actions.

    No walls, no simulator: a fast, exactly known dataset (dataset layout of this module) for
    tests, benchmarks and sanity checks of the world models. Starts are uniform in a 20 m square
    with a uniform heading, at rest.
    """
    from torchrl_park.models.bicycle import KinematicBicycleModel

    if num_episodes < 1 or steps < 1 or action_repeat < 1:
        raise ValueError(f"num_episodes, steps and action_repeat must be >= 1, got "
                         f"{num_episodes}, {steps}, {action_repeat}")
    g = torch.Generator().manual_seed(seed)
    bike = model or KinematicBicycleModel()
    heading = (torch.rand(num_episodes, generator=g) - 0.5) * 2 * math.pi
    state = torch.zeros(num_episodes, K.STATE_DIM)
    state[:, :2] = (torch.rand(num_episodes, 2, generator=g) - 0.5) * 20
    state[:, 4], state[:, 5] = heading.cos(), heading.sin()
    obs, act, nxt = [], [], []
    with torch.no_grad():
        for t in range(steps):
            if t % action_repeat == 0:
                action = torch.rand(num_episodes, K.ACTION_DIM, generator=g) * 2 - 1
            new = bike(state, action)
            obs.append(state)
            act.append(action)
            nxt.append(new)
            state = new
    n = num_episodes * steps
    flag = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict({
        K.OBSERVATION: torch.stack(obs, 1).reshape(n, K.STATE_DIM),
        K.ACTION: torch.stack(act, 1).reshape(n, K.ACTION_DIM),
        "next": {K.OBSERVATION: torch.stack(nxt, 1).reshape(n, K.STATE_DIM),
                 "reward": torch.zeros(n, 1), "done": flag, "terminated": flag.clone(),
                 "truncated": flag.clone()},
        EPISODE: torch.arange(num_episodes).repeat_interleave(steps),
    }, batch_size=[n])

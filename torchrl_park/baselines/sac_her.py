"""``sac+her``: the model-free baseline, Stable-Baselines3 SAC with hindsight experience replay.

What users pick instead of a model-based planner when they have a simulator and time to train.
SB3 is used as it is (``SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer)``);
this module only chooses the env, the budget and the seeds, caches the checkpoint, and wraps
the trained actor as a contract policy.

Hyperparameters
    From highway-env's own SB3 HER example, ``scripts/parking_her.ipynb`` in
    Farama-Foundation/HighwayEnv (``SAC('MultiInputPolicy', env, replay_buffer_class=HerReplayBuffer,
    replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy='future'),
    buffer_size=int(1e6), learning_rate=1e-3, gamma=0.95, batch_size=1024, tau=0.05,
    policy_kwargs=dict(net_arch=[512, 512, 512]))``, 5e4 steps), which rl-baselines3-zoo's
    ``hyperparams/her.yml`` entry ``parking-v0`` repeats for TQC (same HER, buffer, batch,
    gamma, learning rate, tau and net, 1e5 steps). Kept: HER (4 sampled goals, ``future``),
    buffer 1e6 (capped at the budget: it never fills, so the same), learning rate 1e-3,
    gamma 0.95, tau 0.05, SB3's other SAC defaults (``ent_coef="auto"``, ``train_freq=1``,
    one gradient step per env step). Changed, for the CPU: ``net_arch=[256, 256]`` and
    ``batch_size=256`` (SB3's SAC defaults) instead of 3 x 512 and 1024: measured on one core,
    a training step costs 23 ms instead of 290 ms, i.e. 50k steps in ~20 min instead of ~4 h.
    ``learning_starts`` is the env's episode limit (300 decisions on ParkingEnv, 501 on
    parking-v0) instead of SB3's 100: ``HerReplayBuffer`` cannot sample before the first episode
    has ended and raises otherwise.

Envs (``TRAINING_ENVS``)
    ParkingEnv scenarios train on ``envs.gym_parking.ParkingGymEnv`` (the same simulator and
    config as the registry's env; HER needs ``copy_info_dict=True`` so ``compute_reward`` sees
    the crash flag). highway-env's ``parking-v0`` (and its variants) train on highway-env's own
    gymnasium ``parking-v0`` goal env with the variant's highway-env config (our
    ``end_on_strict_success`` is not a highway-env key: training ends episodes at highway-env's
    loose success).

How the policy sees obstacles
    ParkingEnv: the gym observation carries ``obstacles [M, 6]`` (metres, world frame) and
    ``obstacles_mask [M]``; SB3's ``MultiInputPolicy`` (``CombinedExtractor``) flattens every
    Dict key and concatenates them, so the actor and critics see all M boxes and the mask.
    ``HerReplayBuffer`` stores every key of the Dict observation and relabels only
    ``desired_goal`` (tested: the buffer holds the obstacles). Inputs are in metres, not
    normalised (as the env gives them). highway-env: its observation has no obstacles (the four
    walls are fixed, so the policy can learn them; parked cars of ``parking-v0-parked`` are
    invisible to it) and is normalised by ``HIGHWAY_SCALES`` (``[x/100, y/100, vx/5, vy/5, cos,
    sin]``); ``SACHERPolicy`` applies the same scaling to the contract keys.

Seeds and budget
    Training seed s seeds SB3 (python, NumPy, torch, the action space and the env's first
    reset) with ``seeds.training_data_seed(s)`` (the training range, disjoint from the
    evaluation seeds); later episodes draw their lots from the env's generator seeded by it.
    Budgets: ``DEFAULT_STEPS`` env steps on ParkingEnv, ``HIGHWAY_STEPS`` on parking-v0, quick
    mode ``learning_starts + QUICK_UPDATES``.

Checkpoint cache
    ``prepare`` trains once and writes SB3's ``.zip`` atomically (``io.atomic_open``) to
    ``<cache>/sac_her/<env>-seed<s>-<steps>steps-<hash>.zip``, the hash over everything that
    changes the result (env config, seed, budget, hyperparameters, device, SB3 version);
    ``<cache>`` is ``$TORCHRL_PARK_CACHE`` or ``~/.cache/torchrl_park``. A later prepare with the
    same key loads it instead of training. The zip also holds ``torchrl_park.json``: the
    training wall time, env steps and episodes (SB3 ignores the extra member). The artifact
    carries the checkpoint's bytes, so worker processes and Ray tasks need no shared disk.

Loading (``load_checkpoint``)
    ``SAC.load`` reads the zip's ``data`` member as JSON and *unpickles* (cloudpickle) every
    entry marked ``:serialized:`` (spaces, policy class, schedules, the last observation,
    episode buffers) unless ``custom_objects`` replaces it; the network weights are read with
    ``torch.load(weights_only=True)``. We pass a replacement for every serialized entry, built
    from our own env and config, and refuse a checkpoint with an unknown one, so loading
    unpickles nothing. The replay buffer is not saved; loading builds a 1-row plain
    ``DictReplayBuffer`` (inference does not need HER's).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_park import contract as K
from torchrl_park.envs.registry import (
    HIGHWAY_VARIANTS,
    PARKING_KIND,
    PARKING_SCENARIOS,
    env_spec,
)
from torchrl_park.evaluation.seeds import training_data_seed
from torchrl_park.io import atomic_open

TRAINING_ENVS = (*PARKING_SCENARIOS, *HIGHWAY_VARIANTS)
"""Registry env names SAC+HER trains on (every name of ``registry.ENV_NAMES``)."""
DEFAULT_STEPS = 50_000
"""Env steps (= gradient steps) on a ParkingEnv scenario (highway-env's example: 5e4)."""
HIGHWAY_STEPS = 30_000
"""Env steps on highway-env's parking-v0 and its variants."""
QUICK_UPDATES = 300
"""Quick mode: env steps after the warm-up episode (``learning_starts``), so quick stays quick."""
CACHE_ENV_VAR = "TORCHRL_PARK_CACHE"
"""Environment variable naming the checkpoint cache folder (default ``~/.cache/torchrl_park``)."""
CACHE_VERSION = 1
META_MEMBER = "torchrl_park.json"
"""The zip member with the training record (wall time, steps, episodes)."""
GOAL_SELECTION = ("future", "final", "episode")


@dataclass(frozen=True)
class SACHERConfig:
    """SAC + HER hyperparameters (see the module docstring for where each comes from)."""

    learning_rate: float = 1e-3
    buffer_size: int = 1_000_000
    """Replay capacity (capped at the budget when training: the same buffer, allocated smaller)."""
    batch_size: int = 256
    gamma: float = 0.95
    tau: float = 0.05
    net_arch: tuple[int, ...] = (256, 256)
    """Hidden layers of the actor and of each of the 2 critics."""
    n_sampled_goal: int = 4
    goal_selection_strategy: str = "future"
    learning_starts: int | None = None
    """Env steps of random actions before training; None = the env's episode limit (HER
    cannot sample before one episode has ended)."""

    def __post_init__(self):
        for name in ("buffer_size", "batch_size", "n_sampled_goal"):
            _positive_int(f"SACHERConfig.{name}", getattr(self, name))
        if self.learning_starts is not None:
            _positive_int("SACHERConfig.learning_starts", self.learning_starts)
        for name, low, high in (("learning_rate", 0.0, math.inf), ("gamma", 0.0, 1.0), ("tau", 0.0, 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (math.isfinite(value) and low < value <= high):
                raise ValueError(f"SACHERConfig.{name} must be a number in ({low}, {high}], got {value!r}")
        if not isinstance(self.net_arch, tuple) or not self.net_arch:
            raise ValueError(f"SACHERConfig.net_arch must be a non-empty tuple of layer widths, got {self.net_arch!r}")
        for width in self.net_arch:
            _positive_int("SACHERConfig.net_arch[i]", width)
        if self.goal_selection_strategy not in GOAL_SELECTION:
            raise ValueError(f"SACHERConfig.goal_selection_strategy must be one of {list(GOAL_SELECTION)}, "
                             f"got {self.goal_selection_strategy!r}")


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def check_env(env: str) -> str:
    """``env`` if SAC+HER trains on it, else ValueError naming the allowed names."""
    if env not in TRAINING_ENVS:
        raise ValueError(f"unknown env {env!r} for sac+her; allowed: {list(TRAINING_ENVS)}")
    return env


def is_highway(env: str) -> bool:
    return check_env(env) in HIGHWAY_VARIANTS


def learning_starts(env: str, config: SACHERConfig) -> int:
    """Warm-up env steps: the config's, or the env's episode limit in decisions."""
    check_env(env)
    return config.learning_starts or env_spec(env).episode_limit


def default_steps(env: str, quick: bool = False, config: SACHERConfig | None = None) -> int:
    """The training budget in env steps (``DEFAULT_STEPS`` / ``HIGHWAY_STEPS``; quick:
    warm-up + ``QUICK_UPDATES``)."""
    config = config or SACHERConfig()
    if quick:
        return learning_starts(env, config) + QUICK_UPDATES
    return HIGHWAY_STEPS if is_highway(env) else DEFAULT_STEPS


def make_training_env(env: str):
    """The gymnasium goal env SAC+HER trains on for registry env ``env`` (see module docstring)."""
    check_env(env)
    spec = env_spec(env)
    if spec.kind == PARKING_KIND:
        from torchrl_park.envs.gym_parking import ParkingGymEnv

        return ParkingGymEnv(config=spec.config, scenario=spec.config.scenario)
    import gymnasium
    import highway_env  # noqa: F401  (registers parking-v0)

    return gymnasium.make("parking-v0", config=spec.config.to_highway())


def _her_kwargs(config: SACHERConfig) -> dict:
    return {"n_sampled_goal": config.n_sampled_goal,
            "goal_selection_strategy": config.goal_selection_strategy, "copy_info_dict": True}


# ---- training --------------------------------------------------------------------------------
def _progress_callback(total: int, desc: str):
    """A tqdm bar over env steps as an SB3 callback (SB3's own ``progress_bar`` needs ``rich``)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class TqdmCallback(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, desc=desc, unit="step", disable=None, leave=False)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return TqdmCallback()


def train_sac_her(env: str, seed: int = 0, steps: int | None = None, config: SACHERConfig | None = None,
                  *, progress: bool = False, device: str = "cpu"):
    """Train SAC + HER on ``env`` for ``steps`` env steps (default ``default_steps(env)``) with
    training seed ``seed``. Returns ``(model, record)``: the SB3 model and a dict with the env,
    seeds, env steps, episodes, training wall time and the config."""
    from stable_baselines3 import SAC, HerReplayBuffer

    check_env(env)
    config = config or SACHERConfig()
    if not isinstance(config, SACHERConfig):
        raise TypeError(f"config must be a SACHERConfig, got {type(config).__name__}")
    steps = default_steps(env, config=config) if steps is None else _positive_int("steps", steps)
    sb3_seed = training_data_seed(seed)  # ValueError naming the training seed
    starts = learning_starts(env, config)
    gym_env = make_training_env(env)
    model = SAC("MultiInputPolicy", gym_env, replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs=_her_kwargs(config), learning_rate=config.learning_rate,
                buffer_size=min(config.buffer_size, steps), batch_size=config.batch_size,
                gamma=config.gamma, tau=config.tau, learning_starts=starts,
                policy_kwargs={"net_arch": list(config.net_arch)}, seed=sb3_seed, device=device,
                verbose=0)
    callback = _progress_callback(steps, f"sac+her {env}") if progress else None
    started = time.perf_counter()
    model.learn(total_timesteps=steps, callback=callback)
    seconds = time.perf_counter() - started
    gym_env.close()
    record = {"env": env, "seed": int(seed), "sb3_seed": sb3_seed, "steps": int(model.num_timesteps),
              "gradient_steps": int(model._n_updates), "episodes": int(model._episode_num),
              "learning_starts": starts, "train_seconds": seconds, "device": str(device),
              "config": _config_dict(config)}
    return model, record


def _config_dict(config: SACHERConfig) -> dict:
    out = dataclasses.asdict(config)
    out["net_arch"] = list(out["net_arch"])
    return out


# ---- checkpoints -----------------------------------------------------------------------------
def cache_root() -> Path:
    """``$TORCHRL_PARK_CACHE`` or ``~/.cache/torchrl_park``."""
    return Path(os.environ.get(CACHE_ENV_VAR) or Path.home() / ".cache" / "torchrl_park")


def checkpoint_key(env: str, seed: int, steps: int, config: SACHERConfig, device: str = "cpu") -> str:
    """A digest of everything that changes the trained model."""
    import stable_baselines3

    spec = env_spec(check_env(env))
    payload = {"version": CACHE_VERSION, "env": env, "env_config": dataclasses.asdict(spec.config),
               "seed": int(seed), "steps": int(steps), "config": _config_dict(config),
               "device": str(device), "sb3": stable_baselines3.__version__}
    text = json.dumps(payload, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def checkpoint_path(env: str, seed: int, steps: int, config: SACHERConfig | None = None,
                    device: str = "cpu", root: str | os.PathLike | None = None) -> Path:
    """Where the checkpoint of (env, seed, steps, config) is cached."""
    config = config or SACHERConfig()
    key = checkpoint_key(env, seed, steps, config, device)
    folder = Path(root) if root is not None else cache_root()
    return folder / "sac_her" / f"{env}-seed{int(seed)}-{int(steps)}steps-{key}.zip"


def save_checkpoint(model, record: dict, path: str | os.PathLike) -> bytes:
    """SB3's zip of ``model`` plus ``torchrl_park.json`` (``record``), written atomically; returns the bytes."""
    buffer = io.BytesIO()
    model.save(buffer)
    with zipfile.ZipFile(buffer, "a") as archive:
        archive.writestr(META_MEMBER, json.dumps(record, sort_keys=True))
    blob = buffer.getvalue()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as handle:
        handle.write(blob)
    return blob


def checkpoint_record(blob: bytes) -> dict:
    """The training record stored in a checkpoint's bytes."""
    with zipfile.ZipFile(io.BytesIO(blob)) as archive:
        return json.loads(archive.read(META_MEMBER))


def _replacements(env: str, record: dict) -> dict[str, Any]:
    """``custom_objects`` for every entry SB3 would otherwise unpickle."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.buffers import DictReplayBuffer
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    gym_env = make_training_env(env)
    try:
        observation_space, action_space = gym_env.observation_space, gym_env.action_space
    finally:
        gym_env.close()
    rate = float(record["config"]["learning_rate"])
    return {
        "policy_class": SAC.policy_aliases["MultiInputPolicy"],
        "observation_space": observation_space, "action_space": action_space,
        "lr_schedule": _ConstantRate(rate), "train_freq": TrainFreq(1, TrainFrequencyUnit.STEP),
        "replay_buffer_class": DictReplayBuffer, "replay_buffer_kwargs": {}, "buffer_size": 1,
        "_last_obs": None, "_last_original_obs": None, "_last_episode_starts": None,
        "ep_info_buffer": None, "ep_success_buffer": None,
    }


class _ConstantRate:
    """The constant learning-rate schedule (picklable, unlike a lambda)."""

    def __init__(self, rate: float):
        self.rate = rate

    def __call__(self, progress_remaining: float) -> float:
        return self.rate


def load_checkpoint(blob: bytes, env: str, device: str = "cpu"):
    """The SAC model of a checkpoint's bytes, without unpickling anything (module docstring)."""
    from stable_baselines3 import SAC

    if not isinstance(blob, (bytes, bytearray)):
        raise TypeError(f"checkpoint must be bytes (the artifact's 'checkpoint'), got {type(blob).__name__}")
    record = checkpoint_record(blob)
    if record.get("env") != env:
        raise ValueError(f"checkpoint was trained on env {record.get('env')!r}, not {env!r}")
    with zipfile.ZipFile(io.BytesIO(blob)) as archive:
        data = json.loads(archive.read("data"))
    custom = _replacements(env, record)
    serialized = sorted(k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v)
    unknown = [k for k in serialized if k not in custom]
    if unknown:
        raise ValueError(f"checkpoint has pickled entries {unknown} this loader has no replacement "
                         f"for (known: {sorted(custom)}); refusing to unpickle them")
    return SAC.load(io.BytesIO(blob), device=device, custom_objects=custom)


# ---- the contract policy ---------------------------------------------------------------------
def gym_observation(tensordict: TensorDictBase, env: str, num_obstacles: int | None = None) -> dict:
    """The gym Dict observation of the training env from the contract keys, ``[N, ...]`` arrays.

    ParkingEnv: what ``ParkingGymEnv._obs`` builds from the simulator (float32 ego, goal and
    boxes, the achieved goal = the ego, int8 mask). highway-env: what its ``KinematicsGoal``
    observation gives (ego and goal divided by ``HIGHWAY_SCALES``).
    """
    obs = tensordict.get(K.OBSERVATION).detach().cpu().reshape(-1, K.STATE_DIM).numpy()
    goal = tensordict.get(K.DESIRED_GOAL).detach().cpu().reshape(-1, K.STATE_DIM).numpy()
    if is_highway(env):
        from torchrl_park.envs.highway import HIGHWAY_SCALES

        obs, goal = obs / HIGHWAY_SCALES, goal / HIGHWAY_SCALES
        return {"observation": obs, "achieved_goal": obs.copy(), "desired_goal": goal}
    n = obs.shape[0]
    boxes = tensordict.get(K.OBSTACLES).detach().cpu().reshape(n, -1, K.BOX_DIM).numpy()
    mask = tensordict.get(K.OBSTACLES_MASK).detach().cpu().reshape(n, -1).numpy()
    if num_obstacles is not None and boxes.shape[1] != num_obstacles:
        raise ValueError(f"{K.OBSTACLES!r} has {boxes.shape[1]} rows, the policy was trained on "
                         f"{num_obstacles} (env {env!r})")
    return {"observation": obs.astype(np.float32), "achieved_goal": obs.astype(np.float32),
            "desired_goal": goal.astype(np.float32), "obstacles": boxes.astype(np.float32),
            "obstacles_mask": mask.astype(np.int8)}


class SACHERPolicy(TensorDictModuleBase):
    """A trained SB3 SAC actor as a contract policy: ``model.predict(obs, deterministic=True)``.

    Reads ``observation``, ``desired_goal`` (and ``obstacles``, ``obstacles_mask`` on
    ParkingEnv), unbatched or ``[B, ...]``; writes ``action`` in [-1, 1] and ``planning_ms``
    (wall time of the one batched call, in every row, as the planners do). Stateless:
    ``reset`` and ``keep_rows`` do nothing.
    """

    def __init__(self, model, env: str):
        super().__init__()
        self.env_name = check_env(env)
        self.model = model
        self.in_keys = [K.OBSERVATION, K.DESIRED_GOAL]
        if not is_highway(env):
            self.in_keys += [K.OBSTACLES, K.OBSTACLES_MASK]
        self.out_keys = [K.ACTION, K.PLANNING_MS]
        space = model.observation_space
        self.num_obstacles = None if is_highway(env) else int(space["obstacles"].shape[0])
        self._dtypes = {key: space[key].dtype for key in space.spaces}

    @classmethod
    def from_artifact(cls, artifact: dict, env: str, device: str = "cpu") -> SACHERPolicy:
        if not isinstance(artifact, dict) or "checkpoint" not in artifact:
            raise ValueError(f"sac+her needs the artifact of its prepare step (a dict with "
                             f"'checkpoint'), got {type(artifact).__name__}")
        return cls(load_checkpoint(artifact["checkpoint"], env, device), env)

    def reset(self) -> None:
        """Nothing to forget: the policy is a feed-forward actor."""

    def keep_rows(self, index) -> None:
        """Nothing carried per row."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs_t = tensordict.get(K.OBSERVATION)
        if obs_t.shape[-1] != K.STATE_DIM:
            raise ValueError(f"{K.OBSERVATION!r} must have last dim {K.STATE_DIM}, got {tuple(obs_t.shape)}")
        batch = obs_t.shape[:-1]
        start = time.perf_counter()
        obs = gym_observation(tensordict, self.env_name, self.num_obstacles)
        obs = {key: value.astype(self._dtypes[key], copy=False) for key, value in obs.items()}
        action, _ = self.model.predict(obs, deterministic=True)
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(-1, K.ACTION_DIM), -1.0, 1.0)
        elapsed = (time.perf_counter() - start) * 1e3
        device = tensordict.device or obs_t.device
        tensordict.set(K.ACTION, torch.as_tensor(action, device=device).reshape(*batch, K.ACTION_DIM))
        tensordict.set(K.PLANNING_MS, torch.full((*batch, 1), elapsed, dtype=torch.float32, device=device))
        return tensordict


# ---- the catalogue's prepare / build ---------------------------------------------------------
CONFIG = SACHERConfig()
"""The hyperparameters ``sac+her`` trains with."""


def prepare(context) -> dict:
    """Train-or-load for a ``MethodContext``: the artifact (checkpoint bytes + training record,
    ``reused`` True when the cached checkpoint was loaded instead of trained)."""
    config = CONFIG
    env = check_env(context.env_name)
    steps = default_steps(env, context.quick, config)
    path = checkpoint_path(env, context.seed, steps, config, context.device)
    started = time.perf_counter()
    if path.is_file():
        blob = path.read_bytes()
        record, reused = checkpoint_record(blob), True
    else:
        model, record = train_sac_her(env, context.seed, steps, config, progress=True, device=context.device)
        blob, reused = save_checkpoint(model, record, path), False
    return {"checkpoint": blob, **record, "path": str(path), "reused": reused,
            "prepare_seconds": time.perf_counter() - started}


def build(context) -> SACHERPolicy:
    """The contract policy of ``context.artifact`` (what ``prepare`` returned)."""
    return SACHERPolicy.from_artifact(context.artifact, context.env_name, context.device)

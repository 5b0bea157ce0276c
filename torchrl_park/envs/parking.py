"""ParkingEnv: the pymunk parking lot as a batched TorchRL ``EnvBase``.

Specs are declared up front in ``__init__`` with the batch dims in every shape, as TorchRL's own
custom envs do; ``_step``/``_reset``/``_set_seed`` are thin, and the physics lives in
``ParkingSimulator`` (NumPy + pymunk) so the gymnasium env shares it.

Actions outside [-1, 1] are clipped to the spec (documented behaviour, not an error); NaN/inf
or a wrongly shaped action raises ``ValueError`` naming the ``action`` key.

Seeding follows TorchRL and gymnasium: an env built without a seed draws fresh OS entropy, so
the workers of a ``ParallelEnv``/``SerialEnv`` or a multi-process collector get distinct lots;
an explicit ``seed`` (or ``set_seed``) makes every rollout bit-reproducible.
"""

from __future__ import annotations

import dataclasses
import operator

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_park import contract as K
from torchrl_park.envs.simulator import PARAM_NAMES, ParkingConfig, ParkingSimulator


def _check_seed(seed, name: str = "seed", allow_none: bool = True) -> int | None:
    """None (fresh entropy) or an int >= 0, refused in our words: NumPy's own message for a
    negative seed does not say which argument it was. ValueError for every bad seed, as
    HighwayParkingEnv and ParkingSimulator raise."""
    if seed is None and allow_none:
        return None
    allowed = "an int >= 0 or None" if allow_none else "an int >= 0"
    try:
        if isinstance(seed, bool):
            raise TypeError
        value = operator.index(seed)  # ints, NumPy ints, integer tensors; not floats or strings
    except TypeError:
        value = None
    if value is None or value < 0:
        raise ValueError(f"{name} must be {allowed}, got {seed!r}")
    return value


class ParkingEnv(EnvBase):
    """A 2-D parking lot with pymunk contact, speaking the torchrl_park key contract.

    Args:
        scenario: layout name (``empty``, ``perpendicular``, ``parallel``, ``pillars``); overrides
            ``config.scenario`` when given.
        batch_size: ``()`` for one env or ``(B,)`` for B independent sub-envs stepped together.
        seed: seeds every sub-env's own generator (same seed -> bit-identical rollouts); None,
            the default, draws fresh entropy, so separately built envs (the workers of a
            ``ParallelEnv``) get different lots. ``set_seed`` reseeds either way.
        device: where the output tensors live (the simulation runs on the CPU).
        config: the rest of the environment definition, see ``ParkingConfig``.
        **overrides: shortcuts for ``ParkingConfig`` fields, e.g. ``max_episode_steps=100``.

    Keys: see ``torchrl_park.contract``. ``is_success`` is the strict test of
    ``SuccessCriterion`` (whole footprint in the slot, heading error <= 10 deg, speed <= 0.2 m/s);
    ``crashed`` latches at the first contact of the episode.
    """

    batch_locked = True

    def __init__(self, scenario: str | None = None, batch_size=(), seed: int | None = None,
                 device="cpu", config: ParkingConfig | None = None, **overrides):
        seed = _check_seed(seed)
        if scenario is not None and not isinstance(scenario, str):
            hint = " (pass a ParkingConfig as config=...)" if isinstance(scenario, ParkingConfig) else ""
            raise TypeError(f"scenario must be a scenario name (str) or None, got {type(scenario).__name__}{hint}")
        if config is not None and not isinstance(config, ParkingConfig):
            raise TypeError(f"config must be a ParkingConfig or None, got {type(config).__name__}")
        config = config or ParkingConfig()
        if scenario is not None:
            overrides["scenario"] = scenario
        if overrides:
            allowed = [f.name for f in dataclasses.fields(ParkingConfig)]
            unknown = sorted(set(overrides) - set(allowed))
            if unknown:
                raise ValueError(f"unknown ParkingEnv option(s) {unknown}; allowed: {allowed}")
            config = dataclasses.replace(config, **overrides)
        batch_size = torch.Size(batch_size)
        if len(batch_size) > 1:
            raise ValueError(f"batch_size must be () or (B,), got {tuple(batch_size)}")
        super().__init__(device=device, batch_size=batch_size)
        self.config = config
        self.num_envs = batch_size.numel() if len(batch_size) else 1
        self.sim = ParkingSimulator(config, self.num_envs, seed)
        self._make_specs()
        self._seed = seed

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        b = self.batch_size
        m = self.sim.obstacle_rows
        state = Unbounded(shape=(*b, K.STATE_DIM), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device)
        observation = {
            K.OBSERVATION: state.clone(),
            K.DESIRED_GOAL: state.clone(),
            K.ACHIEVED_GOAL: state.clone(),
            K.GOAL_SLOT: Unbounded(shape=(*b, K.BOX_DIM), dtype=torch.float32, device=self.device),
            K.OBSTACLES: Unbounded(shape=(*b, m, K.BOX_DIM), dtype=torch.float32, device=self.device),
            K.OBSTACLES_MASK: Categorical(2, shape=(*b, m), dtype=torch.bool, device=self.device),
            K.IS_SUCCESS: flag.clone(),
            K.CRASHED: flag.clone(),
        }
        if self.config.range_sensor_rays:
            observation[K.RANGE] = Bounded(0.0, self.config.range_sensor_max,
                                           shape=(*b, self.config.range_sensor_rays),
                                           dtype=torch.float32, device=self.device)
        if self.config.expose_car:
            observation[K.CAR_PARAMS] = Unbounded(shape=(*b, len(PARAM_NAMES)), dtype=torch.float32,
                                                  device=self.device)
        self.observation_spec = Composite(observation, shape=b, device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*b, K.ACTION_DIM), dtype=torch.float32,
                                   device=self.device)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(),
                                   truncated=flag.clone(), shape=b, device=self.device)

    # ------------------------------------------------------------- interface
    def _set_seed(self, seed: int | None) -> None:
        seed = _check_seed(seed)
        self.sim.seed(seed)
        self._seed = seed

    def seed_sub_envs(self, seeds) -> None:
        """Seed each sub-env on its own: sub-env j then replays an unbatched env seeded ``seeds[j]``."""
        seeds = list(seeds)
        if len(seeds) != self.num_envs:
            raise ValueError(f"seeds has {len(seeds)} entries for {self.num_envs} sub-envs")
        self.sim.seed_sub_envs([_check_seed(s, f"seeds[{j}]", allow_none=False)
                                for j, s in enumerate(seeds)])

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy()
        self.sim.reset(mask)
        return self._observe(include_reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._validated_action(tensordict.get(K.ACTION))
        self.sim.step(action)
        return self._observe(include_reward=True)

    # ---------------------------------------------------------------- helpers
    def _validated_action(self, action: torch.Tensor | None) -> np.ndarray:
        expected = (*self.batch_size, K.ACTION_DIM)
        if action is None:
            raise ValueError(f"the input tensordict has no {K.ACTION!r} key (expected shape {expected})")
        if not isinstance(action, torch.Tensor) or not action.is_floating_point():
            raise TypeError(f"{K.ACTION!r} must be a floating-point tensor, got {getattr(action, 'dtype', type(action))}")
        if tuple(action.shape) != expected:
            raise ValueError(f"{K.ACTION!r} must have shape {expected} (acceleration, steering), got {tuple(action.shape)}")
        array = action.detach().cpu().numpy().reshape(self.num_envs, K.ACTION_DIM).astype(np.float64)
        if not np.isfinite(array).all():
            bad = np.flatnonzero(~np.isfinite(array).all(-1)).tolist()
            raise ValueError(f"{K.ACTION!r} contains NaN or inf (sub-env rows {bad}); actions must be finite")
        return np.minimum(np.maximum(array, -1.0), 1.0)  # clip to the spec

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        tensor = torch.from_numpy(np.ascontiguousarray(array))
        if tensor.dtype == torch.float64:
            tensor = tensor.to(torch.float32)
        return tensor.reshape(*self.batch_size, *array.shape[1:]).to(self.device)

    def _cache_episode_constants(self) -> None:
        """Obstacles, slot and goal change only at reset: convert them once per episode."""
        sim = self.sim
        self._constants = {
            K.DESIRED_GOAL: self._tensor(sim.desired_goal()),
            K.GOAL_SLOT: self._tensor(sim.goal_slot),
            K.OBSTACLES: self._tensor(sim.obstacles),
            K.OBSTACLES_MASK: self._tensor(sim.obstacles_mask),
        }

    def _observe(self, include_reward: bool) -> TensorDictBase:
        sim = self.sim
        if not include_reward:
            self._cache_episode_constants()
        terminated = sim.terminated()
        # Two conversions per step: one float block (state | reward), one bool block of flags.
        floats = np.empty((self.num_envs, K.STATE_DIM + 1))
        floats[:, : K.STATE_DIM] = sim._observation
        floats[:, K.STATE_DIM] = sim.reward() if include_reward else 0.0
        flags = np.stack([sim.success, sim.crashed, terminated, sim.truncated(terminated)], axis=-1)
        floats_t = self._tensor(floats)
        flags_t = self._tensor(flags)
        obs = floats_t[..., : K.STATE_DIM]
        terminated_t, truncated_t = flags_t[..., 2:3], flags_t[..., 3:4]
        out = {
            K.OBSERVATION: obs,
            K.ACHIEVED_GOAL: obs.clone(),
            **{k: v.clone() for k, v in self._constants.items()},
            K.IS_SUCCESS: flags_t[..., 0:1],
            K.CRASHED: flags_t[..., 1:2],
            "terminated": terminated_t,
            "truncated": truncated_t,
            "done": terminated_t | truncated_t,
        }
        if self.config.range_sensor_rays:
            out[K.RANGE] = self._tensor(sim.ranges())
        if self.config.expose_car:
            out[K.CAR_PARAMS] = self._tensor(np.stack([sim.params[name] for name in PARAM_NAMES], -1))
        if include_reward:
            out["reward"] = floats_t[..., K.STATE_DIM:]
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    # ------------------------------------------------------------ extras
    @property
    def dynamics_parameters(self) -> dict[str, torch.Tensor]:
        """The dynamics each sub-env runs this episode (differs from nominal under randomisation)."""
        return {k: torch.as_tensor(v.copy()).reshape(self.batch_size) for k, v in self.sim.params.items()}

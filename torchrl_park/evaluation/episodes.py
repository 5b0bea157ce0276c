"""Fixed, seeded evaluation episodes of a policy on ParkingEnv or HighwayParkingEnv.

Episode ``i`` of an evaluation with seed ``s`` always starts from the same lot and pose,
whatever the policy: the env (and any noise transform, which TorchRL's ``set_seed`` does not
reach) is reseeded with ``s + i`` right before that episode's reset.

Seeds. ``EVAL_SEED_BASE`` is where evaluation episodes start and ``TUNING_SEED_BASE`` where
tuning episodes (choosing planner settings, horizons, noise levels) start; every range (also
training data, calibration and the held-out model error) is in ``torchrl_park.evaluation.seeds``,
disjoint from the others, so nobody tunes or trains on the episodes the results table reports.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from tqdm.auto import tqdm

from torchrl_park.envs.registry import EnvSpec, spec_of_config
from torchrl_park.evaluation.metrics import EpisodeMetrics, episode_metrics
from torchrl_park.evaluation.rollouts import split_rollout
from torchrl_park.evaluation.seeds import EVAL_SEED_BASE, TUNING_SEED_BASE  # noqa: F401  (re-exported)

MAX_EPISODES = EVAL_SEED_BASE - TUNING_SEED_BASE
"""Tuning seeds + episode counts stay below this, so tuning never reaches the evaluation seeds."""
"""Tuning seeds + episode counts stay below this, so the two ranges never overlap."""


def base_env(env: EnvBase) -> EnvBase:
    """The innermost env under any ``TransformedEnv`` layers."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _config(env: EnvBase):
    """The ``config`` of the innermost env; of the sub-envs of a SerialEnv / ParallelEnv (which
    dispatch attribute reads to every sub-env) when they all share one."""
    config = getattr(base_env(env), "config", None)
    if isinstance(config, list):
        if not config or any(c != config[0] for c in config):
            raise ValueError("the sub-envs of this batched env have different configs")
        config = config[0]
    return config


def env_spec_of(env: EnvBase) -> EnvSpec:
    """The registry spec of a ParkingEnv / HighwayParkingEnv (possibly transformed or batched)."""
    config = _config(env)
    try:
        return spec_of_config(config)
    except TypeError:
        raise ValueError(f"cannot tell the decision period and episode limit of "
                         f"{type(base_env(env)).__name__}: it is not a ParkingEnv or HighwayParkingEnv "
                         "(pass max_steps, or wrap one of those)") from None


def env_dt(env: EnvBase) -> float:
    """Seconds per decision of a ParkingEnv / HighwayParkingEnv (possibly transformed or batched)."""
    return env_spec_of(env).dt


def episode_step_limit(env: EnvBase) -> int:
    """The env's own time limit in decisions (see ``EnvSpec.episode_limit``)."""
    return env_spec_of(env).episode_limit


def _transforms(env: EnvBase):
    while isinstance(env, TransformedEnv):
        transform = env.transform
        yield from (transform if hasattr(transform, "transforms") else [transform])
        env = env.base_env


def seed_episode(env: EnvBase, seed: int) -> None:
    """Seed the env and every transform that draws its own noise (``reseed``)."""
    env.set_seed(int(seed))
    for transform in _transforms(env):
        if hasattr(transform, "reseed"):
            transform.reseed(int(seed))


def seed_sub_envs(env: EnvBase, seeds) -> None:
    """Seed each sub-env of a batched env on its own (sub-env j gets ``seeds[j]``).

    Sub-env j then draws exactly what an unbatched ParkingEnv seeded with ``seeds[j]`` draws
    (``ParkingEnv.seed_sub_envs``), so an episode's lot does not depend on the batch size it ran in. Noise transforms are reseeded
    with ``seeds[0]``: their draws are shared by the batch, so they depend on the batch size.
    """
    inner = base_env(env)
    seeds = [int(s) for s in seeds]
    if hasattr(inner, "seed_sub_envs"):
        inner.seed_sub_envs(seeds)
    elif isinstance(inner, BatchedEnvBase):
        # SerialEnv / ParallelEnv chain set_seed's return value through their sub-envs;
        # HighwayParkingEnv returns seed + 1, so consecutive seeds land where they belong.
        if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
            raise ValueError(f"a SerialEnv/ParallelEnv batch needs consecutive seeds, got {seeds}")
        if inner.set_seed(seeds[0]) != seeds[0] + len(seeds):
            raise ValueError("the sub-envs of this batched env do not hand out consecutive seeds "
                             "(set_seed must return seed + 1, as HighwayParkingEnv's does)")
    else:
        raise ValueError(f"seed_sub_envs needs a batched ParkingEnv or a SerialEnv/ParallelEnv, "
                         f"got {type(inner).__name__}")
    for transform in _transforms(env):
        if hasattr(transform, "reseed"):
            transform.reseed(seeds[0])


def _act(policy, td: TensorDictBase, rows: torch.Tensor) -> TensorDictBase:
    """Run ``policy`` on the batch rows ``rows`` of ``td`` and write what it produced into
    ``td`` (zeros in the other rows, whose actions are never used)."""
    sub = policy(td[rows])
    before = set(td.keys(True, True))
    keys = (set(sub.keys(True, True)) - before) | (set(getattr(policy, "out_keys", ())) & set(sub.keys(True, True)))
    for key in keys:
        value = sub.get(key)
        if key in before:  # a fresh tensor: the carried one is shared with the last recorded step
            full = td.get(key).clone()
        else:
            full = torch.zeros((td.batch_size[0], *value.shape[1:]), dtype=value.dtype, device=value.device)
        full[rows.to(value.device)] = value
        td.set(key, full)
    return td


def _run_batch(env: EnvBase, policy, seeds: list[int], steps: int) -> list[TensorDictBase]:
    """One rollout of a batched env, cut into each row's first episode ``[T_j]``.

    Rows whose first episode has ended (and the filler rows of a short last batch) are no
    longer passed to the policy: a planner then plans only for the episodes still running (its
    carried state follows through ``keep_rows(index)``), so a batch costs what its live
    episodes cost, not ``B x`` its longest one. Finished rows keep stepping (auto-reset) with
    zero actions; those steps are cut away.
    """
    b = env.batch_size[0]
    seed_sub_envs(env, seeds + [seeds[-1] + 1 + k for k in range(b - len(seeds))])
    active = torch.zeros(b, dtype=torch.bool)
    active[: len(seeds)] = True
    rows = active.nonzero().squeeze(-1)
    frames = []
    with torch.no_grad():
        td = env.reset()
        for _ in range(steps):
            td = _act(policy, td, rows)
            td, next_td = env.step_and_maybe_reset(td)
            frames.append(td)
            done = td.get(("next", "done")).reshape(b, -1).any(-1).cpu()
            still = active & ~done
            if not bool(still.any()):
                break
            if not torch.equal(still, active):
                kept = still.nonzero().squeeze(-1)
                if callable(getattr(policy, "keep_rows", None)):
                    policy.keep_rows(torch.searchsorted(rows, kept))
                rows, active = kept, still
            td = next_td
    rollout = torch.stack(frames, dim=1)
    return [split_rollout(rollout[j], "first")[0] for j in range(len(seeds))]


def evaluate_policy(env_factory: Callable[[], EnvBase], policy, num_episodes: int, seed: int,
                    max_steps: int | None = None, progress: bool = True, logger=None,
                    ) -> tuple[list[EpisodeMetrics], list[TensorDictBase]]:
    """Run ``num_episodes`` seeded episodes (episode i: env seed ``seed + i``) of ``policy``.

    Args:
        env_factory: ``() -> EnvBase``: an unbatched ParkingEnv / HighwayParkingEnv, or a
            batched ParkingEnv ``(B,)`` or ``SerialEnv`` of HighwayParkingEnvs (B episodes at
            once, so a planner plans them in one vectorised call; episode i keeps its lot),
            possibly transformed; built once and closed at the end.
        policy: a TensorDict module writing ``action``; its ``reset()`` (planners' warm-start
            state), when it has one, is called before each episode.
        num_episodes: how many episodes.
        seed: env seed of episode 0 (use ``EVAL_SEED_BASE`` for reported numbers).
        max_steps: decisions per episode at most; None = the env's own limit. An episode cut
            by ``max_steps`` before any done counts as a timeout.
        progress: tqdm bar over episodes.
        logger: optional object with ``log_rollout(td, episode_index)`` (e.g. the Rerun
            ``RolloutLogger``); gets every episode's rollout with index ``i``.

    Returns:
        per-episode metrics and the ``[T]`` rollout TensorDicts, in episode order.
    """
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"num_episodes must be an int >= 1, got {num_episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int)
                                  or max_steps < 1):
        raise ValueError(f"max_steps must be None or an int >= 1, got {max_steps!r}")
    if logger is not None and not callable(getattr(logger, "log_rollout", None)):
        raise TypeError(f"logger must have a log_rollout(td, episode_index) method, got {type(logger).__name__}")
    env = env_factory()
    if not isinstance(env, EnvBase):
        raise TypeError(f"env_factory must return a TorchRL EnvBase, got {type(env).__name__}")
    try:
        if len(env.batch_size) > 1:
            raise ValueError(f"evaluate_policy needs an env with batch_size () or (B,), got "
                             f"{tuple(env.batch_size)}")
        batch = env.batch_size[0] if len(env.batch_size) else 0
        dt = env_dt(env)
        car_size = env_spec_of(env).car_size
        steps = max_steps if max_steps is not None else episode_step_limit(env)
        metrics, rollouts = [], []
        bar = tqdm(total=num_episodes, desc="episodes", disable=not progress, leave=False)
        for first in range(0, num_episodes, max(batch, 1)):
            if callable(getattr(policy, "reset", None)):
                policy.reset()
            if batch:
                seeds = list(range(seed + first, seed + min(first + batch, num_episodes)))
                episodes = _run_batch(env, policy, seeds, steps)
            else:
                seed_episode(env, seed + first)
                with torch.no_grad():
                    episodes = [env.rollout(steps, policy=policy, break_when_any_done=True,
                                            auto_reset=True)]
            for offset, rollout in enumerate(episodes):
                metrics.extend(episode_metrics(rollout, dt, car_size=car_size))
                rollouts.append(rollout)
                if logger is not None:
                    logger.log_rollout(rollout, episode_index=first + offset)
            bar.update(len(episodes))
        bar.close()
        return metrics, rollouts
    finally:
        env.close()

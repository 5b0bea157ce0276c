"""``sac+her``: SB3 SAC + HER trains on a tiny budget, caches its checkpoint, loads it without
unpickling, and runs as a contract policy through the evaluation harness.

Skipped when Stable-Baselines3 (the ``dev`` extra) is missing. Tiny nets and budgets: ~10 s on one core.
"""

from __future__ import annotations

import io
import json
import pickle
import zipfile

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from torchrl_park import contract as K  # noqa: E402
from torchrl_park.baselines import sac_her as S  # noqa: E402
from torchrl_park.envs.registry import env_spec  # noqa: E402
from torchrl_park.evaluation import catalogue  # noqa: E402, F401  (registers sac+her)
from torchrl_park.evaluation.episodes import evaluate_policy  # noqa: E402
from torchrl_park.evaluation.methods import METHODS, MethodContext  # noqa: E402
from torchrl_park.evaluation.seeds import (  # noqa: E402
    EVAL_SEED_BASE,
    RANGE_WIDTH,
    eval_seed,
    range_of,
    training_data_seed,
)

TINY = S.SACHERConfig(net_arch=(32, 32), batch_size=32)
TINY_UPDATES = 40


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """One quick prepare of ``sac+her`` on perpendicular with tiny nets, cached in a temp folder."""
    cache = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(S.CACHE_ENV_VAR, str(cache))
        mp.setattr(S, "CONFIG", TINY)
        mp.setattr(S, "QUICK_UPDATES", TINY_UPDATES)
        ctx = MethodContext(env=env_spec("perpendicular"), seed=0, quick=True)
        artifact = METHODS["sac+her"].prepare(ctx)
        yield ctx, artifact, mp


def test_tiny_training_writes_a_checkpoint_that_loads_and_acts(prepared):
    ctx, artifact, _ = prepared
    assert not artifact["reused"]
    assert artifact["steps"] == S.learning_starts("perpendicular", TINY) + TINY_UPDATES
    assert artifact["gradient_steps"] > 0 and artifact["train_seconds"] > 0
    assert open(artifact["path"], "rb").read() == artifact["checkpoint"]
    pickle.loads(pickle.dumps(artifact))  # crosses into worker processes
    policy = METHODS["sac+her"].build(MethodContext(env=ctx.env, seed=0, quick=True, artifact=artifact))
    seed = eval_seed(0)
    metrics, rollouts = evaluate_policy(env_spec("perpendicular").factory(seed=seed, batch_size=2),
                                        policy, 2, seed, max_steps=15, progress=False)
    assert len(metrics) == 2
    report = METHODS["sac+her"].report(MethodContext(env=ctx.env, seed=0, artifact=artifact), policy)
    assert report == {"train_env_steps": artifact["steps"], "train_seconds": artifact["train_seconds"]}
    for rollout in rollouts:
        action = rollout.get(K.ACTION)
        assert action.shape[-1] == 2 and torch.isfinite(action).all() and action.abs().max() <= 1.0
        assert torch.isfinite(rollout.get(K.PLANNING_MS)).all()


def test_second_prepare_reuses_the_checkpoint(prepared, monkeypatch):
    ctx, first, _ = prepared

    def no_training(*args, **kwargs):
        raise AssertionError("prepare retrained although the checkpoint is cached")

    monkeypatch.setattr(S, "train_sac_her", no_training)
    again = METHODS["sac+her"].prepare(ctx)
    assert again["reused"] and again["checkpoint"] == first["checkpoint"]
    assert again["train_seconds"] == first["train_seconds"]  # the record of the one training run


def test_policy_handles_unbatched_and_batched_rows(prepared):
    from torchrl_park.envs import ParkingEnv

    _, artifact, _ = prepared
    policy = S.SACHERPolicy.from_artifact(artifact, "perpendicular")
    one = policy(ParkingEnv("perpendicular", seed=5).reset())
    assert one.get(K.ACTION).shape == (2,) and one.get(K.PLANNING_MS).shape == (1,)
    batch = ParkingEnv("perpendicular", batch_size=(3,), seed=5).reset()
    out = policy(batch.clone())
    assert out.get(K.ACTION).shape == (3, 2)
    policy.reset()
    policy.keep_rows(torch.tensor([0, 2]))
    kept = policy(batch[torch.tensor([0, 2])].clone()).get(K.ACTION)
    assert torch.equal(kept, out.get(K.ACTION)[torch.tensor([0, 2])])  # stateless: rows are independent


def test_contract_keys_give_the_gym_envs_observation():
    """The policy's conversion matches what the training env itself observes on the same lot."""
    import gymnasium

    from torchrl_park.envs import ParkingEnv
    from torchrl_park.envs.gym_parking import ParkingGymEnv
    from torchrl_park.envs.highway import HighwayParkingEnv

    gym_obs, _ = ParkingGymEnv("perpendicular").reset(seed=11)
    ours = S.gym_observation(ParkingEnv("perpendicular", seed=11).reset(), "perpendicular")
    assert set(ours) == set(gym_obs)
    for key, value in gym_obs.items():
        assert ours[key][0].dtype == value.dtype and np.array_equal(ours[key][0], value), key
    hw_obs, _ = gymnasium.make("parking-v0", config=env_spec("parking-v0").config.to_highway()).reset(seed=11)
    ours = S.gym_observation(HighwayParkingEnv(seed=11).reset(), "parking-v0")
    assert set(ours) == set(hw_obs)
    for key, value in hw_obs.items():
        np.testing.assert_allclose(ours[key][0], value, atol=1e-6, err_msg=key)


def test_same_seed_same_model_and_obstacles_reach_the_replay_buffer():
    from torchrl_park.envs.gym_parking import ParkingGymEnv

    steps = S.learning_starts("perpendicular", TINY) + 10
    a, record = S.train_sac_her("perpendicular", 0, steps, TINY)
    b, _ = S.train_sac_her("perpendicular", 0, steps, TINY)
    for (name, x), y in zip(a.policy.state_dict().items(), b.policy.state_dict().values(), strict=True):
        assert torch.equal(x, y), name
    # HER's buffer keeps every Dict key: the first stored observation is the seeded lot's.
    first, _ = ParkingGymEnv("perpendicular").reset(seed=record["sb3_seed"])
    stored = a.replay_buffer.observations
    assert np.array_equal(stored["obstacles"][0, 0], first["obstacles"]) and first["obstacles"].any()
    assert np.array_equal(stored["obstacles_mask"][0, 0], first["obstacles_mask"])


def test_training_seeds_are_disjoint_from_evaluation_seeds():
    for seed in (0, 1, 99):
        assert range_of(training_data_seed(seed)) == "training"
        assert range_of(eval_seed(seed)) == "evaluation"
    evaluation = range(EVAL_SEED_BASE, EVAL_SEED_BASE + RANGE_WIDTH)
    assert training_data_seed(0) not in evaluation


def test_load_refuses_a_checkpoint_with_unknown_pickled_entries(prepared):
    _, artifact, _ = prepared
    source = zipfile.ZipFile(io.BytesIO(artifact["checkpoint"]))
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as target:
        for name in source.namelist():
            data = source.read(name)
            if name == "data":
                payload = json.loads(data)
                payload["surprise"] = {":serialized:": "gARLAS4="}
                data = json.dumps(payload).encode()
            target.writestr(name, data)
    with pytest.raises(ValueError, match="surprise"):
        S.load_checkpoint(buffer.getvalue(), "perpendicular")
    with pytest.raises(ValueError, match="parallel"):
        S.load_checkpoint(artifact["checkpoint"], "parallel")  # trained on perpendicular


@pytest.mark.parametrize("call, option", [
    (lambda: S.train_sac_her("nope", 0, 10, TINY), "env"),
    (lambda: S.default_steps("parking-v1"), "env"),
    (lambda: S.train_sac_her("perpendicular", 0, 0, TINY), "steps"),
    (lambda: S.train_sac_her("perpendicular", 0, -5, TINY), "steps"),
    (lambda: S.train_sac_her("perpendicular", -1, 10, TINY), "training seed"),
    (lambda: S.SACHERConfig(batch_size=0), "batch_size"),
    (lambda: S.SACHERConfig(gamma=1.5), "gamma"),
    (lambda: S.SACHERConfig(goal_selection_strategy="past"), "goal_selection_strategy"),
])
def test_bad_input_names_the_option(call, option):
    with pytest.raises(ValueError, match=option):
        call()


def test_registered_with_its_extra_and_quick_budget():
    method = METHODS["sac+her"]
    assert method.requires == ("stable_baselines3",) and method.extra == "dev"
    assert method.supports("parking") and method.supports("highway")
    assert S.default_steps("perpendicular") == S.DEFAULT_STEPS == 50_000
    assert S.default_steps("parking-v0") == S.HIGHWAY_STEPS
    assert S.default_steps("perpendicular", quick=True) <= 1_000
    assert S.default_steps("parking-v0", quick=True) <= 1_000

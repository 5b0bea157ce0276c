"""The gymnasium env (``Parking-v0``): checkers, one reward computation, HER, a torch-free import."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

from torchrl_park.envs.gym_parking import ParkingGymEnv, goal_reward
from torchrl_park.envs.scenarios import SCENARIOS
from torchrl_park.envs.simulator import RewardConfig

ENV_ID = "torchrl_park.envs:Parking-v0"
FULL_THROTTLE = np.array([1.0, 0.0], dtype=np.float32)


def _drive_until_crash(env, seed: int, max_steps: int = 300, extra: int = 5):
    """Full throttle straight ahead until ``extra`` steps after the first contact."""
    obs, info = env.reset(seed=seed)
    steps, after = [], None
    for _ in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(FULL_THROTTLE)
        steps.append((obs, reward, info))
        if info["crashed"]:
            after = extra if after is None else after - 1
            if after == 0 or terminated:
                break
        if truncated:
            break
    assert steps[-1][2]["crashed"], "the car was meant to hit a wall"
    return steps


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_gymnasium_checker_every_scenario(scenario):
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make(ENV_ID, scenario=scenario).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_sb3_check_env_every_scenario_and_seed(scenario):
    env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gym.make(ENV_ID, scenario=scenario)
    for seed in (0, 1, 7):
        env.reset(seed=seed)  # check_env's own reset() then continues from this seed's stream
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # SB3's checker reads env.compute_reward, which gymnasium >= 1.0 wrappers no longer
            # forward; HER goes through get_wrapper_attr and works on the wrapped env.
            env_checker.check_env(env.unwrapped)
        # The (M, 6) obstacle rows draw SB3's "unconventional shape" note (its MultiInputPolicy
        # flattens them); anything else is a finding.
        others = [str(w.message) for w in caught if "unconventional shape" not in str(w.message)]
        assert not others


@pytest.mark.parametrize("scenario", ["empty", "perpendicular"])
def test_step_reward_is_compute_reward_single_and_batched_crash_included(scenario):
    env = gym.make(ENV_ID, scenario=scenario, terminate_on_collision=False)
    steps = _drive_until_crash(env, seed=3)
    inner = env.unwrapped
    achieved = np.stack([obs["achieved_goal"] for obs, _, _ in steps])
    desired = np.stack([obs["desired_goal"] for obs, _, _ in steps])
    infos = np.array([info for _, _, info in steps])
    rewards = np.array([reward for _, reward, _ in steps])
    for (obs, reward, info) in steps:
        assert reward == inner.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
    batched = inner.compute_reward(achieved, desired, infos)
    assert batched.shape == (len(steps),)
    assert np.array_equal(batched, rewards)  # bit for bit, not allclose
    crashed = np.array([info["crashed"] for info in infos])
    assert crashed.any() and not crashed.all()
    penalty = inner.config.reward.collision_penalty
    assert (rewards[crashed] < -penalty).all() and (rewards[~crashed] > -penalty).all()
    # A list of infos and a dict of arrays mean the same batch.
    assert np.array_equal(inner.compute_reward(achieved, desired, list(infos)), rewards)
    assert np.array_equal(inner.compute_reward(achieved, desired, {"crashed": crashed}), rewards)
    # HER relabelling: the achieved goal as the goal still pays for the crash, and only for it.
    relabelled = inner.compute_reward(achieved, achieved, infos)
    assert np.array_equal(relabelled, np.where(crashed, -penalty, 0.0))


def test_step_reward_matches_the_simulator_float64_reward():
    env = gym.make(ENV_ID, scenario="pillars", terminate_on_collision=False)
    sim = env.unwrapped.sim
    env.reset(seed=4)
    for _ in range(60):
        _, reward, _, _, _ = env.step(FULL_THROTTLE)
        # the float32 observation moves the reward by ~1e-8 from the float64 state's
        assert abs(reward - float(sim.reward()[0])) < 1e-6


@pytest.mark.parametrize("power", [0.5, 0.7, 1.0, 2.0])
def test_vectorised_reward_equals_single_calls_bit_for_bit(power):
    cfg = RewardConfig(power=power)
    rng = np.random.default_rng(0)
    achieved = rng.normal(0, 10, size=(257, 6)).astype(np.float32)
    desired = rng.normal(0, 10, size=(257, 6)).astype(np.float32)
    crashed = rng.random(257) < 0.3
    batched = goal_reward(achieved, desired, crashed, cfg)
    singles = np.array([goal_reward(a, d, c, cfg) for a, d, c in zip(achieved, desired, crashed, strict=True)])
    assert np.array_equal(batched, singles)
    # a strided view (every other row) and a 2-D batch give the same numbers as well
    assert np.array_equal(goal_reward(achieved[::2], desired[::2], crashed[::2], cfg), singles[::2])
    square = goal_reward(achieved[:256].reshape(16, 16, 6), desired[:256].reshape(16, 16, 6),
                         crashed[:256].reshape(16, 16), cfg)
    assert np.array_equal(square.reshape(-1), singles[:256])
    expected = -(np.abs(achieved.astype(np.float64) - desired) @ np.asarray(cfg.weights)) ** power
    assert np.allclose(batched, expected - cfg.collision_penalty * crashed, rtol=1e-12)


def test_compute_reward_rejects_info_without_crashed_and_bad_shapes():
    env = ParkingGymEnv("empty")
    obs, info = env.reset(seed=0)
    with pytest.raises(ValueError, match="crashed.*copy_info_dict"):
        env.compute_reward(obs["achieved_goal"], obs["desired_goal"], {})
    with pytest.raises(ValueError, match="crashed"):
        env.compute_reward(np.stack([obs["achieved_goal"]] * 2), np.stack([obs["desired_goal"]] * 2),
                           np.array([{}, {}]))
    with pytest.raises(TypeError, match="info"):
        env.compute_reward(obs["achieved_goal"], obs["desired_goal"], None)
    with pytest.raises(ValueError, match=r"\[\.\.\., 6\]"):
        env.compute_reward(obs["achieved_goal"][:4], obs["desired_goal"][:4], info)


def test_her_relabelled_rewards_see_the_crash():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = DummyVecEnv([lambda: gym.make(ENV_ID, scenario="empty", terminate_on_collision=False,
                                        max_episode_steps=120)])
    buffer = HerReplayBuffer(400, vec.observation_space, vec.action_space, env=vec,
                             copy_info_dict=True, n_sampled_goal=4, device="cpu")
    vec.seed(5)
    obs = vec.reset()
    crashed_of = {}  # next achieved goal -> that transition's crashed flag
    for _ in range(240):
        next_obs, reward, done, infos = vec.step(FULL_THROTTLE[None])
        real_next = infos[0].get("terminal_observation", {k: v[0] for k, v in next_obs.items()})
        crashed_of[real_next["achieved_goal"].tobytes()] = infos[0]["crashed"]
        buffer.add(obs, {k: v[None] for k, v in real_next.items()} if done[0] else next_obs,
                   FULL_THROTTLE[None], reward, done, infos)
        obs = next_obs
    assert any(crashed_of.values())
    sample = buffer.sample(512)
    next_achieved = sample.next_observations["achieved_goal"].numpy()
    desired = sample.observations["desired_goal"].numpy()
    crashed = np.array([crashed_of[a.tobytes()] for a in next_achieved])
    expected = goal_reward(next_achieved, desired, crashed, RewardConfig()).astype(np.float32)
    assert np.array_equal(sample.rewards.numpy()[:, 0], expected)
    assert crashed.any() and (sample.rewards.numpy()[crashed] <= -RewardConfig().collision_penalty).all()


def test_gymnasium_env_is_seeded_and_rejects_bad_input():
    env = gym.make(ENV_ID, scenario="pillars")
    obs_a, _ = env.reset(seed=5)
    obs_b, _ = env.reset(seed=5)
    assert all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_a)
    obs_c, _ = env.reset(seed=6)
    assert not all(np.array_equal(obs_a[k], obs_c[k]) for k in obs_a)
    _, reward, terminated, truncated, info = env.step(np.array([0.5, 0.1], dtype=np.float32))
    assert set(info) >= {"is_success", "crashed"} and np.isfinite(reward)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="unknown Parking-v0 option.*allowed.*max_episode_steps"):
        gym.make(ENV_ID, scenario="empty", max_steps=3)
    with pytest.raises(ValueError, match="allowed.*empty.*parallel.*perpendicular.*pillars"):
        gym.make(ENV_ID, scenario="garage")


_IMPORT_PROBE = """
import json, multiprocessing, sys
import gymnasium as gym
env = gym.make("torchrl_park.envs:Parking-v0", scenario="perpendicular")
env.reset(seed=0)
env.step(env.action_space.sample())
heavy = sorted(m for m in ("torch", "torchrl", "tensordict") if m in sys.modules)
start = multiprocessing.get_start_method(allow_none=True)
import torchrl_park.envs as envs
listed = "ParkingEnv" in dir(envs) and "HighwayParkingEnv" in dir(envs)
still_light = "torch" not in sys.modules
parking_env = envs.ParkingEnv  # the lazy attribute imports the TorchRL env on first use
print(json.dumps({"heavy": heavy, "start": start, "listed": listed, "still_light": still_light,
                  "lazy": parking_env.__module__, "torch_after": "torch" in sys.modules}))
"""


def test_gymnasium_path_imports_neither_torch_nor_torchrl():
    out = subprocess.run([sys.executable, "-c", _IMPORT_PROBE], capture_output=True, text=True,
                         check=True, timeout=120)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["heavy"] == []
    assert result["start"] is None  # nothing switched multiprocessing to spawn
    assert result["listed"] and result["still_light"]
    assert result["lazy"] == "torchrl_park.envs.parking" and result["torch_after"]


_ASYNC_SCRIPT = """
import gymnasium as gym
envs = gym.make_vec("torchrl_park.envs:Parking-v0", num_envs=2, vectorization_mode="async")
obs, _ = envs.reset(seed=0)
envs.step(envs.action_space.sample())
envs.close()
print("ok", obs["observation"].shape)
"""


def test_async_vector_env_runs_from_a_script_without_a_main_guard(tmp_path):
    """With TorchRL imported the start method was spawn, and this script died bootstrapping."""
    script = tmp_path / "no_main_guard.py"
    script.write_text(_ASYNC_SCRIPT)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok (2, 6)")


@pytest.mark.slow
def test_sb3_sac_with_her_learns_a_few_steps():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make(ENV_ID, scenario="empty", max_episode_steps=50)
    model = sb3.SAC("MultiInputPolicy", env, replay_buffer_class=sb3.HerReplayBuffer,
                    replay_buffer_kwargs={"copy_info_dict": True}, learning_starts=100,
                    batch_size=32, policy_kwargs={"net_arch": [16]}, seed=0)
    model.learn(300)
    sample = model.replay_buffer.sample(64)
    assert np.isfinite(sample.rewards.numpy()).all()

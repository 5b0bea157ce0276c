"""Env steps per second: highway-env ``parking-v0`` (the anchor) vs ParkingEnv, one process.

Random policy for both; ParkingEnv runs the ``perpendicular`` scenario at B=1 and B=64 and
counts every sub-env step. Episodes reset when done (TorchRL rollout with auto-reset for ours,
``reset()`` on termination for highway-env), so reset cost is included for both. highway-env is
measured before and after ours and the faster of the two runs is used for the ratios
(conservative on a shared machine). A no-op TorchRL env with ParkingEnv's specs shows the
framework's own per-step cost, the ceiling for any env with these keys.

    python benchmarks/env_throughput.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import time
import warnings


def highway_steps_per_second(seconds: float) -> float:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers parking-v0)

    env = gym.make("parking-v0")
    env.reset(seed=0)
    env.action_space.seed(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def rollout_steps_per_second(env, batch: int, seconds: float) -> float:
    import torch

    torch.manual_seed(0)
    env.rollout(10, break_when_any_done=False)  # warm-up
    chunk = 100
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.rollout(chunk, break_when_any_done=False)
        steps += chunk * batch
    return steps / (time.perf_counter() - start)


def noop_env_like(env):
    """A TorchRL env with ``env``'s specs whose step only returns a stored tensordict."""
    from torchrl.envs import EnvBase

    class NoOp(EnvBase):
        batch_locked = True

        def __init__(self):
            super().__init__(batch_size=env.batch_size)
            self.observation_spec = env.observation_spec.clone()
            self.action_spec = env.action_spec.clone()
            self.reward_spec = env.reward_spec.clone()
            self.done_spec = env.done_spec.clone()
            self._reset_td = env.reset()
            self._step_td = env.rand_step(self._reset_td.clone())["next"]

        def _reset(self, tensordict):
            return self._reset_td.clone()

        def _step(self, tensordict):
            return self._step_td.clone()

        def _set_seed(self, seed):
            pass

    return NoOp()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="time per measurement")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    from torchrl_park.envs import ParkingEnv

    before = highway_steps_per_second(args.seconds)
    ours = {}
    for batch in (1, 64):
        env = ParkingEnv("perpendicular", batch_size=(batch,) if batch > 1 else (), seed=0)
        ours[batch] = rollout_steps_per_second(env, batch, args.seconds)
    noop = rollout_steps_per_second(noop_env_like(ParkingEnv("perpendicular", seed=0)), 1, args.seconds)
    after = highway_steps_per_second(args.seconds)
    highway = max(before, after)
    print(f"highway-env parking-v0 (random policy): {before:9.0f} / {after:.0f} steps/s (before / after)")
    print(f"no-op TorchRL env, ParkingEnv specs B=1: {noop:9.0f} steps/s  ratio {noop / highway:7.1f}x"
          "  (framework ceiling)")
    targets = {1: 30, 64: 200}
    for batch, rate in ours.items():
        ratio = rate / highway
        verdict = "meets" if ratio >= targets[batch] else "MISSES"
        print(f"ParkingEnv perpendicular B={batch:<3d}        : {rate:9.0f} steps/s  ratio {ratio:7.1f}x"
              f"  (target >= {targets[batch]}x: {verdict})")


if __name__ == "__main__":
    main()

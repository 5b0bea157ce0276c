"""Steps per second: raw gymnasium ``parking-v0`` vs HighwayParkingEnv (fast observation path).

Random policy, one process, resets on episode end. Prints both rates and their ratio, for an
empty lot and for one with parked cars (whose simulation, not the observation, dominates).
Run: ``python benchmarks/highway_observation.py [--steps 600]``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import highway_env  # noqa: F401
import numpy as np
import torch

from torchrl_park.envs.highway import HighwayParkingEnv


def raw_steps_per_s(config: dict, steps: int, seed: int) -> float:
    env = gymnasium.make("parking-v0", config=config)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def adapter_steps_per_s(config: dict, steps: int, seed: int, fast: bool) -> float:
    env = HighwayParkingEnv(config, seed=seed, fast_observation=fast)
    torch.manual_seed(seed)
    env.rollout(5)  # warm-up (first-call allocations)
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="steps per measurement")
    parser.add_argument("--seed", type=int, default=0, help="env and action seed")
    args = parser.parse_args()
    for vehicles in (0, 10):
        config = {"vehicles_count": vehicles}
        raw = raw_steps_per_s(config, args.steps, args.seed)
        slow = adapter_steps_per_s(config, args.steps, args.seed, fast=False)
        fast = adapter_steps_per_s(config, args.steps, args.seed, fast=True)
        print(f"vehicles_count={vehicles:2d}: raw gymnasium parking-v0 {raw:7.1f} steps/s | "
              f"HighwayParkingEnv fast {fast:7.1f} steps/s | ratio fast/raw {fast / raw:.2f}x "
              f"(adapter via gym step: {slow:.1f} steps/s)")


if __name__ == "__main__":
    main()

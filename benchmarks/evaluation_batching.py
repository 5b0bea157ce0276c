"""Evaluation wall time: one episode at a time vs B episodes in one batched ParkingEnv.

    python benchmarks/evaluation_batching.py [--episodes 8] [--batch 8] [--max-steps 40]

Anchor: ``evaluate_policy`` on an unbatched env (episode by episode). Candidate: the same
episodes (same lots, checked) in a ParkingEnv of ``--batch`` sub-envs, where the planner plans
every episode in one vectorised call. Policy: nominal CEM (``CEMConfig.improved``) on the exact
kinematic bicycle (the oracle model), torch with one thread as in the benchmark workers.
"""

from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=40)
    parser.add_argument("--scenario", default="perpendicular")
    args = parser.parse_args()
    torch.set_num_threads(1)

    from torchrl_park.envs.registry import env_spec
    from torchrl_park.evaluation.episodes import EVAL_SEED_BASE, evaluate_policy
    from torchrl_park.models.bicycle import KinematicBicycleModel
    from torchrl_park.planning.cem import CEMConfig, CEMPlanner

    spec = env_spec(args.scenario, max_episode_steps=args.max_steps)
    timings, lots = {}, {}
    for name, batch in (("one at a time", 0), (f"batched B={args.batch}", args.batch)):
        planner = CEMPlanner(KinematicBicycleModel(), CEMConfig.improved(seed=0))
        start = time.perf_counter()
        metrics, rollouts = evaluate_policy(spec.factory(batch_size=batch),
                                            planner, args.episodes, EVAL_SEED_BASE, progress=False)
        timings[name] = time.perf_counter() - start
        lots[name] = [r["obstacles"][0] for r in rollouts]
        steps = sum(m.steps for m in metrics)
        print(f"{name:>16}: {timings[name]:.2f} s for {args.episodes} episodes, {steps} decisions "
              f"({steps / timings[name]:.0f} decisions/s)")
    same = all(torch.equal(a, b) for a, b in zip(*lots.values(), strict=True))
    anchor, candidate = timings.values()
    print(f"speed-up batched vs one at a time: {anchor / candidate:.2f}x (same lots: {same})")


if __name__ == "__main__":
    main()

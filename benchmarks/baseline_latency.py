"""Per-decision latency of the baselines users pick instead, beside the main job's planner.

Every policy is the catalogue's (``recipes/benchmark.py`` builds the same: ``prepare_job`` +
``build_job_policy``) and decides for one ParkingEnv lot at a time, in one process, on the same
tuning-range lots (env seeds ``TUNING_SEED_BASE + r``, never evaluation episodes). Each round
runs one short episode per method, methods in turn, so a burst of load from another process
hits every row alike; the ratio to the main job's planner (``adaptive+robust/half-radius``) is the number
that survives a loaded machine. What each row's budget is:

* ``rs+tracker`` -- RRT* over Reeds-Shepp curves gets ``ReedsSheppConfig.planning_time`` (1 s)
  per (re)plan, the first decision of an episode and every decision that deviates beyond the
  replanning threshold; between replans the pure-pursuit tracker decides in about a millisecond;
* ``nmpc`` -- IPOPT with ``NMPCConfig.cold_cpu_time`` (1 s) for an episode's first decision and
  ``max_cpu_time`` (0.2 s) warm started after it;
* ``sac+her`` -- one actor forward (trained here for the quick budget only: latency does not
  depend on the weights, and the quick checkpoint goes to a temporary cache);
* ``adaptive+robust/half-radius`` -- online update + CEM (no budget: it runs its iterations).

    python benchmarks/baseline_latency.py                      # 3 rounds x 20 decisions
    python benchmarks/baseline_latency.py --rounds 5 --decisions 30 --scenario parallel

Reported per method: the first decision of the episode (a plan from scratch / a cold start),
and the median, 95th percentile and max of the later ones, in ms of wall time (``planning_ms``,
what the harness's "ms / decision" column averages).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile

import torch

MAIN = "adaptive+robust/half-radius"
METHODS = (MAIN, "rs+tracker", "nmpc", "sac+her")


def quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="perpendicular", help="ParkingEnv scenario")
    parser.add_argument("--rounds", type=int, default=3, help="episodes per method (one lot each)")
    parser.add_argument("--decisions", type=int, default=20, help="decisions per episode")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the recipes' default is 1)")
    args = parser.parse_args()
    if args.rounds < 1 or args.decisions < 2:
        parser.error("--rounds must be >= 1 and --decisions >= 2")
    torch.set_num_threads(args.threads)
    os.environ.setdefault("TORCHRL_PARK_CACHE", tempfile.mkdtemp(prefix="baseline-latency-"))

    import torchrl_park.evaluation.catalogue  # noqa: F401  (registers the methods)
    from torchrl_park.envs.registry import NOMINAL
    from torchrl_park.evaluation.episodes import evaluate_policy
    from torchrl_park.evaluation.methods import METHODS as CATALOGUE
    from torchrl_park.evaluation.runner import Job, build_job_policy, prepare_job
    from torchrl_park.evaluation.seeds import TUNING_SEED_BASE

    policies = {}
    for name in METHODS:
        method = CATALOGUE[name]
        if method.missing():
            print(f"  {name}: skipped (needs {', '.join(method.missing())}: pip install -e \".[{method.extra}]\")")
            continue
        quick = name == "sac+her"  # latency only; the quick budget keeps the training short
        job = Job(method, args.scenario, 0, NOMINAL, num_episodes=1, eval_seed=TUNING_SEED_BASE, quick=quick)
        if method.prepare is not None:
            job = dataclasses.replace(job, artifact=prepare_job(job))
        _, policy = build_job_policy(job)
        policies[name] = (job, policy)

    first = {name: [] for name in policies}
    later = {name: [] for name in policies}
    for r in range(args.rounds):
        for name, (job, policy) in policies.items():
            factory = job.eval_env_factory()
            _, rollouts = evaluate_policy(factory, policy, 1, TUNING_SEED_BASE + r, max_steps=args.decisions,
                                          progress=False)
            ms = rollouts[0]["planning_ms"].reshape(-1).tolist()
            first[name].append(ms[0])
            later[name].extend(ms[1:])

    print(f"one {args.scenario} lot, {args.rounds} rounds x {args.decisions} decisions, "
          f"threads={torch.get_num_threads()}, wall ms per decision (planning_ms)")
    main_median = statistics.median(later[MAIN]) if MAIN in later else float("nan")
    for name in policies:
        values = later[name]
        median = statistics.median(values)
        print(f"  {name:28s} first decision (median of {args.rounds}) {statistics.median(first[name]):8.1f}   "
              f"later: median {median:7.1f}  p95 {quantile(values, 0.95):7.1f}  max {max(values):7.1f}   "
              f"median / {MAIN} {median / main_median:6.3f}")


if __name__ == "__main__":
    main()

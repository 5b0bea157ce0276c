"""The main job's decision with 1 vs 2 CPU threads: the evidence for the recipes' thread default.

Each thread count runs in its own process with ``OMP_NUM_THREADS``/``MKL_NUM_THREADS`` set
before torch loads (``torch.set_num_threads`` alone does not reach MKL's vector math), timing
the main job's planner on one perpendicular lot: ``adaptive+robust/half-radius`` (the default
since 0.7: online update + CEM over five cars of the grey-box set, its prior fitted as the
benchmark fits it; ``adaptive+robust``, the full radius, does the same arithmetic) or, with
``--method ensemble+robust``, the default before it (a 5-member
physics-prior set, worst-case CEM; untrained weights, the same arithmetic per decision). The
processes alternate, so a machine whose load changes during the run affects both; run it once
idle and once with other work on the cores.

    python benchmarks/threads.py                 # 1 vs 2 threads, 3 alternating rounds
    python benchmarks/threads.py --rounds 5 --decisions 10 --method ensemble+robust
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys


def child(decisions: int, method: str) -> None:
    import time

    import torch

    from torchrl_park.envs.registry import NOMINAL, env_spec
    from torchrl_park.evaluation import catalogue  # noqa: F401  (registers the methods)
    from torchrl_park.evaluation.experiment import build_policy
    from torchrl_park.evaluation.methods import METHODS
    from torchrl_park.evaluation.runner import Job, build_job_policy, prepare_job
    from torchrl_park.evaluation.seeds import TUNING_SEED_BASE

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    env = env_spec("perpendicular")
    spec = METHODS[method].experiment
    if spec is not None:  # untrained weights: the same arithmetic per decision as the fitted set
        planner = build_policy(spec, env, seed=0, artifact=_untrained(spec, env))
    else:
        job = Job(METHODS[method], "perpendicular", 0, NOMINAL, num_episodes=1, eval_seed=TUNING_SEED_BASE)
        _, planner = build_job_policy(dataclasses.replace(job, artifact=prepare_job(job)))
    td = env.make(seed=1).reset()
    planner(td.clone())  # cost-to-go table and warm-up
    times = []
    for _ in range(decisions):
        start = time.perf_counter()
        planner(td.clone())
        times.append((time.perf_counter() - start) * 1e3)
    times.sort()
    print(json.dumps({"median_ms": times[len(times) // 2], "min_ms": times[0]}))


def _untrained(spec, env) -> dict:
    from torchrl_park.evaluation.experiment import new_model

    model = new_model(spec, env, 0)
    return {"state_dict": model.state_dict(), "state_epsilon": [0.0] * 6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--decisions", type=int, default=6)
    parser.add_argument("--method", default="adaptive+robust/half-radius",
                        choices=("adaptive+robust/half-radius", "adaptive+robust", "ensemble+robust"))
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.decisions, args.method)
        return
    results: dict[int, list[float]] = {t: [] for t in args.threads}
    for _ in range(args.rounds):
        for threads in args.threads:
            env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
            out = subprocess.run([sys.executable, __file__, "--child", "--decisions", str(args.decisions),
                                  "--method", args.method],
                                 env=env, capture_output=True, text=True, check=True)
            results[threads].append(json.loads(out.stdout.strip().splitlines()[-1])["median_ms"])
    load = os.getloadavg()[0]
    print(f"main job decision ({args.method}, one perpendicular lot), load average {load:.1f} "
          f"on {os.cpu_count()} cores, median over {args.rounds} alternating rounds:")
    base = sorted(results[args.threads[0]])[args.rounds // 2]
    for threads, values in results.items():
        median = sorted(values)[args.rounds // 2]
        print(f"  {threads} thread(s): {median:8.1f} ms/decision   ratio to {args.threads[0]} thread: "
              f"{median / base:.2f}   (rounds: {', '.join(f'{v:.0f}' for v in values)})")


if __name__ == "__main__":
    main()

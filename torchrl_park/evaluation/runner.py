"""The benchmark job grid (method, env, training seed, perturbation) and its backends.

A ``Job`` is a picklable spec; ``run_job`` seeds itself from the spec alone, builds the
method's policy, and evaluates it on the fixed evaluation episodes of its (perturbed) env.
``run_jobs`` fans jobs out over a local process pool (default), Ray (``backend="ray"``, when
the optional ``ray`` extra is installed: a local Ray, or an existing cluster with
``ray_address``) or runs them in this process (``"serial"``). Every worker runs torch with one
thread (the serial backend too, for the duration of a job), so the numbers are identical
whichever backend ran them; results come back sorted by job key.

Methods with a ``prepare`` step (data collection + model fitting) get it run once per
(method, env, training seed) in a first phase on the same backend; its artifact is handed to
every perturbation job of that triple.

On a Ray cluster the workers must be able to import ``torchrl_park`` (install it on the nodes
or pass a ``runtime_env`` through ``ray.init`` yourself before calling ``run_jobs``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from torchrl_park.envs.registry import ENV_NAMES, NOMINAL, EnvFactory, Perturbation, env_spec
from torchrl_park.evaluation.episodes import EVAL_SEED_BASE, evaluate_policy
from torchrl_park.evaluation.methods import Method, MethodContext
from torchrl_park.evaluation.metrics import TIMING_FIELDS, EpisodeMetrics, summarize
from torchrl_park.evaluation.seeds import eval_seed
from torchrl_park.seeding import seed_everything, stable_seed

BACKENDS = ("process", "ray", "serial")


@dataclass(frozen=True)
class Job:
    """One cell of the grid: evaluate ``method`` trained with ``seed`` on ``env`` under ``perturbation``."""

    method: Method
    """What to evaluate (pickled by reference to its module-level functions)."""
    env: str
    """One of ``ENV_NAMES``."""
    seed: int
    """Training seed (data, model init, and planner sampling unless ``planner_seed`` is set)."""
    perturbation: Perturbation = NOMINAL
    """Evaluation-time change of the env."""
    num_episodes: int = 10
    """Evaluation episodes; episode i uses env seed ``eval_seed + i`` in every job."""
    eval_seed: int = EVAL_SEED_BASE
    """First evaluation env seed (keep tuning runs on ``TUNING_SEED_BASE``)."""
    max_steps: int | None = None
    """Decisions per episode at most (None = the env's limit)."""
    quick: bool = False
    """Passed to the method as ``MethodContext.quick``."""
    keep_trajectories: int = 0
    """How many episodes to return as figure-ready dicts (paths, lot)."""
    episodes_per_batch: int = 1
    """Episodes run side by side in one batched env (a ParkingEnv of B lots, or a SerialEnv of
    highway-env envs): planners plan them in one vectorised call, and only for the episodes
    still running. Lots do not depend on it; a policy's random draws do."""
    device: str = "cpu"
    """Where the method's models and planners run."""
    compile: bool = False
    """Run the planner's rollouts through ``torch.compile`` (``planning.compiled``; methods
    without a model rollout ignore it)."""
    planner_seed: int | None = None
    """Seed of the policy's own sampling instead of the training seed (``MethodContext.planner_seed``;
    None: the training seed). The prepare phase and the episodes do not change with it."""
    artifact: Any = field(default=None, compare=False, repr=False)
    """Filled by the prepare phase of ``run_jobs``."""

    def __post_init__(self):
        if not isinstance(self.method, Method):
            raise TypeError(f"Job.method must be a Method, got {type(self.method).__name__}")
        if self.env not in ENV_NAMES:
            raise ValueError(f"unknown env {self.env!r}; allowed: {list(ENV_NAMES)}")
        if not isinstance(self.perturbation, Perturbation):
            raise TypeError(f"Job.perturbation must be a Perturbation, got {type(self.perturbation).__name__}")
        for name in ("seed", "num_episodes", "eval_seed", "keep_trajectories", "episodes_per_batch"):
            value = getattr(self, name)
            least = 1 if name in ("num_episodes", "episodes_per_batch") else 0
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"Job.{name} must be an int >= {least}, got {value!r}")

        if not isinstance(self.compile, bool):
            raise TypeError(f"Job.compile must be a bool, got {type(self.compile).__name__}")
        for name, least in (("planner_seed", 0), ("max_steps", 1)):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < least):
                raise ValueError(f"Job.{name} must be None or an int >= {least}, got {value!r}")

    @property
    def key(self) -> tuple[str, str, int, str]:
        return (self.method.name, self.env, self.seed, self.perturbation.name)

    @property
    def prepare_key(self) -> tuple[str, str, int]:
        return (self.method.name, self.env, self.seed)

    def context(self, artifact: Any = None, with_eval_env: bool = False) -> MethodContext:
        spec = env_spec(self.env, self.max_steps)
        return MethodContext(
            env=spec, seed=self.seed, experiment=self.method.experiment, quick=self.quick,
            device=self.device, compile=self.compile, artifact=artifact, planner_seed=self.planner_seed,
            eval_env_factory=spec.factory(self.perturbation) if with_eval_env else None)

    def eval_env_factory(self) -> EnvFactory:
        """The evaluation env: the perturbed env (with the method's ``env_changes``),
        ``episodes_per_batch`` lots side by side."""
        batch = self.episodes_per_batch if self.episodes_per_batch > 1 else 0
        spec = env_spec(self.env, self.max_steps)
        if self.method.env_changes:
            spec = dataclasses.replace(spec, config=dataclasses.replace(spec.config, **dict(self.method.env_changes)))
        return spec.factory(self.perturbation, seed=self.eval_seed, batch_size=min(batch, self.num_episodes))


@dataclass
class JobResult:
    """What one job measured."""

    job: Job
    episodes: list[EpisodeMetrics]
    """Per-episode metrics in episode order."""
    trajectories: list[dict] = field(default_factory=list)
    """The first ``job.keep_trajectories`` episodes as ``plot_trajectories`` dicts."""
    extra: dict = field(default_factory=dict)
    """What the method's ``report`` returned (e.g. multi-step model error)."""
    seconds: float = 0.0
    """Wall time of the job (build, evaluation, report; not the shared prepare phase)."""

    def row(self) -> dict:
        """Job fields + ``summarize`` of its episodes + the method's report."""
        method, env, seed, perturbation = self.job.key
        return {"method": method, "env": env, "seed": seed, "perturbation": perturbation,
                "mismatch": self.job.perturbation.size, **summarize(self.episodes), **self.extra,
                "job_seconds": self.seconds}


def prepare_job(job: Job) -> Any:
    """The prepare phase of ``job``'s (method, env, seed): seeded from that triple only."""
    seed_everything(stable_seed("prepare", *job.prepare_key))
    return job.method.prepare(job.context())


def build_job_policy(job: Job):
    """The job's policy, built from its method with the global generators seeded from the job
    key (what ``run_job`` evaluates; the main recipe builds its policy through here too)."""
    seed_everything(stable_seed("job", *job.key))
    context = job.context(job.artifact, with_eval_env=True)
    policy = job.method.build(context)
    if isinstance(policy, torch.nn.Module):
        policy.eval()
    return context, policy


def run_job(job: Job) -> JobResult:
    """Build the policy (seeded from the job key) and run the job's evaluation episodes."""
    from torchrl_park.evaluation.rollouts import episode_from_rollout, split_rollout

    started = time.perf_counter()
    context, policy = build_job_policy(job)
    metrics, rollouts = evaluate_policy(job.eval_env_factory(), policy, job.num_episodes, job.eval_seed,
                                        max_steps=job.max_steps, progress=False)
    trajectories = [episode_from_rollout(split_rollout(r, "first")[0])
                    for r in rollouts[: job.keep_trajectories]]
    extra = {}
    if job.method.report is not None:
        seed_everything(stable_seed("report", *job.key))
        extra = dict(job.method.report(context, policy))
        clash = sorted(set(extra) & set(JobResult(job, metrics).row()))
        if clash:
            raise ValueError(f"method {job.method.name!r}: report keys {clash} clash with the metric columns")
    return JobResult(job=job, episodes=metrics, trajectories=trajectories, extra=extra,
                     seconds=time.perf_counter() - started)


# ---- backends ------------------------------------------------------------------------------
WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""Set for worker processes before they start. ``torch.set_num_threads(1)`` does not reach
MKL's vector-math threading (``vmsCos`` etc. ran an OpenMP team of 2 in every worker): two
workers on two cores then spun against each other, and a DROP job on parking-v0 ran ~25x slower
than alone (2.5 s instead of 0.1 s per decision)."""


def _init_worker() -> None:
    torch.set_num_threads(1)


@contextlib.contextmanager
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _call_single_threaded(fn: Callable, item):
    torch.set_num_threads(1)
    return fn(item)


class _Executor:
    """Maps module-level functions over items on one backend, with a tqdm bar; order kept."""

    def __init__(self, backend: str, workers: int, ray_address: str | None, progress: bool):
        self.backend, self.workers, self.progress = backend, workers, progress
        self._pool = None
        self._ray = None
        self._started_ray = False
        self.ray_address = ray_address

    def __enter__(self):
        if self.backend == "process":
            # Workers spawn lazily (at submit) and inherit the environment then: keep WORKER_ENV
            # set while the pool lives, restore the caller's values on exit.
            self._saved_env = {key: os.environ.get(key) for key in WORKER_ENV}
            os.environ.update(WORKER_ENV)
            self._pool = ProcessPoolExecutor(max_workers=self.workers, initializer=_init_worker,
                                             mp_context=multiprocessing.get_context("spawn"))
        elif self.backend == "ray":
            import ray

            if not ray.is_initialized():
                if self.ray_address:  # an existing cluster: it has its own resources
                    kwargs = {"address": self.ray_address}
                else:  # a private local instance on loopback, even when a cluster is running
                    kwargs = {"address": "local", "num_cpus": self.workers, "include_dashboard": False,
                              "_node_ip_address": "127.0.0.1"}
                ray.init(log_to_driver=False, **kwargs)
                self._started_ray = True
            self._ray = ray
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            for key, value in self._saved_env.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
        if self._started_ray:
            self._ray.shutdown()
        return False

    def map(self, fn: Callable, items: Sequence, desc: str) -> list:
        out: list = [None] * len(items)
        bar = tqdm(total=len(items), desc=desc, disable=not self.progress)
        try:
            if self.backend == "serial":
                for i, item in enumerate(items):
                    with _single_thread():
                        out[i] = fn(item)
                    bar.update()
            elif self.backend == "process":
                futures = {self._pool.submit(fn, item): i for i, item in enumerate(items)}
                for future in as_completed(futures):
                    out[futures[future]] = future.result()
                    bar.update()
            else:
                remote = self._ray.remote(num_cpus=1, runtime_env={"env_vars": WORKER_ENV})(_call_single_threaded)
                refs = {remote.remote(fn, item): i for i, item in enumerate(items)}
                pending = list(refs)
                while pending:
                    ready, pending = self._ray.wait(pending, num_returns=1)
                    for ref in ready:
                        out[refs[ref]] = self._ray.get(ref)
                        bar.update()
        finally:
            bar.close()
        return out


def run_jobs(jobs: Sequence[Job], backend: str = "process", workers: int = 2,
             ray_address: str | None = None, progress: bool = True) -> list[JobResult]:
    """Run every job (prepare phase first where a method has one); results sorted by job key.

    ``backend``: ``"process"`` (spawned local pool of ``workers``), ``"ray"`` (local Ray with
    ``workers`` CPUs, or the cluster at ``ray_address``; needs ``pip install torchrl_park[ray]``),
    ``"serial"`` (this process). Duplicate job keys raise ValueError.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; allowed: {list(BACKENDS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if ray_address is not None and backend != "ray":
        raise ValueError(f"ray_address is only used with backend='ray', got backend={backend!r}")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as error:
            raise ValueError("backend='ray' needs the optional ray extra: pip install "
                             "'torchrl_park[ray]' (or use backend='process')") from error
    jobs = list(jobs)
    for i, job in enumerate(jobs):
        if not isinstance(job, Job):
            raise TypeError(f"jobs[{i}] must be a Job, got {type(job).__name__}")
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        duplicated = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"duplicate job keys {duplicated[:3]}")
    if not jobs:
        return []
    jobs.sort(key=lambda j: j.key)
    with _Executor(backend, workers, ray_address, progress) as executor:
        to_prepare: dict[tuple, Job] = {}
        for job in jobs:
            if job.method.prepare is not None and job.artifact is None:
                to_prepare.setdefault(job.prepare_key, job)
        if to_prepare:
            artifacts = executor.map(prepare_job, list(to_prepare.values()), desc="prepare")
            by_key = dict(zip(to_prepare, artifacts, strict=True))
            jobs = [dataclasses.replace(job, artifact=by_key[job.prepare_key])
                    if job.prepare_key in by_key else job for job in jobs]
        results = executor.map(run_job, jobs, desc="jobs")
    return results


def make_grid(methods: Sequence[Method], envs: Sequence[str], seeds: Sequence[int],
              perturbations: Sequence[Perturbation], **job_options) -> list[Job]:
    """Every applicable (method, env, seed, perturbation) job: a method runs only on env kinds it
    supports, and dynamics perturbations only on ParkingEnv (highway-env gets nominal + noise).
    Training seed s is evaluated on its own episodes (``seeds.eval_seed(s) + i``, the same for
    every method and condition), so episodes pooled over training seeds are unique."""
    jobs = []
    for method in methods:
        for env in envs:
            kind = env_spec(env).kind
            if not method.supports(kind):
                continue
            for seed in seeds:
                options = {"eval_seed": eval_seed(int(seed)), **job_options}
                for perturbation in perturbations:
                    if perturbation.applies_to(kind):
                        jobs.append(Job(method, env, int(seed), perturbation, **options))
    return jobs


# ---- aggregation ---------------------------------------------------------------------------
def fingerprint(results: Sequence[JobResult]) -> list:
    """A comparable view of results: job keys and metrics without timing fields, NaN as "nan"."""
    def clean(value):
        return "nan" if isinstance(value, float) and math.isnan(value) else value

    return [(r.job.key, [{k: clean(v) for k, v in m.as_dict().items() if k not in TIMING_FIELDS}
                         for m in r.episodes], {k: clean(v) for k, v in r.extra.items()})
            for r in results]


def pooled_rows(results: Sequence[JobResult]) -> list[dict]:
    """One row per (method, env, perturbation): episodes pooled over training seeds, plus the
    spread of the per-seed success rates (``success_rate_seed_min`` / ``_max``) and the seed
    mean of each ``report`` number. Sorted by
    env, method, mismatch size, perturbation name (nominal, size 0, first)."""
    groups: dict[tuple, list[JobResult]] = {}
    for result in results:
        method, env, _, perturbation = result.job.key
        groups.setdefault((method, env, perturbation), []).append(result)
    rows = []
    for (method, env, perturbation), group in groups.items():
        episodes = [m for r in group for m in r.episodes]
        per_seed = [summarize(r.episodes)["success_rate"] for r in group]
        extras = {key: float(np.mean([r.extra[key] for r in group if key in r.extra]))
                  for key in dict.fromkeys(k for r in group for k in r.extra)}
        rows.append({"method": method, "env": env, "perturbation": perturbation,
                     "mismatch": group[0].job.perturbation.size, "seeds": len(group),
                     **summarize(episodes), "success_rate_seed_min": min(per_seed),
                     "success_rate_seed_max": max(per_seed), **extras})
    rows.sort(key=lambda r: (r["env"], r["method"], r["mismatch"], r["perturbation"]))
    return rows


def robustness_rows(rows: Sequence[dict]) -> list[dict]:
    """Per (method, env) over the suite (``pooled_rows`` input): nominal, mean and worst-case
    success, mean / worst collision rate and mean near-miss rate, with the perturbation of each
    worst case. Means and worst cases are over every condition run, nominal included."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["method"], row["env"]), []).append(row)
    out = []
    for (method, env), group in groups.items():
        nominal = [r for r in group if r["perturbation"] == NOMINAL.name]
        worst = min(group, key=lambda r: r["success_rate"])
        worst_crash = max(group, key=lambda r: r["collision_rate"])
        out.append({
            "method": method, "env": env, "conditions": len(group),
            "nominal_success": nominal[0]["success_rate"] if nominal else math.nan,
            "mean_success": float(np.mean([r["success_rate"] for r in group])),
            "worst_success": worst["success_rate"], "worst_success_under": worst["perturbation"],
            "mean_collision": float(np.mean([r["collision_rate"] for r in group])),
            "worst_collision": worst_crash["collision_rate"],
            "worst_collision_under": worst_crash["perturbation"],
            "mean_near_miss": float(np.mean([r["near_miss_rate"] for r in group])),
        })
    return out


def mismatch_curve(rows: Sequence[dict], env: str) -> list[dict]:
    """``plot_success_vs_mismatch`` rows for one env: successes pooled per (method, size)."""
    pooled: dict[tuple, list[int]] = {}
    for row in rows:
        if row["env"] != env:
            continue
        counts = pooled.setdefault((row["method"], float(row["mismatch"])), [0, 0])
        counts[0] += row["success_count"]
        counts[1] += row["episodes"]
    return [{"method": m, "mismatch": size, "successes": s, "episodes": n}
            for (m, size), (s, n) in pooled.items()]

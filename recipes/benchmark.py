"""Benchmark every registered method on every env and mismatch condition; write tables + figures.

    python recipes/benchmark.py --quick --out runs/bench-quick          # a few minutes
    python recipes/benchmark.py --out runs/bench                         # full grid
    python recipes/benchmark.py --methods brake,random --envs perpendicular --backend serial
    python recipes/benchmark.py --backend ray --ray-address auto         # an existing Ray cluster

The grid is (method, env, training seed, perturbation); each job trains its method (once per
method, env and seed, in a prepare phase) on nominal dynamics and evaluates it on the same fixed
evaluation episodes (env seeds ``EVAL_SEED_BASE + i``) of the perturbed env. Writes into
``--out``: ``results.md`` (robustness summary + per-env tables with 95% Wilson intervals),
``results.csv`` (pooled over training seeds), ``results_per_seed.csv``,
``success_vs_mismatch_<env>.png`` and ``trajectories_<env>_<method>.png``.

Methods come from the catalogue (``torchrl_park.evaluation.catalogue``, imported here
explicitly); ``--method-modules`` imports further modules that register methods of their own.

Every option is checked before torch/TorchRL are imported (method names given with
``--method-modules`` right after those modules are imported, before any work): a bad value
answers one line ``error: ...`` with exit code 2. ``--out`` is created only then, and removed
again, with what it holds, if this run created it and fails.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_park import validation as V
from torchrl_park.envs.registry import ENV_NAMES  # NumPy + pymunk: no torch

QUICK_ENVS = "perpendicular,parking-v0"
HEADLINE_ENVS = ("parking-v0", "parking-v0-parked")
"""The headline cells (nominal): highway-env's own lot, and one with 10 parked cars run to the strict test."""
FULL_PERTURBATIONS = ",".join(("nominal", "wheelbase_severe", "steering_gain_severe", "actuation_lag_severe",
                               "obs_noise_severe", "action_noise_severe", "combined_severe"))
"""Full mode's suite (7 conditions): wheelbase, steering gain, actuation lag, observation and
action noise singly at their severe level, and everything combined (severe). Cut to fit 60
minutes on 2 shared cores: the mild levels (``combined_mild`` included), ``drag_severe`` and
``max_acceleration_severe`` (speed terms, still inside ``combined_severe``); ``--perturbations``
takes any names of ``default_suite()``."""
FULL_ENVS = "parking-v0,parking-v0-parked,perpendicular,parallel,pillars"
FULL_SUITE_ENVS = "parking-v0,perpendicular"
ABLATION_ENVS = ("parking-v0", "perpendicular")
"""Where the cost-to-go ablations (``<method>/no-ctg``) run, nominal only."""
"""Envs that get the whole mismatch suite in full mode; the others (parallel, pillars) run
nominal only. Parallel's suite alone would cost ~25 min on 2 cores (its robust-planner
episodes run to the 30 s limit); ``--suite-envs parking-v0,perpendicular,parallel`` runs it."""
FULL_METHODS = ",".join(("notebook", "structured+cem", "prior+notebook-cem", "structured+5-step-cem",
                         "residual+cem", "residual+noise+cem", "prior+cem", "ensemble+robust",
                         "interval", "drop", "oracle+cem", "oracle+robust", "rs+tracker", "nmpc",
                         "prior+cem/no-ctg", "ensemble+robust/no-ctg", "oracle+cem/no-ctg"))
"""Full mode's methods: the catalogue's, the notebook 2x2 (structured / prior model x notebook /
improved CEM), the users' alternatives, and cost-to-go ablations (the brake / random floors are
cut: 0% success, and on parking-v0's headline episodes they cost as much as a planner);
``--methods`` adds any registered method."""
FULL_SEEDS, FULL_SUITE_SEEDS, FULL_EPISODES, FULL_HEADLINE_EPISODES, FULL_MAX_SECONDS = 3, 1, 30, 34, 30.0
QUICK_MAX_SECONDS = 20.0
"""Full-mode defaults, sized for the counts a reviewer can trust, not for 2 cores (run it on the
Ray backend): 3 training seeds x 34 episodes on nominal parking-v0 (102 unique episodes: each
training seed has its own, ``seeds.eval_seed``), 1 seed x 30 episodes on every other cell, episodes cut at 30 s of simulated time (ParkingEnv's own limit,
300 decisions; 150 decisions on parking-v0, whose own limit is 100 s; a cut episode counts as
a timeout)."""


@dataclass
class BenchmarkOptions:
    """Every field is a command-line flag (``--max-seconds`` for ``max_seconds``)."""

    out: str = field(default="runs/benchmark", metadata={"help": "output folder (created)"})
    quick: bool = field(default=False, metadata={
        "help": "a few minutes: 2 envs, 4 mismatch conditions, 1 seed, 4 short episodes"})
    methods: str | None = field(default=None, metadata={"help": "comma-separated method names (default: FULL_METHODS; quick: all registered)"})
    envs: str | None = field(default=None, metadata={
        "help": f"comma-separated envs (default: {FULL_ENVS}; quick: {QUICK_ENVS})"})
    perturbations: str | None = field(default=None, metadata={
        "help": "comma-separated perturbation names (default: the mode's whole suite)"})
    seeds: int | None = field(default=None, metadata={"help": f"training seeds (default: {FULL_SEEDS}; quick: 1)"})
    suite_seeds: int | None = field(default=None, metadata={
        "help": f"training seeds run on the non-headline cells, 0 = all (default: {FULL_SUITE_SEEDS}; quick: all)"})
    first_seed: int = field(default=0, metadata={"help": "first training seed"})
    tuning_seed: int | None = field(default=None, metadata={
        "help": "run on tuning episodes instead: env seeds tuning_seed + i, inside the tuning range "
                "(every training seed on the same ones); for choosing settings, never for reporting"})
    planner_seed: int | None = field(default=None, metadata={
        "help": "seed of the policies' own sampling (the planners' draws) instead of the training seed; "
                "the fitted models and the episodes stay the same, so a re-run shows how much of a "
                "cell's count is the planner's own chance (default: the training seed)"})
    episodes: int | None = field(default=None, metadata={
        "help": f"evaluation episodes per job (default: {FULL_EPISODES}; quick: 4)"})
    headline_episodes: int | None = field(default=None, metadata={
        "help": f"episodes of the nominal parking-v0 jobs, the headline number (default: "
                f"{FULL_HEADLINE_EPISODES} per seed; quick: --episodes)"})
    max_seconds: float | None = field(default=None, metadata={
        "help": f"simulated seconds per episode at most, 0 = the env's own limit (default: "
                f"{FULL_MAX_SECONDS:g}; quick: {QUICK_MAX_SECONDS:g})"})
    suite_envs: str | None = field(default=None, metadata={
        "help": f"envs that run every perturbation; the others run nominal only (default: all; "
                f"full mode without --envs: {FULL_SUITE_ENVS})"})
    episodes_per_batch: int | None = field(default=None, metadata={
        "help": "episodes run side by side in one batched env (planners plan them in one call); "
                "default: min(episodes, 10)"})
    trajectories: int = field(default=6, metadata={
        "help": "nominal episodes drawn per method and env (first seed)"})
    backend: str = field(default="process", metadata={"help": "process | ray | serial"})
    workers: int = field(default=2, metadata={"help": "parallel workers (processes or Ray CPUs)"})
    ray_address: str | None = field(default=None, metadata={
        "help": "Ray cluster address (e.g. auto or ray://host:10001); empty = start a local Ray"})
    method_modules: str | None = field(default=None, metadata={
        "help": "extra comma-separated modules to import that register methods"})
    progress: bool = field(default=True, metadata={"help": "tqdm bars"})
    compile: bool = field(default=False, metadata={
        "help": "planners' rollouts through torch.compile (each worker compiles once; the grey-box "
                "planners drove the same episodes as eager, the network models agree to float rounding)"})

    def resolved(self) -> BenchmarkOptions:
        """Fill the mode-dependent defaults (quick vs full)."""
        quick = self.quick
        episodes = self.episodes or (4 if quick else FULL_EPISODES)
        return dataclasses.replace(
            self,
            envs=self.envs or (QUICK_ENVS if quick else FULL_ENVS),
            perturbations=self.perturbations or ("" if quick else FULL_PERTURBATIONS),
            method_modules=self.method_modules or "",
            ray_address=self.ray_address or "",
            seeds=self.seeds or (1 if quick else FULL_SEEDS),
            episodes=episodes,
            suite_seeds=self.suite_seeds if self.suite_seeds is not None else (0 if quick else FULL_SUITE_SEEDS),
            methods=self.methods or ("" if quick else FULL_METHODS),
            headline_episodes=self.headline_episodes or (episodes if quick else FULL_HEADLINE_EPISODES),
            episodes_per_batch=self.episodes_per_batch or min(episodes, 10),
            max_seconds=self.max_seconds if self.max_seconds is not None else (QUICK_MAX_SECONDS if quick else FULL_MAX_SECONDS),
            suite_envs=self.suite_envs or (FULL_SUITE_ENVS if not (quick or self.envs) else ""),
        )


BACKENDS = ("process", "ray", "serial")
"""= ``torchrl_park.evaluation.runner.BACKENDS``."""


def selectable_conditions() -> list:
    """Every condition ``--perturbations`` may name: the mismatch suite and the unknown-car protocol."""
    from torchrl_park.evaluation.mismatch import (  # NumPy + pymunk: no torch
        default_suite,
        unknown_car,
    )

    return [*default_suite(quick=False), unknown_car()]


def check_options(options: BenchmarkOptions) -> None:
    """Every option as given (before ``resolved``), cheaply: ``validation.OptionError`` naming it.
    Method names are :func:`check_methods`' (after the catalogue and ``--method-modules`` are
    imported, before any work)."""

    V.output_folder("out", options.out)
    modules = V.names("method_modules", options.method_modules)
    V.names("methods", options.methods)  # the names: check_methods, once the catalogue is imported
    envs = V.names("envs", options.envs, ENV_NAMES)
    if options.envs is not None and not envs:
        raise V.OptionError("--envs names no env")
    V.names("perturbations", options.perturbations, [p.name for p in selectable_conditions()])
    suite_envs = V.names("suite_envs", options.suite_envs, ENV_NAMES)
    for name in ("seeds", "episodes", "headline_episodes", "episodes_per_batch"):
        V.positive_int(name, getattr(options, name), none=True)
    V.integer("suite_seeds", options.suite_seeds, 0, none=True)
    V.seed("first_seed", options.first_seed)
    V.integer("planner_seed", options.planner_seed, 0, none=True)
    V.real("max_seconds", options.max_seconds, 0.0, none=True)
    V.integer("trajectories", options.trajectories, 0)
    V.choice("backend", options.backend, BACKENDS)
    V.positive_int("workers", options.workers)
    if options.ray_address and options.backend != "ray":
        raise V.OptionError(f"--ray-address is a Ray option; --backend {options.backend!r} does not use it")
    if options.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise V.OptionError("--backend ray needs the optional ray package (pip install ray); "
                            "or use --backend process")
    resolved = options.resolved()
    if options.tuning_seed is not None:  # every episode of every job inside the tuning range
        from torchrl_park.evaluation.seeds import RANGE_WIDTH, TUNING_SEED_BASE

        most = max(resolved.episodes, resolved.headline_episodes)
        V.integer("tuning_seed", options.tuning_seed, TUNING_SEED_BASE, TUNING_SEED_BASE + RANGE_WIDTH - most)
    unknown = sorted(set(suite_envs) - set(_names(resolved.envs)))
    if unknown:
        raise V.OptionError(f"--suite-envs {unknown} are not among --envs {_names(resolved.envs)}")
    for module in modules:
        try:
            found = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            found = None
        if found is None:
            raise V.OptionError(f"--method-modules: no module named {module!r}")


def check_methods(options: BenchmarkOptions) -> None:
    """The method names against the registry (after ``--method-modules`` are imported)."""
    from torchrl_park.evaluation.methods import METHODS

    V.names("methods", options.methods, list(METHODS))


def parse_options(argv: list[str] | None = None) -> BenchmarkOptions:
    """The options of ``argv``, checked (ValueError, ``OptionError``, naming a bad one); then
    the catalogue is imported (torch), so that its methods are registered for ``build_jobs``."""
    options = V.parse_cli(BenchmarkOptions, argv, description=__doc__.splitlines()[0])
    check_options(options)
    import torchrl_park.evaluation.catalogue  # noqa: F401  (registers the catalogue methods)

    return options


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def import_method_modules(extra: list[str]) -> None:
    """Import the ``--method-modules`` (their ``register_method`` calls add methods)."""
    for name in extra:
        importlib.import_module(name)


def display_row(row: dict, extra_keys=()) -> dict:
    """The human-readable cells of one pooled row (+ the methods' ``report`` numbers)."""
    from torchrl_park.evaluation.metrics import summary_cells

    return {
        "method": row["method"], "perturbation": row["perturbation"],
        "episodes": f"{row['episodes']} ({row['seeds']} seeds)",
        **summary_cells(row),
        **{key: row.get(key, float("nan")) for key in extra_keys},
    }


def timing_lines(results) -> list[str]:
    """Per-method median job time and prepare time (CPU-seconds of one worker; noisy when the
    machine is shared), the numbers the full-mode estimate is made from."""
    import numpy as np

    by_method: dict[str, list] = {}
    prepares: dict[tuple, float] = {}
    for r in results:
        by_method.setdefault(r.job.method.name, []).append(r.seconds)
        art = r.job.artifact
        if isinstance(art, dict) and "prepare_seconds" in art:
            prepares[r.job.prepare_key] = float(art["prepare_seconds"])
    lines = ["| method | jobs | job s (median) | job s (max) | job s (sum) | prepare s (sum) |",
             "|---|---|---|---|---|---|"]
    for name, secs in by_method.items():
        prep = sum(v for k, v in prepares.items() if k[0] == name)
        lines.append(f"| {name} | {len(secs)} | {np.median(secs):.1f} | {max(secs):.1f} | "
                     f"{sum(secs):.0f} | {prep:.0f} |")
    total = sum(r.seconds for r in results) + sum(prepares.values())
    lines.append(f"\nWorker-seconds in all: {total:.0f} (jobs + prepare).")
    return lines


def trajectory_figure_path(out: Path, env: str, method: str) -> Path:
    """Where a job's trajectory figure goes: in ``out`` itself, also for a variant's name
    (``adaptive+robust/half-radius``), whose slash is not a folder."""
    return out / f"trajectories_{env}_{method.replace('/', '-')}.png"


def write_report(options: BenchmarkOptions, results, out: Path, wall_s: float) -> list[Path]:
    from torchrl_park.evaluation.methods import METHODS
    from torchrl_park.evaluation.metrics import to_markdown, write_csv, write_text_atomic
    from torchrl_park.evaluation.runner import mismatch_curve, pooled_rows, robustness_rows
    from torchrl_park.viz.figures import plot_success_vs_mismatch, plot_trajectories

    written = []
    pooled = pooled_rows(results)
    written.append(write_csv([r.row() for r in results], out / "results_per_seed.csv"))
    written.append(write_csv(pooled, out / "results.csv"))
    robust = robustness_rows(pooled)
    methods = sorted({r["method"] for r in pooled})
    lines = [
        "# Benchmark results", "",
        f"Mode: {'quick' if options.quick else 'full'}; backend {options.backend} "
        f"({options.workers} workers); {len(results)} jobs in {wall_s:.0f} s.",
        f"Training seeds {options.first_seed}..{options.first_seed + options.seeds - 1}; "
        + (f"**TUNING episodes** (env seeds {options.tuning_seed} + i, the same for every training "
           f"seed: for choosing settings, not for reporting), {options.episodes} per job, "
           if options.tuning_seed is not None else
           f"{options.episodes} evaluation episodes per job ({options.headline_episodes} on nominal "
           f"{' and '.join(HEADLINE_ENVS)}; training seed s gets its own env seeds from "
           f"seeds.eval_seed(s) = EVAL_SEED_BASE + {10_000} s, so pooled episodes are unique), ") +
        (f"episodes cut at {options.max_seconds:g} s of simulated time" if options.max_seconds else
         "episodes run to the env's own limit"),
        f"; {options.episodes_per_batch} episodes per batch (planning ms is then the time of one "
        "batched call for the episodes still running); rollouts "
        f"{'compiled (torch.compile)' if options.compile else 'eager'}"
        + (f"; planner seed {options.planner_seed} (not the training seed)" if options.planner_seed is not None else "")
        + ".", "",
        f"Envs: {options.envs}. Conditions: {', '.join(sorted({r.job.perturbation.name for r in results}))}.", "",
        "Rates: percentage [95% Wilson interval]; times and errors: median [IQR]. `strict` is "
        "ParkingEnv's strict test (on highway-env: `is_success_strict`); smoothness in normalised "
        "action units (see torchrl_park.evaluation.metrics).", "",
        "## Methods", "",
        *[f"- `{m}`: {METHODS[m].description if m in METHODS else ''}" for m in methods], "",
        "## Robustness over the mismatch suite (mean and worst case)", "",
        to_markdown(robust, [("method", "method"), ("env", "env"), ("conditions", "conditions"),
                             ("nominal_success", "nominal success"), ("mean_success", "mean success"),
                             ("worst_success", "worst success"), ("worst_success_under", "worst under"),
                             ("mean_collision", "mean collision"), ("worst_collision", "worst collision"),
                             ("worst_collision_under", "worst collision under"),
                             ("mean_near_miss", "mean near miss")]),
    ]
    extra_keys = list(dict.fromkeys(k for r in results for k in r.extra))
    for env in dict.fromkeys(r["env"] for r in pooled):
        rows = [display_row(r, extra_keys) for r in pooled if r["env"] == env]
        lines += [f"## {env}", "", to_markdown(rows)]
        curve = mismatch_curve(pooled, env)
        if len({c["mismatch"] for c in curve}) > 1:
            path = out / f"success_vs_mismatch_{env}.png"
            written.append(plot_success_vs_mismatch(
                curve, path, xlabel="mismatch size (0 nominal, 0.5 mild, 1 severe)",
                title=f"{env}: success vs model mismatch (95% Wilson CI)"))
            lines += [f"![success vs mismatch]({path.name})", ""]
    for result in results:
        if result.trajectories:
            method, env = result.job.method.name, result.job.env
            path = trajectory_figure_path(out, env, method)
            written.append(plot_trajectories({method: result.trajectories}, path,
                                             title=f"{method} on {env} (nominal)"))
    lines += ["## Timing", "", *timing_lines(results), ""]
    lines += ["## Run options", "", "```json", json.dumps(dataclasses.asdict(options), indent=2), "```", ""]
    written.insert(0, write_text_atomic("\n".join(lines), out / "results.md"))
    return written


def max_steps(env: str, seconds: float) -> int | None:
    """Decisions in ``seconds`` of ``env``'s simulated time (None: the env's own limit)."""
    import math

    from torchrl_park.envs.registry import env_spec

    if not seconds:
        return None
    return max(1, math.ceil(seconds / env_spec(env).dt - 1e-9))


def build_jobs(options: BenchmarkOptions) -> list:
    """The job grid of resolved ``options``: every method x env x seed x condition (only nominal
    outside ``suite_envs``), with the headline cells (nominal ``parking-v0``) at
    ``headline_episodes`` and the other cells run for the first ``suite_seeds`` training seeds
    only; episodes cut at ``max_seconds`` of each env's simulated time."""
    from torchrl_park.evaluation.catalogue import NO_COST_TO_GO
    from torchrl_park.evaluation.methods import get_methods
    from torchrl_park.evaluation.mismatch import default_suite, select
    from torchrl_park.evaluation.runner import make_grid

    methods = get_methods(_names(options.methods) or None)
    if not options.methods:  # quick: every registered method but the ablations
        methods = [m for m in methods if not m.name.endswith(NO_COST_TO_GO)]
    for method in [m for m in methods if m.missing()]:
        print(f"skipping {method.name}: needs {', '.join(method.missing())} "
              f"(pip install \"torchrl_park[{method.extra or method.requires[0]}]\")", flush=True)
    methods = [m for m in methods if not m.missing()]
    suite = default_suite(quick=options.quick)
    if options.perturbations:
        suite = select(selectable_conditions(), _names(options.perturbations))
    seeds = list(range(options.first_seed, options.first_seed + options.seeds))
    envs = _names(options.envs)
    tuning = {} if options.tuning_seed is None else {"eval_seed": options.tuning_seed}
    jobs = make_grid(methods, envs, seeds, suite, num_episodes=options.episodes, quick=options.quick,
                     episodes_per_batch=options.episodes_per_batch, compile=options.compile,
                     planner_seed=options.planner_seed, **tuning)
    if not jobs:
        raise ValueError("the grid is empty: no method supports the chosen envs")
    suite_envs = set(_names(options.suite_envs) or envs)
    unknown = sorted(suite_envs - set(envs))
    if unknown:
        raise ValueError(f"--suite-envs {unknown} are not among --envs {envs}")
    jobs = [dataclasses.replace(j, max_steps=max_steps(j.env, options.max_seconds)) for j in jobs
            if (j.env in suite_envs or j.perturbation.name == "nominal")
            and (not j.method.name.endswith(NO_COST_TO_GO)
                 or (j.env in ABLATION_ENVS and j.perturbation.name == "nominal"))]

    def headline(job):
        return job.env in HEADLINE_ENVS and job.perturbation.name == "nominal"

    suite_seeds = set(seeds[: options.suite_seeds or len(seeds)])
    jobs = [dataclasses.replace(j, num_episodes=options.headline_episodes) if headline(j) else j
            for j in jobs if headline(j) or j.seed in suite_seeds]
    # Keep the nominal episodes of the first seed for the trajectory figures.
    return [dataclasses.replace(j, keep_trajectories=options.trajectories)
            if j.perturbation.name == "nominal" and j.seed == seeds[0] else j for j in jobs]


def main(argv: list[str] | None = None) -> list[Path]:
    try:
        options = parse_options(argv).resolved()
        import_method_modules(_names(options.method_modules))
        check_methods(options)
        jobs = build_jobs(options)
    except ValueError as error:  # a bad option: one line, exit 2, nothing created
        V.fail(error)

    methods = {j.method.name for j in jobs}
    suite = {j.perturbation.name for j in jobs}
    seeds = sorted({j.seed for j in jobs})
    out = Path(options.out)
    created = V.missing_folders(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _run(options, jobs, out, methods, suite, seeds)
    except BaseException:
        V.remove_created(created, whole=True)  # only a folder this run created
        raise


def _run(options: BenchmarkOptions, jobs: list, out: Path, methods: set, suite: set, seeds: list) -> list[Path]:
    from torchrl_park.evaluation.runner import run_jobs

    print(f"{len(jobs)} jobs: {len(methods)} methods x {options.envs} x {len(seeds)} seeds x "
          f"{len(suite)} conditions, backend {options.backend}", flush=True)
    start = time.perf_counter()
    results = run_jobs(jobs, backend=options.backend, workers=options.workers,
                       ray_address=options.ray_address or None, progress=options.progress)
    wall_s = time.perf_counter() - start
    written = write_report(options, results, out, wall_s)
    print(f"done in {wall_s:.0f} s; wrote:")
    for path in written:
        print(f"  {path}")
    return written


if __name__ == "__main__":
    main(sys.argv[1:])

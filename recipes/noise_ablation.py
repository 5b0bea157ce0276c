"""Where the parks go under observation noise: the main job's planner with parts of its noise handling told the truth or switched off.

    python recipes/noise_ablation.py --env parallel                     # the default variants, 30 tuning episodes each
    python recipes/noise_ablation.py --env parallel --variants default,told-pose+no-margin --episodes 10
    python recipes/noise_ablation.py --env parallel --condition nominal --variants default,deviation=0.043

A diagnostic, not a method: each variant runs the main job's planner (``DEFAULT_METHOD``, built
through the benchmark's job, so with the same prior, calibration and seeds as a suite cell) on
the same tuning episodes, with some of these interventions (joined with ``+``):

* ``told-pose`` -- the planner plans from the env's true state (``achieved_goal``, privileged)
  instead of the filter's; the margin, the speed limit and the staging still follow the
  filter's deviation, so this measures what the filter's pose *error* costs;
* ``no-margin`` -- the footprint margin does not grow with the filter's deviation (the cost's
  own margin stays); the speed limit and the staging still apply;
* ``quiet`` -- the filter's deviation reads as 0 everywhere: no grown margin, no speed limit,
  no staging (``deviation=0``);
* ``deviation=X`` -- the filter's deviation reads as X m on every lot (on clean observations:
  the noisy planner's margin, limit and staging on a car it sees exactly);
* ``clean-set`` -- the online set learns from the true transitions (privileged) while the
  filter, the noise test and the margins still see the noisy observations: what the noise in
  the regressors costs the set;
* ``rms-process`` -- the filter's process noise is the root mean square of the calibration
  cars' one-step errors (``greybox.calibration_step_errors``) instead of the step-error bound
  (their maximum x 1.5) that the planner uses.

The interventions patch the planner's classes (``planning.adaptive.AdaptiveCarSet``,
``planning.robust_adaptive.RobustAdaptivePlanner``) for the variant's run only and restore
them after it; ``tests/test_noise_ablation.py`` checks that each still reaches what it names.
Every decision also records the filter's position error against the true pose and the
deviation it claims, so a table shows how honest the filter is beside what it costs.
Episodes come from the tuning range only (``seeds.RANGES``): a diagnostic is tuning work.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field

from torchrl_park import validation as V
from torchrl_park.envs.registry import ENV_NAMES, HIGHWAY_VARIANTS

DEFAULT_METHOD = ("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/"
                  "mid-step/consistent-members")
"""The main job's method on ParkingEnv lots (``recipes/robust_mpc.py``'s ``DEFAULT_METHODS``; a test keeps them equal)."""
INTERVENTIONS = ("told-pose", "no-margin", "quiet", "deviation", "clean-set", "rms-process")
DEFAULT_VARIANTS = ("default,told-pose,told-pose+no-margin,told-pose+quiet,quiet,clean-set,rms-process,"
                    "clean-set+rms-process")
TUNING_END = 1_000_000
"""The tuning range is [0, TUNING_END) (``seeds.TUNING_SEED_BASE``, ``seeds.RANGE_WIDTH``; a test keeps them equal)."""


@dataclass
class AblationOptions:
    """What to run (every field is a CLI flag)."""

    env: str = field(default="parallel", metadata={"help": "ParkingEnv scenario"})
    condition: str = field(default="obs_noise_severe", metadata={
        "help": "mismatch-suite condition or unknown_car (mismatch.default_suite)"})
    variants: str = field(default=DEFAULT_VARIANTS, metadata={
        "help": "comma-separated variants: 'default' or interventions joined with '+' "
                "(told-pose, no-margin, quiet, deviation=X, clean-set, rms-process)"})
    episodes: int = field(default=30, metadata={"help": "episodes per variant (the same ones for every variant)"})
    first_seed: int = field(default=994_000, metadata={"help": "first env seed (tuning range: below 1,000,000)"})
    seed: int = field(default=0, metadata={"help": "training seed (the prior's data and calibration)"})
    compile: bool = field(default=True, metadata={
        "help": "the planner's rollouts and crash test through torch.compile (as --compile suite cells)"})
    out: str | None = field(default=None, metadata={"help": "JSON file to write (atomically); none: print only"})

    def __post_init__(self):
        from torchrl_park.evaluation.mismatch import (  # NumPy + pymunk: no torch
            default_suite,
            unknown_car,
        )

        V.choice("env", self.env, [n for n in ENV_NAMES if n not in HIGHWAY_VARIANTS])
        V.choice("condition", self.condition, [p.name for p in (*default_suite(), unknown_car())])
        V.positive_int("episodes", self.episodes)
        V.seed("seed", self.seed)
        V.integer("first_seed", self.first_seed, 0, TUNING_END - self.episodes)
        self.variant_list()
        if self.out is not None:
            V.output_file("out", self.out)

    def variant_list(self) -> list[tuple[str, dict]]:
        """``[(name, {intervention: argument})]``; a bad name -> ``OptionError`` naming the allowed ones."""
        names = V.names("variants", self.variants)
        if not names:
            raise V.OptionError("--variants names no variant")
        if len(set(names)) != len(names):
            raise V.OptionError(f"--variants repeats a variant: {self.variants!r}")
        return [(name, parse_variant(name)) for name in names]


def parse_variant(name: str) -> dict:
    """``"told-pose+deviation=0.04"`` -> ``{"told-pose": None, "deviation": 0.04}``; ``"default"`` -> ``{}``."""
    if name == "default":
        return {}
    parts = {}
    for part in name.split("+"):
        key, _, value = part.partition("=")
        if key not in INTERVENTIONS:
            raise V.OptionError(f"--variants: unknown intervention {key!r} in {name!r}; allowed: 'default' or "
                                f"{', '.join(INTERVENTIONS)} joined with '+'")
        if key in parts:
            raise V.OptionError(f"--variants: {key!r} twice in {name!r}")
        if key == "deviation":
            try:
                number = float(value)
            except ValueError:
                raise V.OptionError(f"--variants: deviation=X needs a number X >= 0 (m), got {part!r}") from None
            if not (math.isfinite(number) and number >= 0):
                raise V.OptionError(f"--variants: deviation=X needs a finite X >= 0 (m), got {part!r}")
            parts[key] = number
        elif value:
            raise V.OptionError(f"--variants: {key!r} takes no value, got {part!r}")
        else:
            parts[key] = None
    if "quiet" in parts and "deviation" in parts:
        raise V.OptionError(f"--variants: 'quiet' is deviation=0; give one of them in {name!r}")
    return parts


def process_rms(env, seed: int):
    """``[6]``: the root mean square of the calibration cars' one-step errors (``rms-process``),
    from the calibration data ``adaptive+robust`` calibrates its step-error bound on."""
    from torchrl_park.evaluation.adaptive_methods import calibration_data, greybox_config
    from torchrl_park.models.greybox import calibration_step_errors

    return calibration_step_errors(calibration_data(env, seed, False), greybox_config(env)).pow(2).mean(0).sqrt()


@contextlib.contextmanager
def interventions(parts: dict, record: list, rms=None):
    """A context manager patching the planner's classes for ``parts`` (``parse_variant``); every
    decision appends the filter's position error and claimed deviation to ``record``. ``rms``:
    the filter's process noise for ``rms-process`` (``process_rms``)."""
    import dataclasses
    from unittest import mock

    import torch

    from torchrl_park import contract as K
    from torchrl_park.planning import adaptive as A
    from torchrl_park.planning import robust_adaptive as R

    if "rms-process" in parts and rms is None:
        raise ValueError("interventions: 'rms-process' needs rms (process_rms)")
    truth = {}
    with contextlib.ExitStack() as stack:  # every patch undone on the way out, whatever happens
        forward, claimed_std = R.RobustAdaptivePlanner.forward, A.AdaptiveCarSet.position_std

        def recorded_forward(planner, tensordict):
            truth["prev"] = truth.get("pose")
            truth["pose"] = tensordict.get(K.ACHIEVED_GOAL).reshape(-1, 6).to(torch.float64)
            out = forward(planner, tensordict)
            adaptive = planner.adaptive
            if adaptive.filter_state and adaptive.state is not None and adaptive.state.shape == truth["pose"].shape:
                std = claimed_std(adaptive)  # the filter's own, whatever the variant reads
                filtered = std > 0  # rows that saw observation noise (a clean lot's state is its observation)
                if bool(filtered.any()):
                    error = adaptive.state[:, :2] - truth["pose"][:, :2]
                    record.append((error[filtered], std[filtered]))
            return out

        stack.enter_context(mock.patch.object(R.RobustAdaptivePlanner, "forward", recorded_forward))
        if "told-pose" in parts:
            filtered = A.AdaptiveCarSet.filtered

            def told_pose(adaptive, observation):
                pose = truth.get("pose")
                if pose is None or pose.shape != observation.shape:
                    return filtered(adaptive, observation)
                return pose.to(observation.dtype)

            stack.enter_context(mock.patch.object(A.AdaptiveCarSet, "filtered", told_pose))
        if "no-margin" in parts:
            def no_growth(planner, std):
                return torch.zeros_like(std) if torch.is_tensor(std) else 0.0

            stack.enter_context(mock.patch.object(R.RobustAdaptivePlanner, "_margin_factor", no_growth))
        deviation = 0.0 if "quiet" in parts else parts.get("deviation")
        if deviation is not None:
            def fixed_deviation(adaptive):
                return torch.full((adaptive.batch_size,), float(deviation), dtype=torch.float64)

            stack.enter_context(mock.patch.object(A.AdaptiveCarSet, "position_std", fixed_deviation))
        if "clean-set" in parts:
            features = A.transition_features

            def true_transitions(observation, action, next_observation, *rest):
                before, after = truth.get("prev"), truth.get("pose")
                if before is not None and after is not None and before.shape == observation.shape == after.shape:
                    observation, next_observation = before.to(observation.dtype), after.to(next_observation.dtype)
                return features(observation, action, next_observation, *rest)

            stack.enter_context(mock.patch.object(A, "transition_features", true_transitions))
        if "rms-process" in parts:
            step = A.AdaptiveCarSet._filter

            def rms_filter(adaptive, *args):
                fit = adaptive.fit
                adaptive.fit = dataclasses.replace(fit, step_error=rms)
                try:
                    return step(adaptive, *args)
                finally:
                    adaptive.fit = fit

            stack.enter_context(mock.patch.object(A.AdaptiveCarSet, "_filter", rms_filter))
        yield


def main(argv: list[str] | None = None) -> dict:
    try:
        options = V.parse_cli(AblationOptions, argv, description=__doc__.splitlines()[0])
    except ValueError as error:
        V.fail(error)
    import dataclasses

    import torch

    import torchrl_park.evaluation.adaptive_methods  # noqa: F401  (registers the method)
    import torchrl_park.evaluation.catalogue  # noqa: F401
    from torchrl_park.envs.registry import env_spec
    from torchrl_park.evaluation.episodes import evaluate_policy
    from torchrl_park.evaluation.methods import get_methods
    from torchrl_park.evaluation.metrics import wilson_interval
    from torchrl_park.evaluation.mismatch import default_suite, select, unknown_car
    from torchrl_park.evaluation.runner import Job, build_job_policy, prepare_job

    torch.set_num_threads(1)
    spec = env_spec(options.env)
    condition = select([*default_suite(), unknown_car()], options.condition)[0]
    job = Job(get_methods(DEFAULT_METHOD)[0], options.env, options.seed, condition, num_episodes=options.episodes,
              eval_seed=options.first_seed, episodes_per_batch=min(10, options.episodes), compile=options.compile,
              max_steps=spec.episode_limit)  # 300 decisions, the 30 s a full suite cell runs
    job = dataclasses.replace(job, artifact=prepare_job(job))
    variants = options.variant_list()
    rms = process_rms(spec, options.seed) if any("rms-process" in parts for _, parts in variants) else None
    rows = []
    for name, parts in variants:
        record: list = []
        with interventions(parts, record, rms):
            _, policy = build_job_policy(job)
            metrics, _ = evaluate_policy(job.eval_env_factory(), policy, job.num_episodes, job.eval_seed,
                                         max_steps=job.max_steps, progress=True)
        parks = sum(bool(m.success) for m in metrics)
        contacts = sum(bool(m.collision) and not m.success for m in metrics)
        row = {"variant": name, "episodes": len(metrics), "parked": parks, "touched": contacts,
               "timed_out": len(metrics) - parks - contacts, "parked_ci": wilson_interval(parks, len(metrics))}
        if record:
            error = torch.cat([e for e, _ in record]).abs()
            claimed = torch.cat([s for _, s in record])
            row.update(filter_decisions=int(claimed.numel()),
                       filter_error_rms=[float(v) for v in error.pow(2).mean(0).sqrt()],
                       claimed_std_median=float(claimed.median()),
                       beyond_3_std=float((error.amax(-1) > 3 * claimed).double().mean()))
        rows.append(row)
        print(_line(row), flush=True)
    print(f"\n{options.env}, {options.condition}: {options.episodes} tuning episodes from env seed "
          f"{options.first_seed}, {DEFAULT_METHOD} ({'compiled' if options.compile else 'eager'})")
    print("| variant | parked / touched / timed out | parked 95% CI | filter's position error rms x, y (m) | "
          "its claimed deviation, median (m) | decisions beyond 3 of it |")
    print("| --- | --- | --- | --- | --- | --- |")
    for row in rows:
        print(_line(row))
    report = {"options": vars(options), "method": DEFAULT_METHOD, "rows": rows}
    if options.out:
        V.write_json("out", options.out, report)
    return report


def _line(row: dict) -> str:
    lo, hi = row["parked_ci"]
    if "filter_error_rms" in row:
        x, y = row["filter_error_rms"]
        filt = f"{x:.3f}, {y:.3f} | {row['claimed_std_median']:.3f} | {100 * row['beyond_3_std']:.1f}%"
    else:
        filt = "no observation noise seen | | "
    return (f"| {row['variant']} | {row['parked']} / {row['touched']} / {row['timed_out']} | "
            f"[{100 * lo:.0f}, {100 * hi:.0f}]% | {filt} |")


if __name__ == "__main__":
    main()

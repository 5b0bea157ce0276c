"""Calibration you can see: how often the robust-adaptive set holds the truth on unknown cars.

    python recipes/coverage.py                       # perpendicular, training seed 0
    python recipes/coverage.py --episodes 20 --out runs/coverage.json

The grey-box prior is fitted exactly as ``adaptive+robust`` fits it (the training seed's random
transitions, step error calibrated on random cars of the calibration seed range). Held-out data:
random-action episodes of cars drawn from the unknown-car ranges (``mismatch.unknown_car``),
collected with env seeds from the *report* range (``seeds.report_seed``), which no fit, tuning
or evaluation episode uses. Each episode runs through its own online set, updated with every
transition as during an episode; at every step the set predicts the next ``h`` states from the
true state along the true actions. Reported: the fraction of next states and of whole h-step
trajectories inside the prediction, for the sound interval predictor of the parameter box
(``interval``) and for the hull of the planner's finite members (``members``, projected to
physical cars as the planner's are), with the episode's noise scale fixed at the offline one or
estimated online (``adaptive+robust``'s default), beside the target ``1 - delta``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torchrl_park import validation as V
from torchrl_park.envs.registry import ENV_NAMES, HIGHWAY_VARIANTS


@dataclass
class CoverageOptions:
    """What to measure (every field is a CLI flag)."""

    env: str = field(default="perpendicular", metadata={"help": "ParkingEnv scenario"})
    seed: int = field(default=0, metadata={"help": "training seed (the prior's data and calibration)"})
    episodes: int = field(default=60, metadata={"help": "held-out unknown-car episodes (report seed range)"})
    steps: int = field(default=100, metadata={"help": "random-action steps per held-out episode"})
    horizons: str = field(default="1,16,40", metadata={"help": "comma-separated prediction horizons (steps)"})
    delta: float = field(default=0.05, metadata={"help": "confidence level of the set (target coverage 1 - delta)"})
    radius_scale: float = field(default=1.0, metadata={"help": "factor on the set's self-normalised radius (0.5: "
                                                              "adaptive+robust/half-radius)"})
    out: str | None = field(default=None, metadata={"help": "JSON file to write (atomically); none: print only"})

    def __post_init__(self):
        allowed = [n for n in ENV_NAMES if n not in HIGHWAY_VARIANTS]
        V.choice("env", self.env, allowed)
        V.seed("seed", self.seed)
        V.positive_int("episodes", self.episodes)
        V.positive_int("steps", self.steps)
        V.real("delta", self.delta, 0.0, 1.0, low_open=True, high_open=True)
        V.real("radius_scale", self.radius_scale, 0.0, 1.0, low_open=True)
        for h in self.horizon_list():
            if h < 1:
                raise V.OptionError(f"--horizons must be positive integers, got {self.horizons!r}")
        if self.out is not None:
            V.output_file("out", self.out)

    def horizon_list(self) -> list[int]:
        try:
            return [int(h) for h in self.horizons.split(",") if h.strip()]
        except ValueError:
            raise V.OptionError(f"--horizons must be comma-separated integers, got {self.horizons!r}") from None


def main(argv: list[str] | None = None) -> dict:
    try:
        options = V.parse_cli(CoverageOptions, argv, description=__doc__.splitlines()[0])
    except ValueError as error:
        V.fail(error)
    import torch

    from torchrl_park.data import collect_transitions
    from torchrl_park.envs.registry import env_spec
    from torchrl_park.evaluation.adaptive_methods import (
        DELTA,
        PHYSICAL_MEMBERS,
        PRIOR_WEIGHT,
        SET_KIND,
        prepare_adaptive,
    )
    from torchrl_park.evaluation.experiment import ACTION_REPEAT
    from torchrl_park.evaluation.methods import MethodContext
    from torchrl_park.evaluation.mismatch import unknown_car
    from torchrl_park.evaluation.seeds import report_seed
    from torchrl_park.models.greybox import fit_from_dict
    from torchrl_park.planning.adaptive import coverage
    from torchrl_park.seeding import seed_everything

    seed_everything(options.seed)
    torch.set_num_threads(1)
    spec = env_spec(options.env, max_episode_steps=options.steps)
    artifact = prepare_adaptive(MethodContext(env=spec, seed=options.seed))
    prior = fit_from_dict(artifact["fit"])
    start = report_seed(options.seed)
    batch = min(options.episodes, 10)
    factory = spec.factory(unknown_car(spec.config.dynamics), seed=start, batch_size=batch)
    data = collect_transitions(factory, options.episodes * options.steps, seed=start, action_repeat=ACTION_REPEAT,
                               progress=True)
    rows = []
    for online_noise in (False, True):
        for mode in ("interval", "members"):
            for h in options.horizon_list():
                result = coverage(prior, data, horizon=h, delta=options.delta, mode=mode, online=True,
                                  prior_weight=PRIOR_WEIGHT, kind=SET_KIND, recentre=True,
                                  online_noise=online_noise, physical_members=PHYSICAL_MEMBERS,
                                  radius_scale=options.radius_scale)
                rows.append({"noise_scale": "online" if online_noise else "offline", "mode": mode, "horizon": h,
                             **result})
    print(f"Coverage at delta = {options.delta} (target >= {1 - options.delta:.2f}), {options.env}, "
          f"{options.episodes} held-out unknown cars from env seed {start} (set delta {DELTA} in the planner), "
          f"radius x{options.radius_scale:g}")
    print("| noise scale | prediction | horizon (s) | one step | whole horizon | windows | box width first/last (m) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['noise_scale']} | {r['mode']} | {r['horizon_s']:.1f} | {r['one_step']:.3f} | "
              f"{r['trajectory']:.3f} | {int(r['windows'])} | {r['position_width_first']:.2f} / "
              f"{r['position_width_last']:.2f} |")
    report = {"options": vars(options), "env_seed_start": start, "rows": rows}
    if options.out:
        V.write_json("out", options.out, report)
    return report


if __name__ == "__main__":
    main()

"""Collect N transitions from any registry env into a dataset file (with a progress bar).

    python recipes/collect.py --env parking-v0 --num-transitions 2000 --out data/highway.pt
    python recipes/collect.py --env perpendicular --num-transitions 2000 --out data/perpendicular.pt

Random uniform actions held for ``--action-repeat`` steps (as highway-env's model-based
notebook collects). Reload with ``torchrl_park.data.load_dataset``.

Every option is checked before torch/TorchRL are imported: a bad value answers one line
``error: ...`` with exit code 2, and no folder is created; a run that fails removes the
folders it created for ``--out``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from torchrl_park import validation as V
from torchrl_park.envs.registry import (  # NumPy + pymunk: no torch
    ENV_NAMES,
    HIGHWAY_ENV_NAME,
    HIGHWAY_VARIANTS,
)


@dataclass
class CollectOptions:
    """What to collect and where to write it (every field is a CLI flag)."""

    out: str = field(metadata={"help": "dataset file to write (atomically)"})
    env: str = field(default=HIGHWAY_ENV_NAME, metadata={"help": f"environment: one of {list(ENV_NAMES)}"})
    num_transitions: int = field(default=1000, metadata={"help": "transitions to collect"})
    seed: int = field(default=0, metadata={"help": "seed of env and random actions"})
    action_repeat: int = field(default=2, metadata={"help": "steps each random action is held"})
    vehicles_count: int | None = field(default=None,
                                       metadata={"help": "parked cars (parking-v0 only; default 0)"})
    duration: float | None = field(default=None,
                                   metadata={"help": "episode length in seconds (parking-v0 only; default 100)"})
    num_envs: int = field(default=1, metadata={"help": "sub-envs (SerialEnv / batched ParkingEnv)"})

    def __post_init__(self):
        check_options(self)


def check_options(options: CollectOptions) -> None:
    """Every option, cheaply (no torch): ``validation.OptionError`` naming the option."""
    V.choice("env", options.env, ENV_NAMES)
    V.positive_int("num_transitions", options.num_transitions)
    V.seed("seed", options.seed)
    V.positive_int("action_repeat", options.action_repeat)
    V.integer("vehicles_count", options.vehicles_count, 0, none=True)
    V.real("duration", options.duration, 0.0, low_open=True, none=True)
    V.positive_int("num_envs", options.num_envs)
    for name in ("vehicles_count", "duration"):
        if getattr(options, name) is not None and options.env not in HIGHWAY_VARIANTS:
            raise V.OptionError(f"{V.flag(name)} is a highway-env option ({', '.join(HIGHWAY_VARIANTS)}); "
                                f"env {options.env!r} does not use it")
    V.output_file("out", options.out)


def parse_options(argv: list[str] | None = None) -> CollectOptions:
    """The options of ``argv``; ValueError (``OptionError``) naming a bad one."""
    return V.parse_cli(CollectOptions, argv, description=__doc__.splitlines()[0])


def make_env_factory(options: CollectOptions):
    """The registry's env factory, with the highway-env options applied."""
    from torchrl_park.envs.registry import env_spec

    spec = env_spec(options.env)
    changes = {k: getattr(options, k) for k in ("vehicles_count", "duration") if getattr(options, k) is not None}
    if changes:
        spec = dataclasses.replace(spec, config=dataclasses.replace(spec.config, **changes))
    return spec.factory(seed=options.seed, batch_size=options.num_envs if options.num_envs > 1 else 0)


def main(argv: list[str] | None = None) -> None:
    try:
        options = parse_options(argv)
    except ValueError as error:
        V.fail(error)
    from torchrl_park.data import collect_transitions, save_dataset

    created = V.missing_folders(V.output_file("out", options.out).absolute().parent)
    try:
        data = collect_transitions(make_env_factory(options), options.num_transitions, options.seed,
                                   action_repeat=options.action_repeat, progress=True)
        path = save_dataset(data, options.out)
    except BaseException:
        V.remove_created(created)  # only the folders made for --out, and only if still empty
        raise
    episodes = int(data["episode"].unique().numel())
    print(f"wrote {len(data)} transitions from {episodes} episodes to {path}")


if __name__ == "__main__":
    main()

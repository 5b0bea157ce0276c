"""Collect N transitions from either env into a dataset file (with a progress bar).

    python recipes/collect.py --env highway --num-transitions 2000 --out data/highway.pt
    python recipes/collect.py --env parking --scenario perpendicular --num-transitions 2000 \\
        --out data/perpendicular.pt

Random uniform actions held for ``--action-repeat`` steps (as highway-env's model-based
notebook collects). Reload with ``torchrl_park.data.load_dataset``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

from torchrl_park.cli import parse_dataclass

ENVS = ("highway", "parking")


@dataclass
class CollectOptions:
    """What to collect and where to write it (every field is a CLI flag)."""

    out: str = field(metadata={"help": "dataset file to write (atomically)"})
    env: str = field(default="highway", metadata={"help": f"environment: one of {ENVS}"})
    scenario: str = field(default="perpendicular",
                          metadata={"help": "ParkingEnv scenario (only with --env parking)"})
    num_transitions: int = field(default=1000, metadata={"help": "transitions to collect"})
    seed: int = field(default=0, metadata={"help": "seed of env and random actions"})
    action_repeat: int = field(default=2, metadata={"help": "steps each random action is held"})
    vehicles_count: int = field(default=0,
                                metadata={"help": "parked cars (only with --env highway)"})
    duration: float = field(default=100.0,
                            metadata={"help": "highway episode length in seconds (--env highway)"})
    num_envs: int = field(default=1, metadata={"help": "sub-envs (SerialEnv / batched ParkingEnv)"})

    def __post_init__(self):
        if self.env not in ENVS:
            raise ValueError(f"--env must be one of {ENVS}, got {self.env!r}")
        if self.num_envs < 1:
            raise ValueError(f"--num-envs must be >= 1, got {self.num_envs}")


def parse_options(argv: list[str] | None = None) -> CollectOptions:
    return parse_dataclass(CollectOptions, argv, description=__doc__.splitlines()[0])


def _highway_env(options: CollectOptions):
    from torchrl_park.envs.highway import HighwayParkingEnv

    return HighwayParkingEnv({"vehicles_count": options.vehicles_count,
                              "duration": options.duration})


def make_env_factory(options: CollectOptions):
    """A zero-argument env factory for the collector."""
    if options.env == "highway":
        if options.num_envs == 1:
            return partial(_highway_env, options)
        from torchrl.envs import SerialEnv

        return partial(SerialEnv, options.num_envs, partial(_highway_env, options))
    from torchrl_park.envs import ParkingEnv  # lazy: pymunk sim only when asked for

    batch = (options.num_envs,) if options.num_envs > 1 else ()
    return partial(ParkingEnv, scenario=options.scenario, batch_size=batch)


def main(argv: list[str] | None = None) -> None:
    options = parse_options(argv)
    from torchrl_park.data import collect_transitions, save_dataset

    data = collect_transitions(make_env_factory(options), options.num_transitions, options.seed,
                               action_repeat=options.action_repeat, progress=True)
    path = save_dataset(data, options.out)
    episodes = int(data["episode"].unique().numel())
    print(f"wrote {len(data)} transitions from {episodes} episodes to {path}")


if __name__ == "__main__":
    main()

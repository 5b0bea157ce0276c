"""The env registry: one spec per env name, the only place that knows how ParkingEnv and
highway-env's ``parking-v0`` differ (config, decision period, car footprint, episode limit, how
to build a batched and perturbed instance).

Names: ``parking-v0`` (highway-env's parking task through ``HighwayParkingEnv``, its defaults,
walls on) and the ParkingEnv scenarios ``empty``, ``perpendicular``, ``parallel``, ``pillars``.

A :class:`Perturbation` changes the evaluation car (``CarDynamics`` fields; ParkingEnv only:
highway-env does not expose its car's parameters) and/or adds bounded Gaussian observation and
action noise (``BoundedNoiseTransform``, drawn from its own generator). Layouts do not change:
a perturbed env with the same seed draws the same lot and start pose as the nominal one.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

from torchrl_park.cli import check_choice
from torchrl_park.envs.dynamics import CarDynamics, DynamicsRandomization
from torchrl_park.envs.scenarios import SCENARIOS
from torchrl_park.envs.simulator import ParkingConfig

HIGHWAY_ENV_NAME = "parking-v0"
HIGHWAY_VARIANTS = {
    HIGHWAY_ENV_NAME: {},
    "parking-v0-strict": {"end_on_strict_success": True},
    "parking-v0-parked": {"vehicles_count": 10, "end_on_strict_success": True},
}
"""highway-env envs: its defaults (walls only; episodes end at its loose success), the same lot
run until ParkingEnv's strict test passes, and a lot with 10 parked cars run to the strict test."""
PARKING_SCENARIOS = tuple(name for name in ("empty", "perpendicular", "parallel", "pillars") if name in SCENARIOS)
ENV_NAMES = (*HIGHWAY_VARIANTS, *PARKING_SCENARIOS)
"""Every env name the recipes and the benchmark accept."""
PARKING_KIND, HIGHWAY_KIND = "parking", "highway"
ENV_KINDS = (PARKING_KIND, HIGHWAY_KIND)
"""``parking``: ParkingEnv (pymunk, exact and perturbable car); ``highway``: highway-env."""

PERTURBABLE = ("wheelbase", "steering_gain", "max_acceleration", "drag", "actuation_lag")
"""CarDynamics fields a perturbation may change."""
NOISE_BOUND_SIGMAS = 3.0
"""Noise draws are projected onto the L2 ball of radius ``NOISE_BOUND_SIGMAS * sigma``."""


@dataclass(frozen=True)
class Perturbation:
    """One evaluation condition: a changed car and/or observation/action noise."""

    name: str
    """Unique label (also the row label of the results table)."""
    dynamics_changes: dict[str, float] = field(default_factory=dict)
    """Absolute values for ``CarDynamics`` fields of ``PERTURBABLE`` (applied with ``replace``)."""
    obs_noise: float = 0.0
    """Standard deviation of the observation noise, per component (observation units)."""
    action_noise: float = 0.0
    """Standard deviation of the action noise, per component (normalised action units)."""
    size: float = 0.0
    """Severity on the suite's 0..1 scale, the x axis of the success-vs-mismatch figure."""
    randomization: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Per-episode ranges ``{field: (low, high)}`` of ``CarDynamics`` fields (``RANDOMISABLE``):
    every episode draws its own car (from the episode's seed: fixed per episode). The unknown-car
    protocol; applied on top of ``dynamics_changes``."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Perturbation.name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.dynamics_changes, dict):
            raise TypeError(f"Perturbation.dynamics_changes must be a dict, got {type(self.dynamics_changes).__name__}")
        unknown = sorted(set(self.dynamics_changes) - set(PERTURBABLE))
        if unknown:
            raise ValueError(f"Perturbation {self.name!r}: unknown dynamics field(s) {unknown}; "
                             f"allowed: {list(PERTURBABLE)}")
        for key, value in self.dynamics_changes.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"Perturbation {self.name!r}: dynamics_changes[{key!r}] must be a finite number, got {value!r}")
        if not isinstance(self.randomization, dict):
            raise TypeError(f"Perturbation.randomization must be a dict, got {type(self.randomization).__name__}")
        DynamicsRandomization(dict(self.randomization))  # validates names and ranges
        for name in ("obs_noise", "action_noise", "size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Perturbation.{name} must be a finite number >= 0, got {value!r}")

    @property
    def has_noise(self) -> bool:
        return self.obs_noise > 0 or self.action_noise > 0

    def applies_to(self, env_kind: str) -> bool:
        """Whether the perturbation can be applied to envs of ``env_kind`` (``ENV_KINDS``)."""
        check_choice("env kind", env_kind, ENV_KINDS)
        return env_kind == PARKING_KIND or not (self.dynamics_changes or self.randomization)

    def apply(self, config: ParkingConfig) -> ParkingConfig:
        """``config`` with its car's dynamics changed (noise is added by the env factory)."""
        if not isinstance(config, ParkingConfig):
            raise TypeError(f"Perturbation.apply needs a ParkingConfig, got {type(config).__name__}")
        if self.dynamics_changes:
            config = dataclasses.replace(config, dynamics=config.dynamics.replace(**self.dynamics_changes))
        if self.randomization:
            config = dataclasses.replace(config, randomization=DynamicsRandomization(dict(self.randomization)))
        return config


NOMINAL = Perturbation("nominal")


@dataclass(frozen=True)
class EnvSpec:
    """What a named env is: its config and everything derived from it."""

    name: str
    """One of ``ENV_NAMES``."""
    config: object
    """``ParkingConfig`` (ParkingEnv) or ``HighwayParkingConfig`` (highway-env)."""

    @property
    def kind(self) -> str:
        return PARKING_KIND if isinstance(self.config, ParkingConfig) else HIGHWAY_KIND

    @property
    def dt(self) -> float:
        """Seconds per decision."""
        if self.kind == PARKING_KIND:
            return float(self.config.dt)
        return 1.0 / float(self.config.policy_frequency)

    @property
    def episode_limit(self) -> int:
        """The env's own time limit in decisions (+1 for highway-env's float clock, so a rollout
        bounded by it always ends by the env's own done)."""
        if self.kind == PARKING_KIND:
            return int(self.config.max_episode_steps)
        return int(math.ceil(self.config.duration * self.config.policy_frequency)) + 1

    @property
    def car_size(self) -> tuple[float, float]:
        """Footprint (length, width) in metres of the ego car."""
        if self.kind == PARKING_KIND:
            return float(self.config.dynamics.length), float(self.config.dynamics.width)
        from highway_env.vehicle.kinematics import Vehicle

        return float(Vehicle.LENGTH), float(Vehicle.WIDTH)

    @property
    def dynamics(self) -> CarDynamics | None:
        """The exact nominal car where the env has one we can perturb (ParkingEnv), else None."""
        return self.config.dynamics if self.kind == PARKING_KIND else None

    def factory(self, perturbation: Perturbation = NOMINAL, seed: int = 0, batch_size: int = 0,
                device: str = "cpu") -> EnvFactory:
        """A picklable ``() -> EnvBase`` of this env (see :class:`EnvFactory`)."""
        if not isinstance(perturbation, Perturbation):
            raise TypeError(f"perturbation must be a Perturbation, got {type(perturbation).__name__}")
        return EnvFactory(self, perturbation, int(seed), str(device), batch_size)

    def make(self, batch_size: int = 0, seed: int = 0, perturbation: Perturbation = NOMINAL,
             device: str = "cpu"):
        """The env itself: ``factory(...)()``."""
        return self.factory(perturbation, seed, batch_size, device)()


def env_spec(name: str, max_episode_steps: int | None = None) -> EnvSpec:
    """The spec of env ``name`` (nominal config); ``max_episode_steps`` shortens ParkingEnv's limit."""
    check_choice("env", name, ENV_NAMES)
    if name in HIGHWAY_VARIANTS:
        from torchrl_park.envs.highway import HighwayParkingConfig

        return EnvSpec(name, HighwayParkingConfig(**HIGHWAY_VARIANTS[name]))
    if max_episode_steps is None:
        return EnvSpec(name, ParkingConfig(scenario=name))
    return EnvSpec(name, ParkingConfig(scenario=name, max_episode_steps=int(max_episode_steps)))


def spec_of_config(config) -> EnvSpec:
    """The spec whose config is ``config`` (any scenario or highway config, not only the
    registry's nominal ones): how ``evaluate_policy`` learns an env's period and limit."""
    if isinstance(config, ParkingConfig):
        return EnvSpec(config.scenario, config)
    from torchrl_park.envs.highway import HighwayParkingConfig

    if isinstance(config, HighwayParkingConfig):
        names = [n for n, v in HIGHWAY_VARIANTS.items() if HighwayParkingConfig(**v) == config]
        return EnvSpec(names[0] if names else HIGHWAY_ENV_NAME, config)
    raise TypeError(f"config must be a ParkingConfig or HighwayParkingConfig, got {type(config).__name__}")


@dataclass(frozen=True)
class EnvFactory:
    """A picklable ``() -> EnvBase`` for one (env spec, perturbation): worker processes and
    Ray tasks build their own env from it."""

    spec: EnvSpec
    """The nominal env."""
    perturbation: Perturbation = NOMINAL
    """What to change; see :class:`Perturbation`."""
    seed: int = 0
    """Initial env seed (evaluation reseeds every episode anyway)."""
    device: str = "cpu"
    """Where the env's tensors live."""
    batch_size: int = 0
    """0: an unbatched env; B > 0: a ParkingEnv of B sub-envs, or a ``SerialEnv`` of B
    HighwayParkingEnvs (sub-env j seeded ``seed + j``)."""

    def __post_init__(self):
        if not isinstance(self.spec, EnvSpec):
            raise TypeError(f"EnvFactory.spec must be an EnvSpec, got {type(self.spec).__name__}")
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int) or self.batch_size < 0:
            raise ValueError(f"EnvFactory.batch_size must be an int >= 0, got {self.batch_size!r}")
        if not self.perturbation.applies_to(self.spec.kind):
            raise ValueError(f"perturbation {self.perturbation.name!r} changes the car dynamics "
                             f"{sorted({**self.perturbation.dynamics_changes, **self.perturbation.randomization})}, "
                             "which highway-env's env does not expose; only noise perturbations apply to it")

    @property
    def kind(self) -> str:
        return self.spec.kind

    def __call__(self):
        if self.kind == PARKING_KIND:
            from torchrl_park.envs.parking import ParkingEnv

            env = ParkingEnv(config=self.perturbation.apply(self.spec.config), seed=self.seed,
                             device=self.device,
                             batch_size=(self.batch_size,) if self.batch_size else ())
        else:
            from torchrl.envs import SerialEnv

            from torchrl_park.envs.highway import HighwayParkingEnv

            if self.batch_size:
                env = SerialEnv(self.batch_size, functools.partial(HighwayParkingEnv, self.spec.config, seed=None,
                                                                   device=self.device), device=self.device)
                env.set_seed(self.seed)
            else:
                env = HighwayParkingEnv(self.spec.config, seed=self.seed, device=self.device)
        if not self.perturbation.has_noise:
            return env
        from torchrl.envs import TransformedEnv

        from torchrl_park.envs.noise import BoundedGaussianNoise, BoundedNoiseTransform

        def noise(sigma):
            return BoundedGaussianNoise(sigma=sigma, epsilon=NOISE_BOUND_SIGMAS * sigma)

        transform = BoundedNoiseTransform(observation_noise=noise(self.perturbation.obs_noise),
                                          action_noise=noise(self.perturbation.action_noise),
                                          seed=self.seed)
        return TransformedEnv(env, transform)


def make_env_factory(config, perturbation: Perturbation = NOMINAL, seed: int = 0, device: str = "cpu",
                     batch_size: int = 0) -> EnvFactory:
    """The env factory of any ParkingConfig / HighwayParkingConfig (not only the registry's
    nominal ones) under ``perturbation``; ``batch_size > 0`` builds a batched ParkingEnv (or a
    SerialEnv of HighwayParkingEnvs). A highway config with a dynamics perturbation raises ValueError."""
    return spec_of_config(config).factory(perturbation, seed=seed, batch_size=batch_size, device=device)

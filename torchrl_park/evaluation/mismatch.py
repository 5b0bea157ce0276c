"""The dynamics-mismatch suite: evaluation envs whose car differs from the one models trained on.

Models are fitted on nominal dynamics; each ``Perturbation`` changes the evaluation env's
``CarDynamics`` (wheelbase, steering gain, acceleration limit, drag, actuation lag) and/or adds
bounded Gaussian observation/action noise (``torchrl_park.models.noise.BoundedNoiseTransform``,
drawn from its own generator, reseeded per evaluation episode). The layouts do not change:
a perturbed env with the same seed draws the same lot and start pose as the nominal one.

``size`` is the perturbation's severity on a common 0..1 scale (0 nominal, 0.5 mild, 1 severe)
so that one success-vs-mismatch curve can pool different kinds of error.

Only ParkingEnv's dynamics are perturbable; on highway-env (``HighwayParkingConfig``) only the
noise perturbations apply (``applies_to`` says which).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.envs.simulator import ParkingConfig

PERTURBABLE = ("wheelbase", "steering_gain", "max_acceleration", "drag", "actuation_lag")
"""CarDynamics fields the suite changes."""
NOISE_BOUND_SIGMAS = 3.0
"""Noise draws are projected onto the L2 ball of radius ``NOISE_BOUND_SIGMAS * sigma``."""
PARKING_ENV = "parking"
HIGHWAY_ENV = "highway"


@dataclass(frozen=True)
class Perturbation:
    """One evaluation condition of the suite."""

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
        for name in ("obs_noise", "action_noise", "size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Perturbation.{name} must be a finite number >= 0, got {value!r}")

    @property
    def has_noise(self) -> bool:
        return self.obs_noise > 0 or self.action_noise > 0

    def applies_to(self, env_kind: str) -> bool:
        """Whether the perturbation can be applied to ``"parking"`` or ``"highway"`` envs."""
        if env_kind not in (PARKING_ENV, HIGHWAY_ENV):
            raise ValueError(f"env_kind must be {PARKING_ENV!r} or {HIGHWAY_ENV!r}, got {env_kind!r}")
        return env_kind == PARKING_ENV or not self.dynamics_changes

    def apply(self, config: ParkingConfig) -> ParkingConfig:
        """``config`` with its car's dynamics changed (noise is added by the env factory)."""
        if not isinstance(config, ParkingConfig):
            raise TypeError(f"Perturbation.apply needs a ParkingConfig, got {type(config).__name__}")
        if not self.dynamics_changes:
            return config
        return dataclasses.replace(config, dynamics=config.dynamics.replace(**self.dynamics_changes))


NOMINAL = Perturbation("nominal")


def default_suite(quick: bool = False, nominal: CarDynamics | None = None) -> list[Perturbation]:
    """Nominal, each parameter singly at a mild (size 0.5) and severe (1.0) level, observation
    and action noise, and all of them combined. ``quick`` keeps nominal, two severe single
    perturbations and the severe combination (4 conditions)."""
    car = nominal or CarDynamics()
    levels = {  # name: (mild, severe) absolute values or noise sigmas
        "wheelbase": (car.wheelbase * 1.10, car.wheelbase * 1.25),
        "steering_gain": (car.steering_gain * 0.85, car.steering_gain * 0.70),
        "max_acceleration": (car.max_acceleration * 0.80, car.max_acceleration * 0.60),
        "drag": (car.drag + 0.2, car.drag + 0.5),
        "actuation_lag": (car.actuation_lag + 0.1, car.actuation_lag + 0.25),
        "obs_noise": (0.05, 0.15),
        "action_noise": (0.1, 0.25),
    }
    suite = [NOMINAL]
    for level, size in (("mild", 0.5), ("severe", 1.0)):
        index = 0 if level == "mild" else 1
        combined_dynamics = {}
        for key, values in levels.items():
            value = values[index]
            if key in PERTURBABLE:
                combined_dynamics[key] = value
                suite.append(Perturbation(f"{key}_{level}", {key: value}, size=size))
            else:
                suite.append(Perturbation(f"{key}_{level}", size=size, **{key: value}))
        suite.append(Perturbation(f"combined_{level}", combined_dynamics, size=size,
                                  obs_noise=levels["obs_noise"][index],
                                  action_noise=levels["action_noise"][index]))
    if quick:
        keep = ("nominal", "steering_gain_severe", "action_noise_severe", "combined_severe")
        suite = [p for p in suite if p.name in keep]
    return suite


def select(suite: list[Perturbation], names) -> list[Perturbation]:
    """The perturbations of ``suite`` called ``names`` (in that order); unknown -> ValueError."""
    by_name = {p.name: p for p in suite}
    names = [names] if isinstance(names, str) else list(names)
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"unknown perturbation(s) {unknown}; allowed: {list(by_name)}")
    return [by_name[n] for n in names]


def env_kind(config) -> str:
    """``"parking"`` for a ParkingConfig, ``"highway"`` for a HighwayParkingConfig."""
    if isinstance(config, ParkingConfig):
        return PARKING_ENV
    from torchrl_park.envs.highway import HighwayParkingConfig

    if isinstance(config, HighwayParkingConfig):
        return HIGHWAY_ENV
    raise TypeError(f"config must be a ParkingConfig or HighwayParkingConfig, got {type(config).__name__}")


@dataclass(frozen=True)
class EnvFactory:
    """A picklable ``() -> EnvBase`` for one (env config, perturbation): worker processes and
    Ray tasks build their own env from it."""

    config: object
    """ParkingConfig or HighwayParkingConfig of the nominal env."""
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
        kind = env_kind(self.config)
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int) or self.batch_size < 0:
            raise ValueError(f"EnvFactory.batch_size must be an int >= 0, got {self.batch_size!r}")
        if not self.perturbation.applies_to(kind):
            raise ValueError(f"perturbation {self.perturbation.name!r} changes the car dynamics "
                             f"{sorted(self.perturbation.dynamics_changes)}, which highway-env's env "
                             "does not expose; only noise perturbations apply to it")

    @property
    def kind(self) -> str:
        return env_kind(self.config)

    def __call__(self):
        if self.kind == PARKING_ENV:
            from torchrl_park.envs.parking import ParkingEnv

            env = ParkingEnv(config=self.perturbation.apply(self.config), seed=self.seed,
                             device=self.device,
                             batch_size=(self.batch_size,) if self.batch_size else ())
        else:
            import functools

            from torchrl.envs import SerialEnv

            from torchrl_park.envs.highway import HighwayParkingEnv

            if self.batch_size:
                env = SerialEnv(self.batch_size, functools.partial(HighwayParkingEnv, self.config, seed=None,
                                                                   device=self.device), device=self.device)
                env.set_seed(self.seed)
            else:
                env = HighwayParkingEnv(self.config, seed=self.seed, device=self.device)
        if not self.perturbation.has_noise:
            return env
        from torchrl.envs import TransformedEnv

        from torchrl_park.models.noise import BoundedGaussianNoise, BoundedNoiseTransform

        def noise(sigma):
            return BoundedGaussianNoise(sigma=sigma, epsilon=NOISE_BOUND_SIGMAS * sigma)

        transform = BoundedNoiseTransform(observation_noise=noise(self.perturbation.obs_noise),
                                          action_noise=noise(self.perturbation.action_noise),
                                          seed=self.seed)
        return TransformedEnv(env, transform)


def make_env_factory(base_config, perturbation: Perturbation = NOMINAL, seed: int = 0,
                     device: str = "cpu", batch_size: int = 0) -> EnvFactory:
    """The env factory of ``base_config`` (ParkingConfig or HighwayParkingConfig) under
    ``perturbation``; ``batch_size > 0`` builds a batched ParkingEnv (or a SerialEnv of
    HighwayParkingEnvs). A highway config with a dynamics perturbation raises ValueError."""
    if not isinstance(perturbation, Perturbation):
        raise TypeError(f"perturbation must be a Perturbation, got {type(perturbation).__name__}")
    return EnvFactory(base_config, perturbation, seed, str(device), batch_size)

"""The dynamics-mismatch suite: evaluation envs whose car differs from the one models trained on.

Models are fitted on nominal dynamics; each ``Perturbation`` changes the evaluation env's
``CarDynamics`` (wheelbase, steering gain, acceleration limit, drag, actuation lag) and/or adds
bounded Gaussian observation/action noise (``torchrl_park.models.noise.BoundedNoiseTransform``,
drawn from its own generator, reseeded per evaluation episode). The layouts do not change:
a perturbed env with the same seed draws the same lot and start pose as the nominal one.

``size`` is the perturbation's severity on a common 0..1 scale (0 nominal, 0.5 mild, 1 severe)
so that one success-vs-mismatch curve can pool different kinds of error.

Only ParkingEnv's dynamics are perturbable; on highway-env only the noise perturbations apply
(``Perturbation.applies_to`` says which). The ``Perturbation`` type and the env factory that
applies it live in the env registry (``torchrl_park.envs.registry``).
"""

from __future__ import annotations

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.envs.registry import NOMINAL, PERTURBABLE, Perturbation

__all__ = ["NOMINAL", "PERTURBABLE", "Perturbation", "default_suite", "select", "unknown_car"]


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


def unknown_car(nominal: CarDynamics | None = None) -> Perturbation:
    """The unknown-car protocol: every evaluation episode draws its own car (from the episode's
    seed, so the same episode always gets the same car) that no model was trained on, uniformly
    from wheelbase +-15%, steering gain 0.7-1.2, acceleration limit x0.6-1.2, drag +0..+0.5 (1/s)
    and actuation lag +0..+0.25 s around ``nominal``. ParkingEnv only."""
    car = nominal or CarDynamics()
    ranges = {
        "wheelbase": (car.wheelbase * 0.85, car.wheelbase * 1.15),
        "steering_gain": (0.7, 1.2),
        "max_acceleration": (car.max_acceleration * 0.6, car.max_acceleration * 1.2),
        "drag": (car.drag, car.drag + 0.5),
        "actuation_lag": (car.actuation_lag, car.actuation_lag + 0.25),
    }
    return Perturbation("unknown_car", randomization=ranges, size=1.0)

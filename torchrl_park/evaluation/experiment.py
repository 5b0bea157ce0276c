"""The one experiment builder: env -> data -> fitted world model(s) -> planner.

Both recipes build through here: ``recipes/benchmark.py`` runs every catalogue method as jobs,
``recipes/robust_mpc.py`` runs one job of one method (optionally with changed fields), so the
main job shows exactly what the benchmark measures.

An :class:`ExperimentSpec` names the choices (model kind and set size, training schedule and
noise, planner and its budget); :func:`prepare` turns (spec, env, training seed) into a picklable
artifact (the fitted weights and a few numbers), :func:`build_policy` turns it into the planner.
Every learned method collects its data with the same call and seed (random actions, action
repeat 2), so all of them see the *same* transitions for an (env, training seed).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from torchrl_park.cli import check_choice
from torchrl_park.envs.registry import EnvSpec
from torchrl_park.models.factory import MODEL_KINDS
from torchrl_park.planning.factory import CEM_PLANNERS, PLANNER_KINDS, SET_PLANNERS

if TYPE_CHECKING:  # pragma: no cover
    from torchrl_park.evaluation.methods import MethodContext

NUM_TRANSITIONS = 2000
"""Random transitions per (env, training seed) (the <= 2,000 budget of the report's setting)."""
QUICK_TRANSITIONS = 400
"""... in quick mode."""
COLLECTION_BATCH = 8
"""ParkingEnv lots collected side by side (faster; the transitions do not depend on it)."""
ACTION_REPEAT = 2
"""Random-policy action repeat (as in the highway-env notebook)."""
VAL_FRACTION = 0.2
"""Episodes held out for early stopping and the interval planner's noise bound."""
QUICK_EPOCHS = 40
"""Training epochs in quick mode (full mode: ``TrainConfig`` defaults, 300 with early stop)."""
QUICK_NOTEBOOK_EPOCHS = 200
"""Full-batch epochs of the notebook schedule in quick mode (full mode: 1500)."""
QUICK_CEM = {"population": 40, "iterations": 2}
"""Improved-CEM overrides in quick mode."""
QUICK_DROP_BUDGET = 24
"""DROP leaf expansions per decision in quick mode (full mode: ``default_drop``'s)."""
INTERVAL_QUANTILE = 0.9
"""The interval planner's per-step state noise bound is this quantile of the held-out
one-step error, per state dim (the worst member's for a set): the model's own measured error,
not a tuned number. (One bound for all dims, their max, made every 1.6 s box "may crash" in a
lot: the velocity error, the largest, was also added to positions and cos/sin.)"""
VAL_HORIZONS = (10, 25, 50)
"""Open-loop horizons of the held-out model error kept in the artifact."""
TRAININGS = ("default", "notebook", "full_batch")
CEMS = ("improved", "notebook", "notebook_5_steps")
COSTS = ("ours", "goal")
ORACLE_SET = (
    {},
    {"wheelbase": 1.10, "steering_gain": 0.90},
    {"wheelbase": 0.90, "steering_gain": 1.10},
    {"max_acceleration": 0.80, "drag": 1.5},
    {"max_acceleration": 1.20, "drag": 0.5},
)
"""Multiplicative changes of the env's exact car for the oracle's model set (robust and DROP
planners): a +-10% box on the geometry and +-20% on the actuation around nominal, chosen a
priori, not on the evaluation suite (``models.factory.exact_model_set``)."""


@dataclass(frozen=True)
class ExperimentSpec:
    """The choices that make a method; every field is validated against the others."""

    model: str = "prior_residual"
    """World model kind (``models.factory.MODEL_KINDS``); ``oracle`` is the env's exact car (a
    robust or DROP planner then gets ``ORACLE_SET``'s exact cars around it)."""
    ensemble_size: int = 1
    """Members of the learned model set (bootstrapped); 1 = one model."""
    planner: str = "cem"
    """``planning.factory.PLANNER_KINDS``: cem (nominal), robust (worst case), interval, drop."""
    training: str = "default"
    """``TRAININGS``: ``default`` (minibatches, early stop on the held-out episodes, best epoch),
    ``notebook`` (the highway-env notebook exactly: every transition, full batch, 1500 epochs,
    last epoch, MSE in its normalised units, the model working in them) or ``full_batch`` (the
    notebook's schedule on the training split, best validation epoch, metres: what the project
    called "notebook" before)."""
    cem: str = "improved"
    """``CEMS``: ``improved`` (ours), ``notebook`` (5 knots each held 5 steps, population 100,
    top-k 10, 5 iterations) or ``notebook_5_steps`` (the same with a 5-step horizon, no hold)."""
    cost: str = "ours"
    """``COSTS``: ``ours`` (goal reward, absorbing crash against the observed obstacles, -2
    floor, the lattice cost-to-go) or ``goal`` (the notebook's: the plain goal reward only)."""
    cost_to_go_weight: float | None = None
    """Weight of the cost-to-go with ``cost="ours"`` (None = ``CostConfig``'s 1.5; 0 = off)."""
    obs_noise: tuple[float, float] | None = None
    """(sigma, L2 bound epsilon) of the bounded Gaussian training noise on the observation."""
    action_noise: tuple[float, float] | None = None
    """(sigma, L2 bound epsilon) of the training noise on the normalised action."""
    horizon: int | None = None
    """CEM horizon in decisions (None = the preset's)."""
    population: int | None = None
    """CEM candidates per iteration (None = the preset's)."""
    iterations: int | None = None
    """CEM iterations per decision (None = the preset's)."""
    num_transitions: int | None = None
    """Random transitions to fit on (None = ``NUM_TRANSITIONS``, ``QUICK_TRANSITIONS`` in quick mode)."""

    def __post_init__(self):
        check_choice("model", self.model, MODEL_KINDS)
        check_choice("planner", self.planner, PLANNER_KINDS)
        _check_int("ensemble_size", self.ensemble_size, 1)
        for name in ("horizon", "population", "iterations", "num_transitions"):
            value = getattr(self, name)
            if value is not None:
                _check_int(name, value, 100 if name == "num_transitions" else 1)
        for name in ("obs_noise", "action_noise"):
            value = getattr(self, name)
            if value is not None:
                if (not isinstance(value, tuple) or len(value) != 2
                        or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in value)):
                    raise ValueError(f"{name} must be None or (sigma, epsilon) with both finite and > 0, got {value!r}")
        if self.model == "oracle":
            for name, unused in (("ensemble_size", self.ensemble_size != 1),
                                 ("num_transitions", self.num_transitions is not None),
                                 ("training", self.training != "default"),
                                 ("obs_noise", self.obs_noise is not None),
                                 ("action_noise", self.action_noise is not None)):
                if unused:
                    raise ValueError(f"{name} has no effect with model 'oracle' (the exact car is not "
                                     f"fitted; robust/drop plan over ORACLE_SET's exact cars)")
        elif self.planner in SET_PLANNERS and self.ensemble_size < 2:
            raise ValueError(f"planner {self.planner!r} is robust over a model set: ensemble_size must be "
                             f">= 2 with a learned model, got {self.ensemble_size}")
        if self.planner not in CEM_PLANNERS:
            for name in ("horizon", "population", "iterations"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{name} is a CEM option; planner {self.planner!r} does not use it")
        check_choice("training", self.training, TRAININGS)
        check_choice("cem", self.cem, CEMS)
        check_choice("cost", self.cost, COSTS)
        if self.cem != "improved" and (self.planner != "cem" or any(
                getattr(self, n) is not None for n in ("horizon", "population", "iterations"))):
            raise ValueError(f"cem {self.cem!r} is the notebook's fixed nominal CEM: planner must be 'cem' and "
                             "horizon/population/iterations unset")
        if self.cost_to_go_weight is not None:
            if self.cost != "ours":
                raise ValueError(f"cost_to_go_weight is part of cost 'ours'; cost {self.cost!r} has no cost-to-go")
            if not (isinstance(self.cost_to_go_weight, (int, float)) and math.isfinite(self.cost_to_go_weight)
                    and self.cost_to_go_weight >= 0):
                raise ValueError(f"cost_to_go_weight must be None or finite and >= 0, got {self.cost_to_go_weight!r}")

    @property
    def learned(self) -> bool:
        return self.model != "oracle"

    def replace(self, **changes) -> ExperimentSpec:
        return dataclasses.replace(self, **changes)


def _check_int(name: str, value, least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise ValueError(f"{name} must be an int >= {least}, got {value!r}")


# ---- pieces ------------------------------------------------------------------------------------
def model_dynamics(env: EnvSpec):
    """What ``make_world_model`` is told about the env's car: ``HighwayVehicleParams`` on
    highway-env (the prior's structure and documented limits; its *values* are learned), None on
    ParkingEnv (``PriorResidualModel``'s defaults). With ParkingEnv's structure (slip-direction
    velocity, 3 m/s cap) the prior's held-out one-step MSE on highway-env was 0.72 against 0.0065
    with highway-env's (training data of seed 0; no evaluation episode involved)."""
    if env.kind == "highway":
        from torchrl_park.models.highway_vehicle import HighwayVehicleParams

        return HighwayVehicleParams.from_config(env.config)
    return None


def exact_dynamics(env: EnvSpec):
    """The env's own car: its nominal ``CarDynamics`` (ParkingEnv) or ``HighwayVehicleParams``."""
    return model_dynamics(env) or env.dynamics


def collect(env: EnvSpec, seed: int, quick: bool = False, num_transitions: int | None = None, progress=False,
            collection_seed: int | None = None, perturbation=None):
    """Random transitions (random actions with action repeat) of ``env``: by default the training
    data of training seed ``seed``, collected from ``seeds.training_data_seed(seed)`` (the same
    for every method); ``collection_seed`` / ``perturbation`` collect other data the same way
    (held-out report data, calibration data, a perturbed car)."""
    from torchrl_park.data import collect_transitions
    from torchrl_park.envs.registry import NOMINAL
    from torchrl_park.evaluation.seeds import training_data_seed

    batch = COLLECTION_BATCH if env.kind == "parking" else 0
    n = num_transitions or (QUICK_TRANSITIONS if quick else NUM_TRANSITIONS)
    start = training_data_seed(seed) if collection_seed is None else int(collection_seed)
    factory = env.factory(perturbation or NOMINAL, seed=start, batch_size=batch)
    return collect_transitions(factory, n, seed=start, action_repeat=ACTION_REPEAT, progress=progress)


def train_config(spec: ExperimentSpec, seed: int, quick: bool, device: str = "cpu"):
    from torchrl_park.models.train import TrainConfig

    if spec.training != "default":
        quick_epochs = {"epochs": QUICK_NOTEBOOK_EPOCHS} if quick else {}
        if spec.training == "notebook":
            return TrainConfig.notebook(seed=seed, device=device, **quick_epochs)
        return TrainConfig.notebook(seed=seed, device=device, keep_best=True, loss_scale=None, **quick_epochs)
    return TrainConfig(seed=seed, device=device, **({"epochs": QUICK_EPOCHS} if quick else {}))


def new_model(spec: ExperimentSpec, env: EnvSpec, seed: int):
    """The unfitted model (or set) of ``spec`` on ``env``; for the oracle, the exact car (or, for
    robust/DROP, ``ORACLE_SET``'s exact cars)."""
    from torchrl_park.models.factory import exact_model_set, make_world_model

    if not spec.learned:
        if spec.planner in SET_PLANNERS:
            return exact_model_set(exact_dynamics(env), ORACLE_SET, env.dt)
        return make_world_model("oracle", dt=env.dt, dynamics=exact_dynamics(env))
    kwargs = {}
    if spec.training == "notebook" and spec.model == "structured":
        from torchrl_park.models.train import NOTEBOOK_STATE_SCALE

        kwargs["state_scale"] = NOTEBOOK_STATE_SCALE  # the notebook's model works in its units
    return make_world_model(spec.model, ensemble_size=spec.ensemble_size, seed=seed, dt=env.dt,
                            dynamics=model_dynamics(env), **kwargs)


def prepare(spec: ExperimentSpec, env: EnvSpec, seed: int, quick: bool = False, device: str = "cpu",
            progress: bool = False) -> dict:
    """Collect, fit the spec's model (or set) and return a picklable artifact: the weights, the
    loss history, held-out errors (one-step MSE, per-dim q90 for the interval bound, open-loop
    position error) and timings. Seeded by ``seed`` alone."""
    import torch

    from torchrl_park.data import split_by_episode
    from torchrl_park.models.noise import BoundedGaussianNoise, NoiseAugmentation
    from torchrl_park.models.train import fit_world_model, one_step_mse, open_loop_error

    if not spec.learned:
        raise ValueError("model 'oracle' has nothing to prepare")
    started = time.perf_counter()
    data = collect(env, seed, quick, spec.num_transitions, progress=progress)
    train, val = split_by_episode(data, VAL_FRACTION, seed=seed)
    if spec.training == "notebook":
        train = val = data  # the notebook fits every transition; its validation split is only plotted
    model = new_model(spec, env, seed)
    augmentation = None
    if spec.obs_noise or spec.action_noise:
        augmentation = NoiseAugmentation(
            observation=BoundedGaussianNoise(*spec.obs_noise) if spec.obs_noise else BoundedGaussianNoise(),
            action=BoundedGaussianNoise(*spec.action_noise) if spec.action_noise else BoundedGaussianNoise(),
            seed=seed)
    history = fit_world_model(model, train, val, train_config(spec, seed, quick, device), noise=augmentation,
                              progress=progress)
    model = model.cpu()
    with torch.no_grad():
        pred = model(val.get("observation"), val.get("action"))
        err = (pred - val.get(("next", "observation"))).abs()
        err = err.amax(0) if spec.ensemble_size > 1 else err  # worst member
        state_epsilon = torch.quantile(err.reshape(-1, err.shape[-1]), INTERVAL_QUANTILE, dim=0).tolist()
    multi = open_loop_error(model, val, horizons=VAL_HORIZONS)
    car = getattr(model, "stacked", model)  # a set's member-stacked parameters: their mean
    fitted = ({k: float(v.detach().double().mean()) for k, v in car.physical_params().items()}
              if hasattr(car, "physical_params") else {})
    return {"model": spec.model, "ensemble_size": spec.ensemble_size, "fitted_car": fitted,
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "transitions": int(data.shape[0]), "epochs": len(history.val_loss),
            "train_loss": list(history.train_loss), "val_loss": list(history.val_loss),
            "val_mse": one_step_mse(model, val), "state_epsilon": state_epsilon,
            "val_open_loop": {h: {"mse": float(multi[h]["mse"]), "position_error": float(multi[h]["position_error"])}
                              for h in VAL_HORIZONS},
            "prepare_seconds": time.perf_counter() - started}


def load_model(spec: ExperimentSpec, env: EnvSpec, seed: int, artifact: dict | None, device: str = "cpu"):
    """The spec's model on ``device``: rebuilt from ``artifact`` (learned) or exact (oracle)."""
    model = new_model(spec, env, seed)
    if spec.learned:
        if not isinstance(artifact, dict) or "state_dict" not in artifact:
            raise ValueError(f"a learned model needs the artifact of its prepare step, got {type(artifact).__name__}")
        model.load_state_dict(artifact["state_dict"])
    return model.to(device).eval()


def build_policy(spec: ExperimentSpec, env: EnvSpec, seed: int, artifact: dict | None = None,
                 quick: bool = False, device: str = "cpu", compile: bool = False, planner_seed: int | None = None):
    """The planner of ``spec`` on its (fitted) model, with the env's cost and brake fallback;
    ``compile``: its rollouts through ``torch.compile`` (``planning.compiled``); ``planner_seed``:
    the seed of its sampling (None: ``seed``, the model's training seed)."""
    from torchrl_park.planning.cem import CEMConfig
    from torchrl_park.planning.factory import default_cem, default_drop, make_planner
    from torchrl_park.planning.fallback import BrakePolicy
    from torchrl_park.planning.rollout import IntervalConfig

    model = load_model(spec, env, seed, artifact, device)
    sampling = seed if planner_seed is None else planner_seed
    overrides = {k: v for k, v in (("horizon", spec.horizon), ("population", spec.population),
                                   ("iterations", spec.iterations)) if v is not None}
    cem = drop = interval = None
    if spec.planner == "drop":
        drop = default_drop(env.dt, **({"budget": QUICK_DROP_BUDGET} if quick else {}))
    elif spec.cem == "notebook":
        cem = CEMConfig.notebook(seed=sampling)
    elif spec.cem == "notebook_5_steps":
        cem = CEMConfig.notebook(seed=sampling, horizon=5, action_repeat=1)
    else:
        cem = default_cem(spec.planner, seed=sampling, dt=env.dt, **{**(QUICK_CEM if quick else {}), **overrides})
    if spec.planner == "interval":
        eps = tuple(float(e) for e in artifact["state_epsilon"]) if spec.learned else 0.0
        interval = IntervalConfig(state_epsilon=eps)
    max_acceleration = (env.dynamics.max_acceleration if env.dynamics is not None
                        else exact_dynamics(env).max_acceleration)
    return make_planner(spec.planner, model, cem=cem, cost=planning_cost(spec, env, model), interval=interval,
                        drop=drop, device=device, fallback=BrakePolicy.to_stop(max_acceleration, env.dt),
                        compile=compile)


def turning_geometry(model, env: EnvSpec) -> tuple[float, float]:
    """(wheelbase, full-lock steering) the cost-to-go lattice turns with: the *model's* car — the
    fitted physics prior's (a set's mean), the exact car's for the oracle — never the env's
    for a learned model; models without a car (structured, residual) get the prior's generic
    starting car (``world_models.GENERIC_CAR``)."""
    from torchrl_park.models.bicycle import KinematicBicycleModel
    from torchrl_park.models.highway_vehicle import HighwayVehicleModel
    from torchrl_park.models.world_models import GENERIC_CAR

    inner = getattr(model, "stacked", None)
    if inner is None and getattr(model, "num_members", 0):
        members = list(getattr(model, "members", []) or [])
        inner = members[0] if members else None
    car = inner if inner is not None else model
    if hasattr(car, "turning_geometry"):
        return car.turning_geometry()
    if isinstance(car, (KinematicBicycleModel, HighwayVehicleModel)):
        exact = exact_dynamics(env)
        wheelbase = getattr(exact, "wheelbase", None) or exact.length
        return float(wheelbase), min(float(getattr(exact, "steering_gain", 1.0)), 1.0) * float(exact.max_steering)
    return GENERIC_CAR.wheelbase, min(GENERIC_CAR.steering_gain, 1.0) * GENERIC_CAR.max_steering


def planning_cost(spec: ExperimentSpec, env: EnvSpec, model):
    """The planner's cost: ours (the env's goal weights, crash against the observed obstacles,
    the cost-to-go with the model's turning geometry) or the notebook's plain goal reward."""
    from torchrl_park.planning.cost import CostConfig
    from torchrl_park.planning.cost_to_go import CostToGoConfig

    if spec.cost == "goal":
        return CostConfig.for_env(env, collision=False, cost_to_go_weight=0.0, reward_floor=math.inf)
    wheelbase, max_steering = turning_geometry(model, env)
    overrides = {"cost_to_go": CostToGoConfig(wheelbase=wheelbase, max_steering=max_steering)}
    if spec.cost_to_go_weight is not None:
        overrides["cost_to_go_weight"] = float(spec.cost_to_go_weight)
    return CostConfig.for_env(env, **overrides)


# ---- the method catalogue's glue (module-level, so methods pickle by reference) ---------------
def prepare_method(ctx: MethodContext) -> dict:
    return prepare(ctx.experiment, ctx.env, ctx.seed, ctx.quick, ctx.device)


def build_method(ctx: MethodContext):
    return build_policy(ctx.experiment, ctx.env, ctx.seed, ctx.artifact, ctx.quick, ctx.device, ctx.compile,
                        planner_seed=ctx.planner_seed)

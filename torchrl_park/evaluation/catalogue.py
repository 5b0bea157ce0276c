"""The real methods of the benchmark (issue 7), registered on import.

Every learned method collects its data once per (env, training seed) with the same call
(``collect_transitions``: random actions, action repeat 2, ``NUM_TRANSITIONS`` transitions,
``QUICK_TRANSITIONS`` in quick mode) and the same seed, so all of them see the *same*
transitions: the data budget is equal by construction. Artifacts are plain dicts (model kind,
ensemble size, state dict, a few numbers) so they pickle into worker processes and Ray tasks.

==================  ===========================================  ==========================
method              model                                        planner
==================  ===========================================  ==========================
notebook            StructuredModel, notebook schedule           CEM, notebook settings
residual+cem        ResidualModel                                improved CEM
residual+noise+cem  ResidualModel, bounded-noise training loss   improved CEM
prior+cem           PriorResidualModel [1]                       improved CEM
ensemble+robust     5 x PriorResidualModel (bootstrapped) [1]    robust CEM (min over set)
interval            PriorResidualModel [1]                       interval-hull CEM
drop                5 x PriorResidualModel (bootstrapped) [1]    DROP
oracle+cem          the env's exact car [2]                      improved CEM
oracle+robust       5 exact cars around nominal (ambiguity set)  robust CEM
==================  ===========================================  ==========================

[1] On highway-env with highway-env's prior structure, learned values (``model_dynamics``).
[2] ParkingEnv: KinematicBicycleModel(nominal CarDynamics); highway-env: HighwayVehicleModel
    (its own Vehicle.step kinematics). Free space only: walls and cars are the cost's job.

Why a physics-prior ensemble for the robust planners: its members differ in *fitted physical
parameters* (wheelbase, steering gain, acceleration, drag) plus a bounded residual, which is
the parametric ambiguity set of Leurent et al.; members of a residual-MLP ensemble agree on the
data and disagree arbitrarily off it, and their interval bounds are too loose to plan with.
"""

from __future__ import annotations

import dataclasses
import time

import torch

from torchrl_park.evaluation.methods import Method, MethodContext, register_method

NUM_TRANSITIONS = 2000
"""Random transitions per (env, training seed) in full mode (the issue's <= 2,000 budget)."""
QUICK_TRANSITIONS = 400
"""... and in quick mode."""
ACTION_REPEAT = 2
"""Random-policy action repeat (as in the highway-env notebook)."""
VAL_FRACTION = 0.2
"""Episodes held out for early stopping and the interval planner's noise bound."""
ENSEMBLE_SIZE = 5
"""Members of the learned model set of ensemble+robust and drop."""
QUICK_EPOCHS = 40
"""Training epochs in quick mode (full mode: ``TrainConfig`` defaults, 300 with early stop)."""
QUICK_NOTEBOOK_EPOCHS = 200
"""Full-batch epochs of the notebook schedule in quick mode (full mode: 1500)."""
QUICK_CEM = {"population": 40, "iterations": 2}
"""Improved-CEM overrides in quick mode."""
QUICK_DROP_BUDGET = 24
"""DROP leaf expansions per decision in quick mode (full mode: ``default_drop``'s)."""
TRAIN_NOISE_OBS = (0.02, 0.06)
"""(sigma, L2 bound epsilon) of the training noise on the observation (m, m/s, cos/sin units)."""
TRAIN_NOISE_ACTION = (0.05, 0.15)
"""(sigma, L2 bound epsilon) of the training noise on the normalised action."""
INTERVAL_QUANTILE = 0.9
"""The interval planner's per-step state noise bound is this quantile of the held-out
one-step error, per state dim: the model's own measured error, not a tuned number. (One bound
for all dims, their max, made every 1.6 s box "may crash" in a lot: the velocity error, the
largest, was also added to positions and cos/sin.)"""
REPORT_TRANSITIONS = 600
"""Transitions of the perturbed env collected (tuning seeds) for the multi-step model error."""
QUICK_REPORT_TRANSITIONS = 200
REPORT_HORIZONS = (10, 25, 50)
ORACLE_SET = (
    {},
    {"wheelbase": 1.10, "steering_gain": 0.90},
    {"wheelbase": 0.90, "steering_gain": 1.10},
    {"max_acceleration": 0.80, "drag": 1.5},
    {"max_acceleration": 1.20, "drag": 0.5},
)
"""Multiplicative changes of the nominal CarDynamics for oracle+robust's five bicycles (a
+-10% box on the geometry and +-20% on the actuation around nominal; chosen a priori, not on
the evaluation suite). ``drag`` multiplies ``drag + 0.1`` so a zero nominal drag still varies.
On highway-env the same factors act on ``HighwayVehicleParams`` (see ``HIGHWAY_ORACLE_FIELDS``;
it has no drag)."""
HIGHWAY_ORACLE_FIELDS = {"wheelbase": "length", "steering_gain": "max_steering",
                         "max_acceleration": "max_acceleration"}
"""ORACLE_SET's CarDynamics names -> the HighwayVehicleParams fields they scale."""


# ---- shared pieces --------------------------------------------------------------------------
def cost_config(ctx: MethodContext):
    """The planners' cost: the env's own reward weights and car size."""
    from torchrl_park.planning.cost import HIGHWAY_REWARD_WEIGHTS_METRES, CostConfig
    from torchrl_park.evaluation.runner import env_config

    if ctx.env_kind == "highway":
        return CostConfig(reward_weights=HIGHWAY_REWARD_WEIGHTS_METRES, car_length=5.0, car_width=2.0)
    return CostConfig.from_env_config(env_config(ctx.env_name))


def cem_config(ctx: MethodContext, notebook: bool = False, kind: str = "cem"):
    from torchrl_park.factory import default_cem
    from torchrl_park.planning.planners import CEMConfig

    if notebook:
        return CEMConfig.notebook(seed=ctx.seed)
    return default_cem(kind, seed=ctx.seed, dt=ctx.dt, **(QUICK_CEM if ctx.quick else {}))


def collect(ctx: MethodContext):
    """The (env, seed) dataset every learned method trains on: same call, same seed, same data."""
    from torchrl_park.data import collect_transitions

    factory = ctx.env_factory
    if ctx.env_kind == "parking" and getattr(factory, "batch_size", None) == 0:
        factory = dataclasses.replace(factory, batch_size=8)  # 8 lots side by side: faster
    n = QUICK_TRANSITIONS if ctx.quick else NUM_TRANSITIONS
    return collect_transitions(factory, n, seed=ctx.seed, action_repeat=ACTION_REPEAT, progress=False)


def train_config(ctx: MethodContext, notebook: bool = False):
    from torchrl_park.models.train import TrainConfig

    if notebook:
        return TrainConfig.notebook(seed=ctx.seed, **({"epochs": QUICK_NOTEBOOK_EPOCHS} if ctx.quick else {}))
    return TrainConfig(seed=ctx.seed, **({"epochs": QUICK_EPOCHS} if ctx.quick else {}))


def fit(ctx: MethodContext, kind: str, ensemble_size: int = 1, notebook: bool = False,
        noise: bool = False) -> dict:
    """Collect, fit a ``kind`` model (or ensemble) and return a picklable artifact dict."""
    from torchrl_park.data import split_by_episode
    from torchrl_park.factory import make_world_model
    from torchrl_park.models.noise import BoundedGaussianNoise, NoiseAugmentation
    from torchrl_park.models.train import fit_world_model, one_step_mse

    started = time.perf_counter()
    data = collect(ctx)
    train, val = split_by_episode(data, VAL_FRACTION, seed=ctx.seed)
    model = make_world_model(kind, ensemble_size=ensemble_size, seed=ctx.seed, dt=ctx.dt,
                             dynamics=model_dynamics(ctx))
    augmentation = None
    if noise:
        augmentation = NoiseAugmentation(observation=BoundedGaussianNoise(*TRAIN_NOISE_OBS),
                                         action=BoundedGaussianNoise(*TRAIN_NOISE_ACTION), seed=ctx.seed)
    history = fit_world_model(model, train, val, train_config(ctx, notebook), noise=augmentation,
                              progress=False)
    with torch.no_grad():
        obs, act = val.get("observation"), val.get("action")
        pred = model(obs, act)
        err = (pred - val.get(("next", "observation"))).abs()
        err = err.amax(0) if ensemble_size > 1 else err  # worst member
        state_epsilon = torch.quantile(err.reshape(-1, err.shape[-1]), INTERVAL_QUANTILE, dim=0).tolist()
    return {"kind": kind, "ensemble_size": ensemble_size,
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "transitions": int(data.shape[0]), "epochs": len(history.val_loss),
            "val_mse": one_step_mse(model, val), "state_epsilon": state_epsilon,
            "prepare_seconds": time.perf_counter() - started}


def load_model(ctx: MethodContext):
    """Rebuild the fitted model of ``ctx.artifact`` on ``ctx.device``."""
    from torchrl_park.factory import make_world_model

    art = ctx.artifact
    if not isinstance(art, dict) or "state_dict" not in art:
        raise ValueError(f"method needs the artifact of its prepare step, got {type(art).__name__}")
    model = make_world_model(art["kind"], ensemble_size=art["ensemble_size"], seed=ctx.seed, dt=ctx.dt,
                             dynamics=model_dynamics(ctx))
    model.load_state_dict(art["state_dict"])
    return model.to(ctx.device).eval()


def planner(ctx: MethodContext, kind: str, model, notebook: bool = False, **kwargs):
    from torchrl_park.factory import make_planner

    return make_planner(kind, model, cem=cem_config(ctx, notebook, kind), cost=cost_config(ctx),
                        device=ctx.device, dynamics=ctx.nominal_dynamics, **kwargs)


def oracle_model_set(dynamics, dt: float):
    """An Ensemble of exact models around ``dynamics`` (``CarDynamics`` or
    ``HighwayVehicleParams``), one per entry of ``ORACLE_SET``."""
    from torchrl_park.models.ensemble import Ensemble
    from torchrl_park.models.highway_vehicle import HighwayVehicleParams

    members = []
    for change in ORACLE_SET:
        values = {}
        for name, factor in change.items():
            if isinstance(dynamics, HighwayVehicleParams):
                if name in HIGHWAY_ORACLE_FIELDS:
                    field_name = HIGHWAY_ORACLE_FIELDS[name]
                    values[field_name] = getattr(dynamics, field_name) * factor
            else:
                values[name] = (getattr(dynamics, name) + (0.1 if name == "drag" else 0.0)) * factor
        members.append(exact_car_model(dynamics.replace(**values), dt))
    return Ensemble(members)


def exact_car_model(dynamics, dt: float):
    from torchrl_park.factory import make_world_model

    return make_world_model("oracle", dt=dt, dynamics=dynamics)


def exact_dynamics(ctx: MethodContext):
    """The env's own car: its nominal CarDynamics (ParkingEnv) or HighwayVehicleParams."""
    car = model_dynamics(ctx) or ctx.nominal_dynamics
    if car is None:
        raise ValueError(f"oracle methods need the env's exact dynamics; {ctx.env_name!r} has none")
    return car


# ---- prepare / build / report (module-level so they pickle by reference) ---------------------
def prepare_notebook(ctx):
    return fit(ctx, "structured", notebook=True)


def prepare_residual(ctx):
    return fit(ctx, "residual")


def prepare_residual_noise(ctx):
    return fit(ctx, "residual", noise=True)


def model_dynamics(ctx: MethodContext):
    """What ``make_world_model`` is told about the env's car: ``HighwayVehicleParams`` on
    highway-env (the prior's structure and documented limits; its *values* are learned), None on
    ParkingEnv (``PriorResidualModel``'s defaults). With ParkingEnv's structure (slip-direction
    velocity, 3 m/s cap) the prior's held-out one-step MSE on highway-env was 0.72 against 0.0065
    with highway-env's (training data of seed 0; no evaluation episode involved)."""
    from torchrl_park.models.highway_vehicle import HighwayVehicleParams
    from torchrl_park.evaluation.runner import env_config

    if ctx.env_kind == "highway":
        return HighwayVehicleParams.from_config(env_config(ctx.env_name))
    return None


def prepare_prior_ensemble(ctx):
    return fit(ctx, "prior_residual", ensemble_size=ENSEMBLE_SIZE)


def prepare_prior_residual(ctx):
    return fit(ctx, "prior_residual")


def build_notebook(ctx):
    return planner(ctx, "cem", load_model(ctx), notebook=True)


def build_cem(ctx):
    return planner(ctx, "cem", load_model(ctx))


def build_robust(ctx):
    return planner(ctx, "robust", load_model(ctx))


def build_interval(ctx):
    from torchrl_park.planning.planners import IntervalConfig

    eps = tuple(float(e) for e in ctx.artifact["state_epsilon"])
    return planner(ctx, "interval", load_model(ctx), interval=IntervalConfig(state_epsilon=eps))


def build_drop(ctx):
    from torchrl_park.factory import default_drop

    drop = default_drop(ctx.dt, **({"budget": QUICK_DROP_BUDGET} if ctx.quick else {}))
    return planner(ctx, "drop", load_model(ctx), drop=drop)


def build_oracle_cem(ctx):
    return planner(ctx, "cem", exact_car_model(exact_dynamics(ctx), ctx.dt))


def build_oracle_robust(ctx):
    return planner(ctx, "robust", oracle_model_set(exact_dynamics(ctx), ctx.dt))


def report_model_error(ctx, policy) -> dict:
    """Multi-step open-loop error of the job's model on the *perturbed* env (tuning seeds): the
    median position error after h steps and the fraction of windows whose prediction overflowed."""
    from torchrl_park.data import collect_transitions
    from torchrl_park.evaluation.episodes import TUNING_SEED_BASE
    from torchrl_park.models.train import open_loop_error

    if ctx.eval_env_factory is None:
        return {}
    n = QUICK_REPORT_TRANSITIONS if ctx.quick else REPORT_TRANSITIONS
    data = collect_transitions(ctx.eval_env_factory, n, seed=TUNING_SEED_BASE + ctx.seed,
                               action_repeat=ACTION_REPEAT, progress=False)
    errors = open_loop_error(load_model(ctx), data, horizons=REPORT_HORIZONS)
    out = {}
    for h in REPORT_HORIZONS:  # median over windows (a mean is inf once one window overflows)
        out[f"pos_err_h{h}_m"] = float(errors[h]["position_error_median"])  # NaN: no episode that long
        out[f"diverged_h{h}"] = errors[h]["diverged"] / max(errors[h]["windows"], 1)
    return out


# ---- registry --------------------------------------------------------------------------------
METHOD_SPECS = (
    Method("notebook", "highway-env notebook: structured model (full-batch, 1500 epochs) + notebook CEM",
           build=build_notebook, prepare=prepare_notebook, report=report_model_error),
    Method("residual+cem", "residual MLP model + improved CEM",
           build=build_cem, prepare=prepare_residual, report=report_model_error),
    Method("residual+noise+cem", "residual model trained with bounded Gaussian input noise + improved CEM",
           build=build_cem, prepare=prepare_residual_noise, report=report_model_error),
    Method("prior+cem", "physics-prior+residual model + improved CEM (ensemble+robust's nominal counterpart)",
           build=build_cem, prepare=prepare_prior_residual, report=report_model_error),
    Method("ensemble+robust", "5 bootstrapped physics-prior+residual models + robust CEM (worst member)",
           build=build_robust, prepare=prepare_prior_ensemble, report=report_model_error),
    Method("interval", "physics-prior+residual model + interval-hull CEM (eps = held-out error q90 per dim)",
           build=build_interval, prepare=prepare_prior_residual, report=report_model_error),
    Method("drop", "5 bootstrapped physics-prior+residual models + DROP tree search",
           build=build_drop, prepare=prepare_prior_ensemble, report=report_model_error),
    Method("oracle+cem", "env's exact car (ParkingEnv's bicycle / highway-env's vehicle kinematics) + improved CEM (planner error only)",
           build=build_oracle_cem),
    Method("oracle+robust", "5 exact cars around nominal (+-10% geometry, +-20% actuation) + robust CEM",
           build=build_oracle_robust),
)
for _method in METHOD_SPECS:
    register_method(_method)

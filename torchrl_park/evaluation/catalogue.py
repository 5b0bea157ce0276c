"""The method catalogue: every named method of the benchmark and the main recipe, registered on import.

==================  ===========================================  ==========================
method              model                                        planner (objective)
==================  ===========================================  ==========================
brake / random      scripted floors                              --
rs+tracker / nmpc   the nominal car (what users pick instead)    OMPL Reeds-Shepp + tracker / CasADi NMPC
sac+her             none: model-free SB3 SAC + HER [4]           the trained actor (no planning)
notebook            StructuredModel, notebook schedule           CEM, notebook settings
residual+cem        ResidualModel                                improved CEM (nominal)
residual+noise+cem  ResidualModel, bounded-noise training loss   improved CEM (nominal)
prior+cem           PriorResidualModel [1]                       improved CEM (nominal)
ensemble+robust     5 x PriorResidualModel (bootstrapped) [1]    CEM, worst case over the set
interval            PriorResidualModel [1]                       CEM, interval lower bound
drop                5 x PriorResidualModel (bootstrapped) [1]    DROP
oracle+cem          the env's exact car [2]                      improved CEM (nominal)
oracle+robust       5 exact cars around nominal (ORACLE_SET)     CEM, worst case over the set
adaptive+robust     grey-box car, online confidence set [3]      CEM, SafeNominal
oracle+told         the episode's true car (privileged key)      improved CEM
==================  ===========================================  ==========================

[3] ``evaluation.adaptive_methods``: fitted offline, re-estimated from every transition of the
    episode (robust-adaptive control, Leurent et al.); ParkingEnv only.

[4] ``baselines.sac_her``: trained on the env's gymnasium goal env (50k env steps on ParkingEnv,
    30k on parking-v0; quick: one warm-up episode + 300), checkpoint cached on disk.

[1] On highway-env with highway-env's prior structure, learned values (``experiment.model_dynamics``).
[2] ParkingEnv: KinematicBicycleModel(nominal CarDynamics); highway-env: HighwayVehicleModel
    (its own Vehicle.step kinematics). Free space only: walls and cars are the cost's job.

Why a physics-prior ensemble for the robust planners: its members differ in *fitted physical
parameters* (wheelbase, steering gain, acceleration, drag) plus a bounded residual, which is
the parametric ambiguity set of Leurent et al.; members of a residual-MLP ensemble agree on the
data and disagree arbitrarily off it, and their interval bounds are too loose to plan with.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_park import contract as K
from torchrl_park.evaluation.adaptive_methods import ADAPTIVE_METHODS
from torchrl_park.evaluation.experiment import ACTION_REPEAT, ExperimentSpec
from torchrl_park.evaluation.methods import Method, MethodContext, register_method

if TYPE_CHECKING:  # pragma: no cover
    from torchrl_park.planning.fallback import BrakePolicy

ENSEMBLE_SIZE = 5
"""Members of the learned model set of ensemble+robust and drop."""
TRAIN_NOISE_OBS = (0.02, 0.06)
"""(sigma, L2 bound epsilon) of residual+noise+cem's training noise on the observation (m, m/s, cos/sin units)."""
TRAIN_NOISE_ACTION = (0.05, 0.15)
"""(sigma, L2 bound epsilon) of its training noise on the normalised action."""
REPORT_TRANSITIONS = 600
"""Transitions of the perturbed env collected for the multi-step model error."""
QUICK_REPORT_TRANSITIONS = 200
REPORT_HORIZONS = (10, 25, 50)
REPORTED_CAR = ("wheelbase", "max_acceleration", "drag", "max_speed")
"""Fitted physics-prior parameters reported as relative error against the true nominal car
(and ``fit_full_lock_rel_err``: the steering gain times the prior's fixed limit, the effective
full-lock angle, against the car's)."""


def build_brake(context: MethodContext) -> BrakePolicy:
    """Straight wheels, brake to a stop: the "do nothing safely" floor."""
    from torchrl_park.planning.fallback import BrakePolicy

    return BrakePolicy()


def build_rs_tracker(context: MethodContext):
    """OMPL Reeds-Shepp path (turning radius of the env's nominal car) + pure-pursuit tracker."""
    from torchrl_park.baselines.reeds_shepp import ReedsSheppTrackerPolicy
    from torchrl_park.evaluation.experiment import exact_dynamics

    return ReedsSheppTrackerPolicy(exact_dynamics(context.env), dt=context.env.dt)


def build_nmpc(context: MethodContext, carry_iterate: bool = True):
    """CasADi/IPOPT nonlinear MPC on the nominal car's kinematic bicycle with obstacle constraints."""
    from torchrl_park.baselines.nmpc import NMPCConfig, NonlinearMPCPolicy
    from torchrl_park.evaluation.experiment import exact_dynamics

    return NonlinearMPCPolicy(exact_dynamics(context.env), dt=context.env.dt,
                              config=NMPCConfig(carry_iterate=carry_iterate))


def build_nmpc_restart(context: MethodContext):
    """``nmpc`` without ``carry_iterate``: a solve stopped by its limit is dropped (0.6's restart)."""
    return build_nmpc(context, carry_iterate=False)


def prepare_sac_her(context: MethodContext) -> dict:
    """Train SAC + HER on the env's gymnasium goal env (training seed range), or load the cached checkpoint."""
    from torchrl_park.baselines.sac_her import prepare

    return prepare(context)


def build_sac_her(context: MethodContext):
    """The trained SB3 actor as a contract policy (deterministic action)."""
    from torchrl_park.baselines.sac_her import build

    return build(context)


def report_sac_her(context: MethodContext, policy) -> dict:
    """The training budget next to the success rate: env steps and wall time of the one training
    run (from the checkpoint's record, also when the cached checkpoint was reused)."""
    artifact = context.artifact or {}
    return {"train_env_steps": float(artifact.get("steps", float("nan"))),
            "train_seconds": float(artifact.get("train_seconds", float("nan")))}


def build_random(context: MethodContext):
    """Uniform actions in [-1, 1] (no repeat) from a generator seeded by the sampling seed."""
    import torch

    from torchrl_park.data import RandomActionRepeat

    return RandomActionRepeat(-torch.ones(K.ACTION_DIM), torch.ones(K.ACTION_DIM),
                              action_repeat=1, seed=context.sampling_seed)


def report_model_error(ctx, policy) -> dict:
    """Multi-step open-loop error of the job's model on the *perturbed* env, on held-out data of
    the report seed range (``seeds.report_seed``: disjoint from training, tuning and evaluation
    seeds): the median position error after h steps and the fraction of windows whose
    prediction overflowed."""
    from torchrl_park.data import collect_transitions
    from torchrl_park.evaluation.experiment import load_model
    from torchrl_park.evaluation.seeds import report_seed
    from torchrl_park.models.train import open_loop_error

    if ctx.eval_env_factory is None:
        return {}
    n = QUICK_REPORT_TRANSITIONS if ctx.quick else REPORT_TRANSITIONS
    data = collect_transitions(ctx.eval_env_factory, n, seed=report_seed(ctx.seed),
                               action_repeat=ACTION_REPEAT, progress=False)
    model = load_model(ctx.experiment, ctx.env, ctx.seed, ctx.artifact, ctx.device)
    errors = open_loop_error(model, data, horizons=REPORT_HORIZONS)
    out = {}
    true_car = ctx.env.dynamics  # the nominal car the model was fitted on (ParkingEnv only)
    fitted = (ctx.artifact or {}).get("fitted_car", {})
    if true_car is not None and fitted:
        for name in REPORTED_CAR:
            out[f"fit_{name}_rel_err"] = fitted[name] / getattr(true_car, name) - 1.0
        lock = min(fitted["steering_gain"], 1.0) * fitted["max_steering"]
        out["fit_full_lock_rel_err"] = lock / (min(true_car.steering_gain, 1.0) * true_car.max_steering) - 1.0
    for h in REPORT_HORIZONS:  # median over windows (a mean is inf once one window overflows)
        out[f"pos_err_h{h}_m"] = float(errors[h]["position_error_median"])  # NaN: no episode that long
        out[f"diverged_h{h}"] = errors[h]["diverged"] / max(errors[h]["windows"], 1)
    return out


PRIOR = ExperimentSpec(model="prior_residual")
NOTEBOOK = ExperimentSpec(model="structured", training="notebook", cem="notebook", cost="goal")
"""The highway-env notebook as it is: structured model fitted on every transition (full batch,
1500 epochs, last epoch, normalised units), CEM of 5 knots x 5-step hold (population 100, top-k
10, 5 iterations), the plain goal reward."""
METHOD_SPECS = (
    Method("brake", "scripted: straight wheels, brake to a stop", build=build_brake),
    Method("random", "uniform random actions", build=build_random),
    Method("notebook", "highway-env notebook as it is: structured model (all transitions, full batch, 1500 epochs, "
           "last epoch, normalised units) + its CEM (5 knots x 5 steps) on the plain goal reward",
           experiment=NOTEBOOK, report=report_model_error),
    Method("structured+cem", "the notebook's structured model + improved CEM with our cost (2x2: model vs planner)",
           experiment=NOTEBOOK.replace(cem="improved", cost="ours"), report=report_model_error),
    Method("prior+notebook-cem", "physics-prior+residual model + the notebook's CEM on the plain goal reward (2x2)",
           experiment=PRIOR.replace(cem="notebook", cost="goal"), report=report_model_error),
    Method("structured+5-step-cem", "structured model (full batch, 1500 epochs, best epoch, metres) + 5-step CEM "
           "with our cost: what this project called 'notebook' before",
           experiment=ExperimentSpec(model="structured", training="full_batch", cem="notebook_5_steps"),
           report=report_model_error),
    Method("residual+cem", "residual MLP model + improved CEM",
           experiment=ExperimentSpec(model="residual"), report=report_model_error),
    Method("residual+noise+cem", "residual model trained with bounded Gaussian input noise + improved CEM",
           experiment=ExperimentSpec(model="residual", obs_noise=TRAIN_NOISE_OBS, action_noise=TRAIN_NOISE_ACTION),
           report=report_model_error),
    Method("prior+cem", "physics-prior+residual model + improved CEM (ensemble+robust's nominal counterpart)",
           experiment=PRIOR, report=report_model_error),
    Method("ensemble+robust", "5 bootstrapped physics-prior+residual models + robust CEM (worst member)",
           experiment=PRIOR.replace(ensemble_size=ENSEMBLE_SIZE, planner="robust"), report=report_model_error),
    Method("interval", "physics-prior+residual model + interval-hull CEM (eps = held-out error q90 per dim)",
           experiment=PRIOR.replace(planner="interval"), report=report_model_error),
    Method("drop", "5 bootstrapped physics-prior+residual models + DROP tree search",
           experiment=PRIOR.replace(ensemble_size=ENSEMBLE_SIZE, planner="drop"), report=report_model_error),
    Method("oracle+cem", "env's exact car (ParkingEnv's bicycle / highway-env's vehicle kinematics) + improved CEM (planner error only)",
           experiment=ExperimentSpec(model="oracle")),
    Method("oracle+robust", "5 exact cars around nominal (+-10% geometry, +-20% actuation) + robust CEM",
           experiment=ExperimentSpec(model="oracle", planner="robust")),
    Method("rs+tracker", "classical: OMPL RRT* over Reeds-Shepp curves (nominal car's turning radius) + "
           "pure-pursuit tracker, replanning on deviation", build=build_rs_tracker,
           requires=("ompl",), extra="baselines"),
    Method("nmpc", "nonlinear MPC (CasADi/IPOPT) on the nominal kinematic bicycle, footprint circles vs "
           "obstacle boxes, 0.2 s CPU per decision, brake fallback", build=build_nmpc,
           requires=("casadi",), extra="baselines"),
    Method("nmpc/restart", "nmpc whose solve stopped by its time or iteration limit is dropped and "
           "the next decision starts from rest (0.6's behaviour; the carry_iterate ablation)",
           build=build_nmpc_restart, requires=("casadi",), extra="baselines"),
)
MODEL_FREE_METHODS = (
    Method("sac+her", "model-free: Stable-Baselines3 SAC + HER (highway-env's parking_her settings, 2 x 256 "
           "nets), 50k env steps on ParkingEnv / 30k on parking-v0, deterministic actor",
           prepare=prepare_sac_her, build=build_sac_her, report=report_sac_her,
           requires=("stable_baselines3",), extra="dev"),
)
"""Trained end to end on the env, no model, no planner (its artifact is an SB3 checkpoint, not
an experiment's weights; tested in tests/test_sac_her.py)."""
NO_COST_TO_GO = "/no-ctg"
"""Suffix of the cost-to-go ablation of a method (``cost_to_go_weight=0``)."""
ABLATIONS = tuple(
    Method(m.name + NO_COST_TO_GO, m.description + " -- without the cost-to-go",
           experiment=m.experiment.replace(cost_to_go_weight=0.0), report=m.report)
    for m in METHOD_SPECS if m.experiment is not None and m.experiment.cost == "ours")
"""Every method with our cost, once more with ``cost_to_go_weight=0``: what the lattice
cost-to-go contributes (it is inside every one of their scores)."""
for _method in (*METHOD_SPECS, *MODEL_FREE_METHODS, *ADAPTIVE_METHODS, *ABLATIONS):
    register_method(_method)

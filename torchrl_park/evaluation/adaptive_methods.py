"""Robust-adaptive methods (issue 13): the online-set planner and the oracle told the true car.

===========================  =================================================  ========================
method                       model                                              planner (objective)
===========================  =================================================  ========================
adaptive+robust              grey-box car, offline prior + online confidence    CEM, ``SafeNominal``
                             set at delta=0.05 (RLS per episode), 2 longest     (crash: any member;
                             axes + estimate projected to physical cars; noise  progress: estimate);
                             scales from the episode's residuals; state         cost-to-go lattice
                             filtered under observation noise                   of the estimated car
                                                                                plans slowed to 1.5 m/s
                                                                                under observation noise
adaptive+robust/full-speed   the same                                           the same without the
                                                                                speed limit (0.5's)
adaptive+robust/nominal-     the same with the nominal car's cost-to-go         the same, nominal
lattice                      lattice and unprojected members (0.2's version)    lattice
adaptive+robust/raw-members  adaptive+robust without the members' projection     the same
                             (its ablation)
adaptive+robust/half-radius  adaptive+robust with the set's radius halved        the same
                             (``RADIUS_SCALE`` study: members nearer the
                             estimate)
adaptive+robust/half-radius  the same as half-radius                           the same, margin under
/wide-margin                                                                    observation noise 3
                                                                                sigma (not 2)
adaptive+robust/half-radius  the same as half-radius                           wide-margin; where
/wide-margin/safe-stop                                                          every candidate crashes
                                                                                planned again at 1
                                                                                sigma and the plain
                                                                                margin, then a brake-
                                                                                to-stop if it scores
                                                                                better
adaptive+robust/half-radius  the same as half-radius                           safe-stop; the lattice
/wide-margin/safe-stop/                                                         footprint grown with
lattice-margin                                                                  the collision margin
.../lattice-margin/noisy-    lattice-margin's; the estimate alone (no members)  lattice-margin
centre                       where observation noise is seen
.../safe-stop/staged         the same as half-radius                           safe-stop; under noise
                                                                                first to a pose 6.1 m
                                                                                out, square to the goal
.../staged/noisy-centre      staged's; the estimate alone (no members) where   staged
                             the filtered position's deviation > 0.02 m
.../staged/fine-lattice      the same as half-radius                           staged; cost-to-go
                                                                                lattice 0.25 m, 32
                                                                                headings on parallel
.../fine-lattice/lag-limit   the same as half-radius                           fine-lattice; on
                                                                                parallel also slowed to
                                                                                1.5 m/s on a lot whose
                                                                                set admits a lag > 0.2 s
.../lag-limit/own-noise      the same as half-radius                           lag-limit; the margin and
                                                                                speed limit under noise
                                                                                from each lot's own
                                                                                filtered deviation
.../own-noise/early-limit    the same as half-radius                           own-noise; the speed
                                                                                limit from 0.012 m
.../own-noise/heavy-slow     the same as half-radius                           own-noise; 1.0 m/s above
                                                                                0.035 m of deviation
.../own-noise/mid-step       the same as half-radius                           own-noise; each member's
                                                                                footprint also checked
                                                                                half-way through a step
.../mid-step/consistent-     half-radius's; members outside the physical       mid-step
members                      region moved to the nearest car in the set's own
                             metric (not clamped), each member's lag held to
                             the lags at which it reproduces the speed data
.../consistent-members/      consistent-members'                               consistent-members; a
footprint-rung                                                                  lot boxed in at the
                                                                                cost's margin planned
                                                                                again with no margin
.../consistent-members/      consistent-members'                               consistent-members; the
step-margin                                                                     footprint grown with the
                                                                                predicted speed by the
                                                                                lot's own one-step error
.../step-margin/cap-relax    consistent-members'                               step-margin; no growth
                                                                                above 0.1 m per m/s, and
                                                                                none where it boxes a
                                                                                lot in
.../staged/tracking          staged's; the members follow the estimate's      staged, released within
                             trajectory with feedback (not open loop)          1.5 m / 20 degrees
.../staged/tracking/reserve  tracking's; later acceleration commands held     the same
                             within ±0.8 (tube MPC's tightened bounds)
adaptive+robust/quiet-half-  half-radius where no observation noise is seen,     the same
radius                       the full radius where the noise test fires
adaptive+robust/fixed-noise  0.2's version with the offline noise scales and    the same, plain margin
                             raw observations (the first version; for the record)
adaptive+robust+hull         adaptive+robust/fixed-noise, and the first 0.5 s   CEM, ``SafeNominal
                             of each candidate checked on the sound box of the  (hull_steps=5)``
                             whole parameter set
oracle+told                  the episode's true car, actuation lag included     CEM (its one member)
                             (``ExactCarSet``; privileged ``car_params`` key)
rs+tracker+filter            rs+tracker's nominal Reeds-Shepp car; it plans     RRT* + pure pursuit
                             from the grey-box filter's state where noise is    (rs+tracker's)
                             seen (``FilteredObservationPolicy``)
ensemble+robust+filter       ensemble+robust's trained ensemble (the same       ensemble+robust's
                             model), fed the grey-box filter's state likewise
===========================  =================================================  ========================

``prepare`` (seeded by the training seed alone) fits the grey-box prior on the (env, seed)
random transitions of ``experiment.collect`` -- the data every learned method sees -- and
calibrates its one-step error on random transitions of *random cars* (the unknown-car ranges of
``mismatch.unknown_car``) collected with env seeds ``seeds.calibration_seed(seed)``, a range
disjoint from the evaluation (``EVAL_SEED_BASE`` = 1,000,000 upward, < 1,000,000 episodes) and
tuning seeds. The artifact is plain data (``greybox.fit_to_dict``).

Why ``prior_weight = PRIOR_WEIGHT`` (0, the set recentred on the offline estimate): the offline data comes from the nominal car; counted
as this car's data it makes a confidently wrong set for an unknown car (one-step coverage on
held-out unknown cars: 0.31 at weight 1, 0.70 already at 0.02, 1.0 at 0). At 0 the offline fit
places the centre (``recentre``: the ridge's prior mean) and sets the noise scales and the
calibrated step error; the set starts as the a-priori ball and the car's own transitions shrink
it within seconds.

Noise-robust estimation (``ONLINE_NOISE``, ``FILTER_STATE``; ``planning.adaptive``): the
offline fit's noise scales come from clean data of one car, so under action noise, observation
noise or a car whose dynamics the grey box fits less well, every transition looked exact and
the set became confidently wrong (the first version collided in 4/10 action-noise and 8/10
observation-noise episodes). Each channel's scale is now re-estimated from the episode's
residuals (never below the offline one), and where consecutive position innovations
anti-correlate -- the signature of white observation noise -- the planner plans from the
state of an extended Kalman filter of the estimated car (``planning.state_filter``; half the
raw position error and less than the old per-coordinate smoother's) and grows the footprint
margin by two standard deviations of it. On free-motion data at observation noise 0.15 the
set then holds the true car, but it is wide (the yaw gain's standard deviation is still 1.6x
its value after 30 s, and the self-normalised radius is ~10 of those): single-step
differences carry little information at that noise, which is where the method still stalls
(the better pose did not move the noisy cells: see docs/RESULTS.md).

The speed limit under observation noise (``NOISY_SPEED_LIMIT``, new in 0.6): recorded
tuning-seed episodes at sigma 0.15 showed the contacts happening at speed with the filtered
pose behind the car -- the filter lags a fast car (along-track error -0.04 m on average above
2.5 m/s, -0.01 m or less below 1.5), and at the car's top speed its clamped prediction biases
the estimated speed low (-0.11 m/s), so a car driven at 3 m/s was 0.15-0.22 m from where the
planner thought it was, with a 2-sigma margin of 0.11 m. Where the filtered position's standard deviation
exceeds ``robust_adaptive.NOISY_POSITION_STD`` the plans pay ``CostConfig.speed_penalty`` per
m/s over 1.5 m/s (the NMPC baseline's forward cap, which touched once in 30 episodes there);
the filter then never sees the top speed. Rows without observation noise are unchanged.

The estimated car's lattice (``ADAPT_COST_TO_GO``) and physical members (``PHYSICAL_MEMBERS``):
the cost-to-go's arcs were the nominal car's, so a car turning wider (wheelbase +25%) shuffled
at the bay's mouth until the episode ended (first 10 evaluation episodes: 5/10 parked with the
nominal lattice, 10/10 when the lattice was the true car's); the lattice now follows the
estimate's turning circle once the set pins the yaw gain down. And where the data leave the
yaw gain's command/actuator split unknown (noise, slow steering), the set's longest axes put
members at unphysical splits, a yaw rate that flips with each steering change; the members
are projected to the physical car with the same yaw gain and one lag for both actuators.
``adaptive+robust/nominal-lattice`` keeps 0.2's version (both off) for the comparison.

``adaptive+robust+hull`` is a variant added after the first unknown-car results (collisions
while entering the bay): on the first 10 unknown-car evaluation episodes it did worse (4/10
strict, 2 collisions, 4 timeouts vs 7/10, 0, 3), since once a near obstacle makes every box
"may touch", the candidates are ranked by their least-bad crash; kept for the record, not
recommended.

``oracle+told`` reads ``car_params``, which ParkingEnv writes only when built with
``ParkingConfig(expose_car=True)``: the method's ``env_changes`` asks the runner for it (no draw
changes). ``run_told_job`` is the same evaluation without the runner's hook (how the numbers of
the issue-13 report were run; identical episodes).
"""

from __future__ import annotations

import dataclasses
import time

from torchrl_park.envs.registry import EnvSpec
from torchrl_park.evaluation.methods import Method, MethodContext
from torchrl_park.evaluation.seeds import CALIBRATION_SEED_BASE  # noqa: F401  (2,000,000: re-exported)

CALIBRATION_TRANSITIONS = 2000
"""Random-car transitions for the step-error calibration (``QUICK_CALIBRATION`` in quick mode)."""
QUICK_CALIBRATION = 400
PRIOR_WEIGHT = 0.0
"""How much the nominal-car offline data counts for an unknown car (see the module docstring;
held-out unknown cars: one-step coverage 1.0 at 0, 0.70 at 0.02)."""
DELTA = 0.05
"""Confidence level of the online set."""
ONLINE_NOISE, FILTER_STATE = True, True
"""Noise-robust estimation (see the module docstring): each channel's noise scale from the
episode's own residuals, and the planned-from state filtered (with the footprint margin grown by
its uncertainty) where the innovations show observation noise."""
ADAPT_COST_TO_GO, PHYSICAL_MEMBERS = True, True
"""The cost-to-go lattice of the estimated car, members projected to physical cars (see the
module docstring)."""
NOISY_SPEED_LIMIT = 1.5
"""Speed limit (m/s) of the plans wherever the planner plans from a filtered pose (the noise test
fired; ``RobustAdaptivePlanner(noisy_speed_limit=...)``): the NMPC baseline's forward cap, not a
tuned value (see the module docstring; ``adaptive+robust/full-speed`` plans without it)."""
RADIUS_SCALE = 1.0
"""Factor on the self-normalised radius (1: the theorem's; ``adaptive+robust/half-radius``: 0.5)."""
HALF_RADIUS = 0.5
WIDE_MARGIN_SIGMAS = 3.0
"""``adaptive+robust/half-radius/wide-margin``: the footprint margin under observation noise in
standard deviations of the filtered position. A disc of 2 sigma holds only 86% of a 2-D
Gaussian position error, one of 3 sigma 99% (the planner's default: 2)."""
SET_KIND, NUM_AXES = "axes", 2
"""Members: the estimate and both ends of the 2 longest semi-axes (5 members; see the report
for the latency that sets this)."""

__all__ = ["ADAPTIVE_METHODS", "CALIBRATION_SEED_BASE", "PRIOR_WEIGHT", "prepare_adaptive", "build_adaptive",
           "build_told", "enters_sideways", "greybox_config", "lattice_cost", "run_told_job", "told_env_spec"]


def greybox_config(env: EnvSpec):
    """What the controller knows of the env's car without data: timing, steering scale, speed limits."""
    from torchrl_park.models.greybox import GreyBoxConfig

    if env.kind != "parking":
        raise ValueError(f"the grey-box car models ParkingEnv; env {env.name!r} is {env.kind!r}")
    car = env.config.dynamics
    return GreyBoxConfig(dt=env.dt, substeps=int(env.config.physics_substeps), max_steering=float(car.max_steering),
                         max_speed=float(car.max_speed), max_reverse_speed=float(car.max_reverse_speed))


def calibration_data(env: EnvSpec, seed: int, quick: bool = False):
    """Random transitions of random cars (``unknown_car`` ranges), env seeds from
    ``seeds.calibration_seed(seed)`` (the calibration range, 2,000,000 + 10,000 seed)."""
    from torchrl_park.data import collect_transitions
    from torchrl_park.evaluation.experiment import ACTION_REPEAT, COLLECTION_BATCH
    from torchrl_park.evaluation.mismatch import unknown_car
    from torchrl_park.evaluation.seeds import calibration_seed

    n = QUICK_CALIBRATION if quick else CALIBRATION_TRANSITIONS
    start = calibration_seed(int(seed))  # CALIBRATION_SEED_BASE + EVAL_STRIDE * seed
    factory = env.factory(unknown_car(env.config.dynamics), seed=start, batch_size=COLLECTION_BATCH)
    return collect_transitions(factory, n, seed=start, action_repeat=ACTION_REPEAT, progress=False)


def prepare_adaptive(ctx: MethodContext) -> dict:
    """The grey-box prior of (env, training seed): fitted on ``experiment.collect``'s transitions,
    its step error calibrated on random cars; plain data."""
    from torchrl_park.evaluation.experiment import collect
    from torchrl_park.models.greybox import fit_greybox, fit_to_dict

    started = time.perf_counter()
    config = greybox_config(ctx.env)
    data = collect(ctx.env, ctx.seed, ctx.quick)
    calibration = calibration_data(ctx.env, ctx.seed, ctx.quick)
    fit = fit_greybox(data, config, calibration=calibration)
    return {"fit": fit_to_dict(fit), "transitions": int(data.shape[0]),
            "calibration_transitions": int(calibration.shape[0]), "physical": fit.physical(),
            "prepare_seconds": time.perf_counter() - started}


def _cem(ctx: MethodContext, **overrides):
    from torchrl_park.evaluation.experiment import QUICK_CEM
    from torchrl_park.planning.factory import default_cem

    return default_cem("cem", seed=ctx.sampling_seed, dt=ctx.dt, **{**(QUICK_CEM if ctx.quick else {}), **overrides})


def _fallback(ctx: MethodContext):
    from torchrl_park.planning.fallback import BrakePolicy

    return BrakePolicy.to_stop(ctx.env.dynamics.max_acceleration, ctx.dt)


def _check_artifact(ctx: MethodContext, method: str, keys=("fit",)) -> None:
    if not isinstance(ctx.artifact, dict) or any(k not in ctx.artifact for k in keys):
        raise ValueError(f"{method} needs the artifact of its prepare step (keys {list(keys)}), got "
                         f"{type(ctx.artifact).__name__}")


def build_adaptive(ctx: MethodContext, online_noise: bool = ONLINE_NOISE, filter_state: bool = FILTER_STATE,
                   adapt_cost_to_go: bool = ADAPT_COST_TO_GO, physical_members: bool = PHYSICAL_MEMBERS,
                   radius_scale: float = RADIUS_SCALE, noisy_radius_scale: float | None = None,
                   noisy_min_std: float = 0.0, noisy_prior_weight: float | None = None,
                   noisy_speed_limit: float | None = NOISY_SPEED_LIMIT, margin_sigmas: float | None = None,
                   safe_stop: bool = False, lattice_margin: bool = False, staging_distance: float | None = None,
                   staging_release: tuple[float, float] | None = None,
                   tracking: tuple[float, float, float] | None = None, reserve: float = 0.0,
                   fine_lattice: bool = False, lag_speed_limit: float | None = None, noise_per_row: bool = False,
                   noisy_speed_above: float | None = None,
                   heavy_noise_limit: tuple[float, float] | None = None, collision_substeps: int = 1,
                   lag_profile: bool = False, metric_projection: bool = False, footprint_rung: bool = False,
                   step_noise_margin: float | None = None, step_margin_cap: float | None = None,
                   speed_margin_rung: bool = False, approach: tuple[float, float] | None = None):
    """``RobustAdaptivePlanner`` on the artifact's prior (``PRIOR_WEIGHT``, ``DELTA``, 5 physical
    members, noise scales estimated online, the state filtered under observation noise and the
    plans slowed to ``NOISY_SPEED_LIMIT`` there, the lattice of the estimated car). ``safe_stop``:
    rows boxed in by the grown margin planned again at smaller ones (``relax_margin``), and a row
    that every candidate still crashes brakes to a stop where that scores better
    (``CEMConfig.stop_when_boxed``). ``lattice_margin``: the cost-to-go lattice's footprint grows
    with the collision margin (``RobustAdaptivePlanner(lattice_margin=True)``); ``staging_distance``:
    under observation noise, plan to a pose square in front of the goal first; ``tracking``: the
    members follow the estimate's trajectory with these feedback gains; ``reserve``: the
    predicted acceleration commands after the first step held within ±(1 - reserve);
    ``noisy_prior_weight``: where observation noise is seen, the offline data's weight (``AdaptiveCarSet``);
    ``fine_lattice``: the cost-to-go lattice of ``lattice_cost`` (finer on ``FINE_LATTICE_SCENARIOS``);
    ``lag_speed_limit``: the plans slowed to this where the set admits a long actuator lag
    (``RobustAdaptivePlanner(lag_speed_limit=...)``); ``noise_per_row``: that margin and limit
    under observation noise from each lot's own filtered deviation (``RobustAdaptivePlanner(noise_per_row=True)``);
    ``noisy_speed_above``: the deviation above which that speed limit applies (None: the planner's);
    ``heavy_noise_limit``: ``(deviation, speed)``, a second, lower limit above a larger deviation;
    ``collision_substeps``: footprint checks per predicted step (``SafeNominal(collision_substeps=...)``);
    ``lag_profile``: the members' lags held inside those the lot's data admits
    (``RobustAdaptivePlanner(lag_profile=True)``); ``metric_projection``: members outside the
    physical region moved to its nearest point in the set's metric, not clamped
    (``RobustAdaptivePlanner(metric_projection=True)``); ``footprint_rung``: a row still boxed in at
    the cost's own margin planned once more with the bare footprint (needs ``safe_stop``;
    ``RobustAdaptivePlanner(footprint_rung=True)``); ``step_noise_margin``: the footprint grown with
    each predicted pose's speed by that many standard deviations of the one-step corner error the
    lot's own residuals imply, where no observation noise is seen
    (``RobustAdaptivePlanner(step_noise_margin=...)``); ``step_margin_cap``, ``speed_margin_rung``:
    that growth refused above a cap and dropped first where it boxes a lot in (the planner's options);
    ``approach``: ``(radius, speed)``, the plans held under that speed (m/s) within that distance
    (m) of the goal (``CostConfig.approach_radius`` / ``approach_speed``)."""
    from torchrl_park.models.greybox import fit_from_dict
    from torchrl_park.planning.cost import CostConfig
    from torchrl_park.planning.objectives import SafeNominal
    from torchrl_park.planning.robust_adaptive import RobustAdaptivePlanner

    _check_artifact(ctx, "adaptive+robust")
    cem = _cem(ctx, stop_when_boxed=True) if safe_stop else _cem(ctx)
    cost = lattice_cost(ctx.env) if fine_lattice else CostConfig.for_env(ctx.env)
    if approach is not None:
        cost = dataclasses.replace(cost, approach_radius=approach[0], approach_speed=approach[1])
    return RobustAdaptivePlanner(fit_from_dict(ctx.artifact["fit"]), cem, cost,
                                 delta=DELTA, prior_weight=PRIOR_WEIGHT, kind=SET_KIND, num_axes=NUM_AXES,
                                 device=ctx.device, fallback=_fallback(ctx), seed=ctx.sampling_seed,
                                 online_noise=online_noise, filter_state=filter_state,
                                 adapt_cost_to_go=adapt_cost_to_go, physical_members=physical_members,
                                 radius_scale=radius_scale, noisy_radius_scale=noisy_radius_scale,
                                 noisy_min_std=noisy_min_std, noisy_prior_weight=noisy_prior_weight,
                                 noisy_speed_limit=noisy_speed_limit, relax_margin=safe_stop,
                                 lattice_margin=lattice_margin, staging_distance=staging_distance,
                                 tracking=tracking, reserve=reserve, lag_speed_limit=lag_speed_limit,
                                 noise_per_row=noise_per_row, heavy_noise_limit=heavy_noise_limit,
                                 objective=SafeNominal(collision_substeps=collision_substeps),
                                 lag_profile=lag_profile, metric_projection=metric_projection,
                                 footprint_rung=footprint_rung, step_noise_margin=step_noise_margin,
                                 step_margin_cap=step_margin_cap, speed_margin_rung=speed_margin_rung,
                                 compile=ctx.compile,
                                 **({} if staging_release is None else {"staging_release": staging_release}),
                                 **({} if margin_sigmas is None else {"margin_sigmas": margin_sigmas}),
                                 **({} if noisy_speed_above is None else {"noisy_speed_above": noisy_speed_above}))


def build_adaptive_full_speed(ctx: MethodContext):
    """``build_adaptive`` without the speed limit under observation noise (0.5's planner)."""
    return build_adaptive(ctx, noisy_speed_limit=None)


def build_adaptive_nominal_lattice(ctx: MethodContext):
    """``build_adaptive`` as in 0.2: the nominal car's lattice, unprojected members."""
    return build_adaptive(ctx, adapt_cost_to_go=False, physical_members=False, noisy_speed_limit=None)


def build_adaptive_raw_members(ctx: MethodContext):
    """``build_adaptive`` without the members' physical projection (the ablation of it)."""
    return build_adaptive(ctx, physical_members=False)


def build_adaptive_half_radius(ctx: MethodContext):
    """``build_adaptive`` with the set's radius halved (``HALF_RADIUS``)."""
    return build_adaptive(ctx, radius_scale=HALF_RADIUS)


def build_adaptive_half_radius_wide_margin(ctx: MethodContext):
    """``build_adaptive_half_radius`` with the footprint margin under observation noise at
    ``WIDE_MARGIN_SIGMAS`` standard deviations of the filtered position."""
    return build_adaptive(ctx, radius_scale=HALF_RADIUS, margin_sigmas=WIDE_MARGIN_SIGMAS)


def build_adaptive_safe_stop(ctx: MethodContext, **options):
    """``build_adaptive_half_radius_wide_margin`` with ``safe_stop``: a row that the grown margin
    boxes in is planned again at smaller margins, and one boxed in still brakes where that
    scores better than every candidate. ``options``: more ``build_adaptive`` options (its
    ablations below)."""
    return build_adaptive(ctx, radius_scale=HALF_RADIUS, margin_sigmas=WIDE_MARGIN_SIGMAS, safe_stop=True, **options)


def build_adaptive_lattice_margin(ctx: MethodContext):
    """``build_adaptive_safe_stop`` with the cost-to-go lattice's footprint grown with the
    collision margin where observation noise grows it (``lattice_margin``)."""
    return build_adaptive_safe_stop(ctx, lattice_margin=True)


def build_adaptive_noisy_centre(ctx: MethodContext):
    """``build_adaptive_lattice_margin`` planning on the estimate alone where observation noise
    is seen (``noisy_radius_scale=0``): there the set's width is mostly the noise in the
    regressors, not what the car may do, and its members' fan blocks the bays."""
    return build_adaptive_safe_stop(ctx, lattice_margin=True, noisy_radius_scale=0.0)


STAGING_DISTANCE = 6.1
"""``.../safe-stop/staged``: the staging pose's distance from the goal (m): half a 5.5 m bay's
depth, half the car's length and 1 m clear of the bay's mouth (chosen so, not tuned)."""


def build_adaptive_staged(ctx: MethodContext):
    """``build_adaptive_safe_stop`` planning first to a pose ``STAGING_DISTANCE`` out from the goal,
    square to it, where observation noise is seen (``RobustAdaptivePlanner(staging_distance=...)``)."""
    return build_adaptive_safe_stop(ctx, staging_distance=STAGING_DISTANCE)


FINE_LATTICE = {"cell_size": 0.25, "headings": 32}
"""``.../staged/fine-lattice``: the cost-to-go lattice's cell (m) and headings on the lots of
``FINE_LATTICE_SCENARIOS`` (the default lattice: 0.5 m, 16 headings). Why: at 16 headings one
turning primitive is a 22.5 degree arc, 2.4 m long for a car whose steering reaches 30% less, and
0.5 m cells are coarser than the 0.8 m a parallel gap leaves at each end: on development episodes
of ``parallel`` with that car the lattice valued the pose beside the gap (20.6 m) no higher than
the pose 6 m ahead of it where a reverse-in starts (20.8 m; this lattice: 17.4 and 11.5 m), and
the planner told the true car waited beside the gap in 5 of 6 (parked 0 of 6); with this lattice
it parked 6 of 6 (and 6 of 6 nominal cars), the default 5 of 6, and with 0.5 m cells and 32
headings the told planner 0 of 6. Measured by the rule in docs/RESULTS.md (0.15) and not adopted (121 parks
and 3 contacts in 180 tuning episodes on ``parallel`` against the default's 52 and 2). A table takes
~4 s to build on one core instead of ~0.6 s (once per episode and when the estimated car's turning
moves), so it is used where the slot is entered sideways, not on the bay lots, whose straight
nose-in entry the creep primitives already resolve."""

FINE_LATTICE_SCENARIOS = ("parallel",)
"""ParkingEnv scenarios whose slot is entered sideways (``FINE_LATTICE``)."""


def enters_sideways(env: EnvSpec) -> bool:
    """A ParkingEnv lot of ``FINE_LATTICE_SCENARIOS`` (where ``/fine-lattice`` and its variants differ)."""
    return env.kind == "parking" and env.config.scenario in FINE_LATTICE_SCENARIOS


def lattice_cost(env: EnvSpec):
    """``CostConfig.for_env(env)`` with the cost-to-go lattice at ``FINE_LATTICE`` on the scenarios
    of ``FINE_LATTICE_SCENARIOS`` (unchanged elsewhere)."""
    from torchrl_park.planning.cost import CostConfig

    cost = CostConfig.for_env(env)
    if not enters_sideways(env):
        return cost
    return dataclasses.replace(cost, cost_to_go=dataclasses.replace(cost.cost_to_go, **FINE_LATTICE))


def build_adaptive_staged_fine_lattice(ctx: MethodContext):
    """``build_adaptive_staged`` with the finer cost-to-go lattice where the slot is entered
    sideways (``FINE_LATTICE``, ``lattice_cost``)."""
    return build_adaptive_safe_stop(ctx, staging_distance=STAGING_DISTANCE, fine_lattice=True)


LAG_SPEED_LIMIT = NOISY_SPEED_LIMIT
"""``.../fine-lattice/lag-limit``: the plans' speed limit (m/s) on the lots of
``FINE_LATTICE_SCENARIOS`` on each lot whose own set admits an actuator lag over
``robust_adaptive.LAG_LIMIT_ABOVE`` (per row since 0.17; batch-wide in 0.16):
``NOISY_SPEED_LIMIT``'s value (the NMPC baseline's forward cap), not a tuned one. Why: the one
contact ``/fine-lattice`` added in 0.15's tuning run came 2.1 s into a lag episode at 2.7-3 m/s,
while the set still admitted lags up to ~2 s: the members' collision check ends with the horizon,
and a lagging car still fast there brakes later than the plans show. On the bay lots the default has not touched under lag in any run, so it is unchanged
there. Measured by the rule in docs/RESULTS.md (0.16) and not adopted (121 parks and 1 contact, under
observation noise, in 180 fresh tuning episodes on ``parallel`` against the default's 50 and 0);
per row, measured by 0.17's rule and adopted as 0.17's main-job default (122 parks and 1 contact in
180 fresh tuning episodes against ``/staged``'s 64 and 1; on the evaluation episodes 137 and 1
against 49 and 0)."""


def build_adaptive_staged_fine_lattice_lag_limit(ctx: MethodContext, **options):
    """``build_adaptive_staged_fine_lattice`` whose plans are slowed to ``LAG_SPEED_LIMIT`` where
    the set admits a long actuator lag, on the lots of ``FINE_LATTICE_SCENARIOS`` (the default's
    planner elsewhere). ``options``: more ``build_adaptive`` options (``/own-noise``)."""
    return build_adaptive_safe_stop(ctx, staging_distance=STAGING_DISTANCE, fine_lattice=True,
                                    lag_speed_limit=LAG_SPEED_LIMIT if enters_sideways(ctx.env) else None,
                                    **options)


def build_adaptive_own_noise(ctx: MethodContext):
    """``build_adaptive_staged_fine_lattice_lag_limit`` whose grown margin and speed limit under
    observation noise are each lot's own (``RobustAdaptivePlanner(noise_per_row=True)``), on
    every lot: the same planner for a lot alone and for a lot planned beside others. Adopted by
    0.18's rule as the main job's default (6 noisy cells x 30 on both lots: 71 parks and 2 contacts
    in 180 fresh tuning episodes against 54 and 2; on the evaluation episodes 79 and 1 against 54
    and 1)."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True)


EARLY_LIMIT_ABOVE = 0.012
"""``.../own-noise/early-limit``: the filtered deviation (m) above which a lot's plans are held
under ``NOISY_SPEED_LIMIT``: between the noise test's false alarms on clean observations (under
0.01 m) and a lot's own deviation at observation noise 0.05 (0.014-0.02 m where recorded), where
the 0.02 m gate (``robust_adaptive.NOISY_POSITION_STD``) let a lot drive at the 3 m/s top speed
into contact (0.18's evaluation contact). Chosen so, not tuned. Measured by 0.18's rule in 0.18.1 and
not adopted: 67 parks and 3 contacts in 180 fresh tuning episodes against the default's 81 and 4
(the earlier limit slows more cars at observation noise 0.05 into timeouts)."""


def build_adaptive_own_noise_early_limit(ctx: MethodContext):
    """``build_adaptive_own_noise`` whose speed limit applies from ``EARLY_LIMIT_ABOVE``."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, noisy_speed_above=EARLY_LIMIT_ABOVE)


HEAVY_NOISE_LIMIT = (0.035, 1.0)
"""``.../own-noise/heavy-slow``: plans held under 1.0 m/s (not 1.5) on a lot whose own filtered
position deviates by over 0.035 m: the low end of the lots' own deviations at observation noise
0.15 (0.035-0.05 m where recorded; at 0.05 mostly 0.014-0.02). Why: 0.18.1's replay of the
default's three contacts at 0.15 on `parallel` -- the worst footprint corner 0.34-0.41 m from
where the planner put it in two of them, twice the lot's margin, and two at 1.2-1.3 m/s. Chosen
so, not tuned. Measured by 0.18's rule in 0.18.1 and not adopted: on 90 fresh `parallel` tuning
episodes it touched in 4 (all at observation noise 0.15, where it parked none of 30) against the
default's 1, past the rule's budget of 3 in 180."""


def build_adaptive_own_noise_heavy_slow(ctx: MethodContext):
    """``build_adaptive_own_noise`` with the second, lower limit ``HEAVY_NOISE_LIMIT``."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, heavy_noise_limit=HEAVY_NOISE_LIMIT)


STEP_NOISE_SIGMAS = 2.0
"""``.../consistent-members/step-margin``: standard deviations of the one-step corner error the
footprint grows by at each predicted pose's speed (``RobustAdaptivePlanner(step_noise_margin)``);
the planner's ``MARGIN_SIGMAS``, not tuned."""

STEP_MARGIN_CAP = 0.1
"""``.../step-margin/cap-relax``: the most margin per m/s the step margin may add (m per m/s;
``RobustAdaptivePlanner(step_margin_cap)``). Why this value: on 0.22's probe of tuning episodes
(4 per cell from 999,500, the margin at 3 m/s) actuation noise σ 0.25 gave at most 16.4 cm
(0.055 m per m/s) and a 0.25 s lag 13.8 cm (0.046), while lots under observation noise that
the gate let through gave 1.1-2.6 m at 3 m/s (0.37-0.87 m per m/s), and 0.9-3.4 m per m/s on the
combined condition's evaluation episodes (a replay, which showed the flaw): the cap is about
twice the largest actuation value of the tuning probe, chosen before any run of the method, not
tuned."""

MID_STEP_CHECKS = 2
"""``.../own-noise/mid-step``: footprint checks per predicted 0.1 s step (the default: 1, the
predicted pose only). Why: both `parallel` contacts of the default on clean observations in
0.18.2's suite (max. acceleration -20% and -40%, evaluation episodes 1,000,000 and 1,000,006)
came at the 3 m/s top speed, swinging past the parked car ahead of the gap: the plan's
prediction was exact (0 mm error) and its poses cleared that car by 8.5-11.6 cm at both ends of
the step, more than the 5 cm margin, while the car's corner cut the other car's corner between
them (least clearance over the step -2.6 and -0.1 cm); a check at mid-step sees 0.3 and 1.7 cm
there, inside the margin. Chosen so (the fewest checks that see both), not tuned. Adopted by
0.19's rule as the main job's default (6 cells where the default touched, both lots: 168 parks
and 2 contacts in 180 fresh tuning episodes against 158 and 5; on the evaluation episodes 167
and 2 against the published 165 and 5)."""


def build_adaptive_own_noise_mid_step(ctx: MethodContext):
    """``build_adaptive_own_noise`` checking every member's footprint also at mid-step
    (``MID_STEP_CHECKS``)."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, collision_substeps=MID_STEP_CHECKS)


def build_adaptive_mid_step_consistent_members(ctx: MethodContext):
    """``build_adaptive_own_noise_mid_step`` whose members are cars the lot's own data does not
    refute: outside the physical region moved to its nearest point in the set's own metric
    (``greybox.project_to_physical``), not clamped coordinate by coordinate, and their actuator
    lags held inside those at which each reproduces the speed data (``models.lag_profile``).
    Why: on the nominal car's one contact of 0.19 (`perpendicular`, evaluation episode
    1,000,021) the set admitted a 1.96 s lag at 53 of 58 decisions. Driving straight at full
    throttle leaves only ``theta_0 + theta_1 s - theta_3`` known, and the set's axis ends become a
    car whose clamped gain is 0.05 m/s^2 (it cannot brake) or one of 1.96 s lag (it brakes
    seconds late); every braking plan crashes under one of them, though the car's first
    decisions refute both. No tuned value: the profile's level is the set's ``DELTA``. Adopted
    by 0.20's rule as the main job's default (8 cells of both lots chosen by what the change acts
    on: 223 parks and no contact in 240 fresh tuning episodes against 210 and none; on the
    evaluation episodes 288 and none in 310 against the published 281 and 1; docs/RESULTS.md)."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, collision_substeps=MID_STEP_CHECKS,
                                                        lag_profile=True, metric_projection=True)


def build_adaptive_consistent_members_footprint_rung(ctx: MethodContext):
    """``build_adaptive_mid_step_consistent_members`` whose rows still boxed in at the cost's own
    margin are planned once more with the bare footprint (``RobustAdaptivePlanner(footprint_rung=True)``).
    Why: each of 0.20's three contacts on `perpendicular`'s noise cells (observation noise
    σ 0.15, action noise σ 0.25, all combined; evaluation episodes 1,000,025, 1,000,010 and
    1,000,015) came after one to six decisions at which every candidate crashed under some member
    at the 5 cm margin, while the true footprint still cleared the obstacle by 0.1-7 cm: at
    action noise the relaxation never ran (it needs observation noise), elsewhere it stopped at
    the cost's margin, and the car acted on any one of equally scored crashes. No tuned value.
    Measured by 0.21's rule and not adopted: on 180 fresh tuning episodes of both lots' severe
    noise cells 74 parks and 3 contacts against the default's 85 and 3 (docs/RESULTS.md). In a
    direct replay it avoided the combined cell's contact and not the action-noise one (0.5 cm
    from the neighbour at 2.4 m/s: the margin at speed, not the ladder's end, is the flaw there)."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, collision_substeps=MID_STEP_CHECKS,
                                                        lag_profile=True, metric_projection=True,
                                                        footprint_rung=True)


def build_adaptive_step_margin_cap_relax(ctx: MethodContext):
    """``build_adaptive_consistent_members_step_margin`` with the two guards 0.22's traces asked
    for: no growth on a lot whose residuals imply more than ``STEP_MARGIN_CAP`` m per m/s (larger
    than actuation noise gives: observation noise the test has not seen yet), and a lot the
    grown margin boxes in planned again without the growth before the ladder's smaller margins
    (``RobustAdaptivePlanner(step_margin_cap=..., speed_margin_rung=True)``). Why: with 0.22's
    fixed gate the step margin touched 5 times in `perpendicular`'s action-noise cells, each
    contact 1-4 decisions after a fast car was boxed in by its own speed-grown margin, and 5
    times in `parallel`'s combined cell, where the gate passed lots with 0.9-3.4 m of margin per
    m/s. No tuned value. Measured by 0.23's rule (10 cells of both lots) and not adopted: 223 parks
    and 1 contact in 300 fresh tuning episodes against the default's 224 and 5, then 226 and 4 on
    the evaluation episodes against the published 232 and 3 (docs/RESULTS.md)."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, collision_substeps=MID_STEP_CHECKS,
                                                        lag_profile=True, metric_projection=True,
                                                        step_noise_margin=STEP_NOISE_SIGMAS,
                                                        step_margin_cap=STEP_MARGIN_CAP, speed_margin_rung=True)


def build_adaptive_consistent_members_step_margin(ctx: MethodContext):
    """``build_adaptive_mid_step_consistent_members`` whose footprint grows with each predicted
    pose's speed by ``STEP_NOISE_SIGMAS`` standard deviations of the one-step corner error the lot's
    own yaw and slip residuals imply, on lots where no observation noise is seen
    (``RobustAdaptivePlanner(step_noise_margin=...)``). Why: 0.20's action-noise contact on
    `perpendicular` (evaluation episode 1,000,010) came at 2.4-3 m/s past a parked car, where one
    step at action noise 0.25 moves the corner a median 4.2 cm (95th percentile 11.7 cm) against
    the 5 cm margin, and no member carries a per-step disturbance. On clean cars the residuals
    stay at the offline scale and nothing changes (4 tuning episodes each of the nominal car,
    drag and steering gain, severe: under 0.1 cm at 3 m/s); at action noise 0.25 it adds a median
    10.6 cm at 3 m/s, 4.2 cm under a 0.25 s lag, 0.2 cm on unknown cars. No tuned value: the two
    standard deviations of ``MARGIN_SIGMAS``. Measured in 0.22 and not adopted: its first version
    (the gate after 5 innovation pairs) passed its rule (8 cells of both lots: 217 parks / 3
    contacts against 219 / 3 on fresh tuning episodes, 221 / 0 against 224 / 1 on the evaluation
    episodes); with the gate fixed (``AdaptiveCarSet.QUIET_PAIRS``) it touched 5 times in
    `perpendicular`'s two action-noise cells, each contact 1-4 decisions after the speed-grown
    margin boxed a fast car in (docs/RESULTS.md)."""
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, collision_substeps=MID_STEP_CHECKS,
                                                        lag_profile=True, metric_projection=True,
                                                        step_noise_margin=STEP_NOISE_SIGMAS)


APPROACH_RADIUS = 10.0
"""``.../consistent-members/slow-approach``: the radius (m) around the goal inside which the plans
are held to ``APPROACH_SPEED``. Why this value, fixed before any run: a bay's half-depth (2.75 m)
plus the full-lock turning radius of the widest-turning car of the unknown-car range (wheelbase
+15%, steering gain 0.7: 7.1 m), so the car is slow before it starts the swing into the bay."""
APPROACH_SPEED = LAG_SPEED_LIMIT
"""``.../slow-approach``: the speed limit (m/s) near the goal: ``LAG_SPEED_LIMIT``'s value (the
NMPC baseline's forward cap), not a tuned one."""


def build_adaptive_consistent_members_slow_approach(ctx: MethodContext):
    """``build_adaptive_mid_step_consistent_members`` whose plans are held under ``APPROACH_SPEED``
    within ``APPROACH_RADIUS`` of the goal on the bay lots (where the slot is entered nose or
    tail first; unchanged where it is entered sideways). Why: on 60 tuning episodes of unknown
    cars on `perpendicular` (from 995,000) the default timed out in 8, 6 of them cars with
    under 71% of the nominal acceleration (against 2 timeouts in 48 stronger cars). In the four
    traced the car came down the aisle at 1.5-3 m/s (one in reverse), swung into the bay at that
    speed and reached its mouth 40-80 degrees askew; in the one whose clearance was traced
    (995,018) it then shuffled 11-48 cm from a neighbour for the rest of the episode, its plans'
    end poses within 0.3 m of the start. No tuned value."""
    approach = None if enters_sideways(ctx.env) else (APPROACH_RADIUS, APPROACH_SPEED)
    return build_adaptive_staged_fine_lattice_lag_limit(ctx, noise_per_row=True, collision_substeps=MID_STEP_CHECKS,
                                                        lag_profile=True, metric_projection=True, approach=approach)


def build_adaptive_mid_step_every_lot_lag_limit(ctx: MethodContext):
    """``build_adaptive_own_noise_mid_step`` with the lag limit (``LAG_SPEED_LIMIT`` where a
    lot's set admits a lag over ``robust_adaptive.LAG_LIMIT_ABOVE``) on every lot, not only the
    lots of ``FINE_LATTICE_SCENARIOS``. Why: 0.19's one contact on a nominal car (`perpendicular`,
    evaluation episode 1,000,021) came after 49 of its 58 decisions above 1.5 m/s (the last 25 at
    the 3 m/s top speed) with the set admitting a 1.96 s lag: at the top speed the speed clamp
    hides what the throttle does, so the gain's split between command and actuator (the lag)
    is not identified, every braking candidate crashed under the lagging member (boxed in for the last 16 decisions) and the car
    braked 0.5 s before the touch. On the other 29 nominal episodes of that job the set admitted
    over 0.2 s above 1.5 m/s in 0-26 decisions (median 0). The numbers are the lag limit's own
    (0.16), not tuned. Measured by 0.19.1's rule and not adopted: on 120 fresh tuning episodes
    of `perpendicular` (nominal, lag +0.1 s and +0.25 s, unknown cars) 96 parks against the
    default's 112, neither touching; the cost is on cars that do lag (+0.25 s: 18 of 30 against
    27), whose sets admit a lag over 0.2 s at nearly every decision (on 10 more tuning episodes
    of that cell with the default: 149-297 of 154-300 decisions, mostly up to the 1.96 s cap of
    ``MAX_LAG_WEIGHT``), so the limit holds them at 1.5 m/s all the way (docs/RESULTS.md)."""
    return build_adaptive_safe_stop(ctx, staging_distance=STAGING_DISTANCE, fine_lattice=True,
                                    lag_speed_limit=LAG_SPEED_LIMIT, noise_per_row=True,
                                    collision_substeps=MID_STEP_CHECKS)


def build_adaptive_staged_noisy_centre(ctx: MethodContext):
    """``build_adaptive_staged`` planning on the estimate alone where the filtered position's
    deviation exceeds ``NOISY_POSITION_STD`` (the staging gate's threshold): inside the bay,
    under observation noise, the five cars' predictions spread 0.8-2.4 m along it by the
    look-ahead's end (the set's width there is mostly the regressors' noise), and the plan
    creeps short of the slot so that the fastest member stops before the bay's end."""
    from torchrl_park.planning.robust_adaptive import NOISY_POSITION_STD

    return build_adaptive_safe_stop(ctx, staging_distance=STAGING_DISTANCE, noisy_radius_scale=0.0,
                                    noisy_min_std=NOISY_POSITION_STD)


TRACKING_GAINS = (1.0 / 3.0, 2.0 / 3.0, 2.0)
"""``.../staged/tracking``: the members' feedback gains on member 0's lead (position /m and speed
/(m/s) on the acceleration command, heading /rad on steering). Chosen from the car, not tuned:
on the nominal car's 3 m/s^2 per unit command the first two make the position error critically
damped at 1 rad/s (settling well within the 4 s look-ahead, slower than the re-planning it
stands for); the heading gain closes a heading lead with a ~2.3 s time constant at 1.5 m/s (the
prior car yaws ~0.15 rad/s per unit steering per m/s of speed near straight ahead)."""


TRACKING_RELEASE = (1.5, 0.94)
"""``.../staged/tracking``: a staged car is released within 1.5 m of the goal's axis and ~20
degrees of its heading (``/staged``: 0.75 m, ~16 degrees). Why: with tracking members, 4 of the
8 development timeouts under observation noise sat at the staging pose for the rest of the
episode, square but 1.4-1.5 m off the axis, or 20-25 degrees askew within 0.75 m of it. The first
values tried (development episodes only), not a sweep."""


def build_adaptive_staged_tracking(ctx: MethodContext):
    """``build_adaptive_staged`` with members that follow the estimate's trajectory with
    feedback (``TRACKING_GAINS``, ``models.greybox.tracking_actions``) instead of open loop,
    and the staged car released at ``TRACKING_RELEASE``: under observation noise the open-loop
    members spread 0.8-2.4 m along a bay by the look-ahead's end and the car crept short of the
    slot; the re-planned car corrects its errors every decision."""
    return build_adaptive_safe_stop(ctx, staging_distance=STAGING_DISTANCE, staging_release=TRACKING_RELEASE,
                                    tracking=TRACKING_GAINS)


TRACKING_RESERVE = 0.2
"""``.../staged/tracking/reserve``: the predicted acceleration commands after the first step
held within ±0.8. Chosen from the gains, not tuned: it is the feedback ``TRACKING_GAINS`` add
for a member 0.3 m and 0.15 m/s behind or ahead of the estimate, and twice the ~0.1 by which the
env's clip weakens a full command on average at the suite's action noise (σ 0.25). Why: the
three contacts of ``/staged/tracking`` in 0.13's tuning runs braked at full command from 2-2.7
m/s for their last 5-8 decisions; tracked members had stopped in time by braking harder than
the plan (see ``models.greybox.hold_reserve``)."""


def build_adaptive_staged_tracking_reserve(ctx: MethodContext):
    """``build_adaptive_staged_tracking`` with the plans' later acceleration commands held
    ``TRACKING_RESERVE`` inside the range: tube MPC's tightened bounds beside its ancillary
    controller, so the members' feedback and the real car's corrections have room left."""
    return build_adaptive_safe_stop(ctx, staging_distance=STAGING_DISTANCE, staging_release=TRACKING_RELEASE,
                                    tracking=TRACKING_GAINS, reserve=TRACKING_RESERVE)


def build_adaptive_staged_offline_car(ctx: MethodContext):
    """``build_adaptive_staged`` where the filtered position's deviation exceeds
    ``NOISY_POSITION_STD``: the offline data counted in full (``noisy_prior_weight=1``: this
    episode's noisy rows move the estimate, no longer make it), the estimate alone
    (``noisy_radius_scale=0``), the plain margin and no speed limit. Why: on development episodes
    of ``parallel`` under observation noise the car parked only once all four layers that 0.6-0.12
    added for that noise were gone (the grown margin, the speed limit, the set's members, this
    episode's own fit): no park in 4 episodes with any one or two of them removed, 12 of 14 with all
    four (the offline data at full weight from the first decision), and with only this episode's
    noisy fit left, 1 park and 6 contacts in 10 (docs/RESULTS.md, 0.14)."""
    from torchrl_park.planning.robust_adaptive import NOISY_POSITION_STD

    return build_adaptive(ctx, radius_scale=HALF_RADIUS, margin_sigmas=0.0, safe_stop=True,
                          staging_distance=STAGING_DISTANCE, noisy_radius_scale=0.0,
                          noisy_min_std=NOISY_POSITION_STD, noisy_prior_weight=1.0, noisy_speed_limit=None)


def build_adaptive_quiet_half_radius(ctx: MethodContext):
    """``build_adaptive`` with the radius halved on rows where no observation noise is seen
    (the full radius where the noise test fires; as measured in 0.5, without the speed limit)."""
    return build_adaptive(ctx, radius_scale=HALF_RADIUS, noisy_radius_scale=RADIUS_SCALE, noisy_speed_limit=None)


def build_adaptive_fixed_noise(ctx: MethodContext):
    """``build_adaptive`` as first built: the offline noise scales, raw observations (0.2's lattice and members)."""
    return build_adaptive(ctx, online_noise=False, filter_state=False, adapt_cost_to_go=False, physical_members=False,
                          noisy_speed_limit=None)


def build_adaptive_told_action_noise(ctx: MethodContext):
    """``build_adaptive`` told the evaluation condition's action-noise level: its grey-box car
    drives with the expected clipped command (``GreyBoxConfig.command_noise``). What knowing the
    actuator noise is worth, as ``oracle+told`` is for the car; not a deployable method."""
    import dataclasses

    _check_artifact(ctx, "adaptive+robust/told-action-noise")
    if ctx.eval_env_factory is None:
        raise ValueError("adaptive+robust/told-action-noise needs the job's evaluation env (its perturbation)")
    fit = ctx.artifact["fit"]
    told = {**fit, "config": {**fit["config"], "command_noise": float(ctx.eval_env_factory.perturbation.action_noise)}}
    return build_adaptive(dataclasses.replace(ctx, artifact={**ctx.artifact, "fit": told}))


HULL_STEPS = 5
"""``adaptive+robust+hull``: the first 0.5 s of every candidate also checked on the sound box."""


def build_adaptive_hull(ctx: MethodContext):
    """``build_adaptive`` with ``SafeNominal(hull_steps=HULL_STEPS)``: a crash also where the
    sound box of the parameter set may touch in the first ``HULL_STEPS`` steps."""
    from torchrl_park.planning.objectives import SafeNominal

    planner = build_adaptive_fixed_noise(ctx)
    planner.objective = SafeNominal(hull_steps=HULL_STEPS)
    return planner


def build_told(ctx: MethodContext):
    """``OraclePlanner``: the improved CEM on the episode's true car (needs ``expose_car``)."""
    from torchrl_park.planning.cost import CostConfig
    from torchrl_park.planning.robust_adaptive import OraclePlanner

    if ctx.env.kind != "parking":
        raise ValueError(f"oracle+told needs ParkingEnv, got env {ctx.env.name!r}")
    return OraclePlanner(_cem(ctx), CostConfig.for_env(ctx.env), dt=ctx.dt,
                         substeps=int(ctx.env.config.physics_substeps), device=ctx.device, fallback=_fallback(ctx))


def _filtered(inner, ctx: MethodContext):
    """``inner`` fed the state of ``adaptive+robust``'s estimator (``FilteredObservationPolicy``
    on the artifact's grey-box prior, the same set options; the raw observation wherever no
    observation noise is seen)."""
    from torchrl_park.models.greybox import fit_from_dict
    from torchrl_park.planning.filtered_policy import FilteredObservationPolicy

    return FilteredObservationPolicy(inner, fit_from_dict(ctx.artifact["fit"]), delta=DELTA,
                                     prior_weight=PRIOR_WEIGHT, online_noise=ONLINE_NOISE, filter_state=True)


def build_rs_tracker_filtered(ctx: MethodContext):
    """``rs+tracker`` fed the grey-box filter's state."""
    from torchrl_park.evaluation.catalogue import build_rs_tracker

    _check_artifact(ctx, "rs+tracker+filter")
    return _filtered(build_rs_tracker(ctx), ctx)


MAIN_JOB_METHOD = "ensemble+robust"
"""The method ``ensemble+robust+filter`` feeds the filtered state (the main job's default)."""


def _main_job_context(ctx: MethodContext, artifact=None) -> MethodContext:
    from torchrl_park.evaluation.methods import get_methods

    return dataclasses.replace(ctx, experiment=get_methods([MAIN_JOB_METHOD])[0].experiment, artifact=artifact)


def prepare_main_filtered(ctx: MethodContext) -> dict:
    """``ensemble+robust``'s prepare, seeded as that method's own (the same trained ensemble),
    and the grey-box prior of ``prepare_adaptive`` for the filter."""
    from torchrl_park.evaluation.experiment import prepare_method
    from torchrl_park.seeding import seed_everything, stable_seed

    seed_everything(stable_seed("prepare", MAIN_JOB_METHOD, ctx.env.name, ctx.seed))
    experiment = prepare_method(_main_job_context(ctx))
    return {"experiment": experiment, **prepare_adaptive(ctx)}


def build_main_filtered(ctx: MethodContext):
    """``ensemble+robust`` fed the grey-box filter's state."""
    from torchrl_park.evaluation.experiment import build_method

    _check_artifact(ctx, "ensemble+robust+filter", ("fit", "experiment"))
    return _filtered(build_method(_main_job_context(ctx, ctx.artifact["experiment"])), ctx)


def told_env_spec(name: str, max_episode_steps: int | None = None) -> EnvSpec:
    """The registry env ``name`` with ``expose_car=True`` (same lots, cars and seeds)."""
    from torchrl_park.envs.registry import env_spec

    spec = env_spec(name, max_episode_steps)
    if spec.kind != "parking":
        raise ValueError(f"expose_car is a ParkingEnv option; env {name!r} is {spec.kind!r}")
    return EnvSpec(spec.name, dataclasses.replace(spec.config, expose_car=True))


def run_told_job(job):
    """``runner.run_job`` for ``oracle+told``: the job's episodes on the privileged env.

    Same policy seeding (job key), episode seeds, batching and step limit as ``run_job``;
    only the env's config differs (``expose_car=True``, which changes no draw).
    """
    from torchrl_park.evaluation.episodes import evaluate_policy
    from torchrl_park.evaluation.runner import JobResult, build_job_policy

    started = time.perf_counter()
    _, policy = build_job_policy(job)
    batch = job.episodes_per_batch if job.episodes_per_batch > 1 else 0
    factory = told_env_spec(job.env, job.max_steps).factory(job.perturbation, seed=job.eval_seed,
                                                            batch_size=min(batch, job.num_episodes))
    metrics, _ = evaluate_policy(factory, policy, job.num_episodes, job.eval_seed, max_steps=job.max_steps,
                                 progress=False)
    return JobResult(job=job, episodes=metrics, seconds=time.perf_counter() - started)


ADAPTIVE_METHODS = (
    Method("adaptive+robust", "grey-box car, online confidence set (delta 0.05, RLS per episode from a wide "
           "offline prior; noise scales estimated online, state filtered under observation noise) + CEM: "
           "crash if any of 5 physical members touches, progress on the estimate, cost-to-go lattice of the "
           "estimated car; plans slowed to 1.5 m/s where observation noise is seen",
           build=build_adaptive, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/full-speed", "adaptive+robust without the speed limit under observation noise (0.5's "
           "planner)",
           build=build_adaptive_full_speed, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/nominal-lattice", "adaptive+robust as in 0.2: the nominal car's cost-to-go lattice, "
           "members not projected to physical cars",
           build=build_adaptive_nominal_lattice, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/raw-members", "adaptive+robust without projecting the members to physical cars "
           "(the ablation of the projection)",
           build=build_adaptive_raw_members, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius", "adaptive+robust with the confidence set's self-normalised radius halved "
           "(members and boxes at half the worst-case bound's distance)",
           build=build_adaptive_half_radius, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin", "adaptive+robust/half-radius with the footprint margin "
           "under observation noise at 3 instead of 2 standard deviations of the filtered position",
           build=build_adaptive_half_radius_wide_margin, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop", "adaptive+robust/half-radius/wide-margin where every "
           "candidate crashes: planned again at 1 sigma and at the plain margin, then braking to a stop if that "
           "scores better",
           build=build_adaptive_safe_stop, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/lattice-margin", "adaptive+robust/half-radius/"
           "wide-margin/safe-stop with the cost-to-go lattice's footprint grown with the collision margin (the "
           "lattice plans for the car the planner checks)",
           build=build_adaptive_lattice_margin, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/lattice-margin/noisy-centre", "adaptive+robust/"
           "half-radius/wide-margin/safe-stop/lattice-margin planning on the estimate alone (no set members) where "
           "observation noise is seen; the margin still covers the pose",
           build=build_adaptive_noisy_centre, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged", "adaptive+robust/half-radius/wide-margin/"
           "safe-stop planning first to a pose square in front of the goal where observation noise is seen",
           build=build_adaptive_staged, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice", "adaptive+robust/half-radius/"
           "wide-margin/safe-stop/staged with the cost-to-go lattice at 0.25 m and 32 headings (0.5 m, 16) on lots "
           "whose slot is entered sideways (parallel); unchanged elsewhere",
           build=build_adaptive_staged_fine_lattice, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit", "adaptive+robust/"
           "half-radius/wide-margin/safe-stop/staged/fine-lattice whose plans on those lots are also slowed to "
           "1.5 m/s on each lot whose set admits an actuator lag over 0.2 s; unchanged elsewhere (the main job's "
           "default in 0.17)",
           build=build_adaptive_staged_fine_lattice_lag_limit, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise",
           "adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit whose footprint margin "
           "and speed limit under observation noise follow each lot's own filtered deviation, not the largest of "
           "the lots planned beside it (the main job's default in 0.18)",
           build=build_adaptive_own_noise, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/early-limit",
           "adaptive+robust/.../lag-limit/own-noise whose speed limit under observation noise applies from a "
           "filtered deviation of 0.012 m (not 0.02 m)",
           build=build_adaptive_own_noise_early_limit, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/heavy-slow",
           "adaptive+robust/.../lag-limit/own-noise whose plans are held under 1.0 m/s (not 1.5) where a lot's own "
           "filtered deviation exceeds 0.035 m (observation noise 0.15)",
           build=build_adaptive_own_noise_heavy_slow, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step",
           "adaptive+robust/.../lag-limit/own-noise whose collision test also checks each member's footprint "
           "half-way through every predicted step (a corner passing a corner at speed; the main job's default in 0.19)",
           build=build_adaptive_own_noise_mid_step, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
           "consistent-members", "adaptive+robust/.../own-noise/mid-step whose members are cars the lot's data does "
           "not refute: moved into the physical region in the set's own metric (not clamped), their actuator lags held to "
           "those at which each reproduces the speed data (the main job's default since 0.20)",
           build=build_adaptive_mid_step_consistent_members, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
           "consistent-members/footprint-rung", "adaptive+robust/.../mid-step/consistent-members whose lots still "
           "boxed in at the cost's own margin are planned once more with the bare footprint (0.21; not adopted)",
           build=build_adaptive_consistent_members_footprint_rung, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
           "consistent-members/step-margin", "adaptive+robust/.../mid-step/consistent-members whose footprint grows "
           "with each predicted pose's speed by two standard deviations of the one-step corner error the lot's own "
           "residuals imply, where no observation noise is seen (0.22; not adopted)",
           build=build_adaptive_consistent_members_step_margin, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
           "consistent-members/step-margin/cap-relax", "adaptive+robust/.../consistent-members/step-margin whose "
           "growth is refused above 0.1 m per m/s (larger than actuation noise gives) and dropped first where it "
           "boxes a lot in (0.23; not adopted)",
           build=build_adaptive_step_margin_cap_relax, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
           "consistent-members/slow-approach", "adaptive+robust/.../mid-step/consistent-members whose plans are held "
           "under 1.5 m/s within 10 m of the goal on the bay lots (a car slowed before it swings into the bay)",
           build=build_adaptive_consistent_members_slow_approach, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
           "every-lot", "adaptive+robust/.../own-noise/mid-step with the lag limit (1.5 m/s while a lot's set admits "
           "a lag over 0.2 s) on every lot, the bay lots included (a car at top speed whose lag is not yet known)",
           build=build_adaptive_mid_step_every_lot_lag_limit, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/noisy-centre", "adaptive+robust/half-radius/"
           "wide-margin/safe-stop/staged planning on the estimate alone where observation noise is seen; the margin "
           "still covers the pose", build=build_adaptive_staged_noisy_centre, prepare=prepare_adaptive,
           env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/tracking", "adaptive+robust/half-radius/"
           "wide-margin/safe-stop/staged with members that follow the estimate's plan with feedback, not open loop, "
           "and a staged car released within 1.5 m and 20 degrees of the goal's axis",
           build=build_adaptive_staged_tracking, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/wide-margin/safe-stop/staged/tracking/reserve", "adaptive+robust/"
           "half-radius/wide-margin/safe-stop/staged/tracking with the plans' acceleration commands after the first "
           "step held within +-0.8 (tube MPC's tightened bounds)",
           build=build_adaptive_staged_tracking_reserve, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/half-radius/safe-stop/staged/offline-car", "adaptive+robust/half-radius/wide-margin/"
           "safe-stop/staged where observation noise is seen: the offline data counted in full against the "
           "episode's noisy steps, the estimate alone (no set members), the plain margin, no speed limit",
           build=build_adaptive_staged_offline_car, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/quiet-half-radius", "adaptive+robust/half-radius on rows where no observation noise is "
           "seen, the full radius where the noise test fires",
           build=build_adaptive_quiet_half_radius, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/fixed-noise", "adaptive+robust as first built: the offline (clean-data) noise scales, "
           "raw observations, the plain margin",
           build=build_adaptive_fixed_noise, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust+hull", "adaptive+robust/fixed-noise, and the first 0.5 s of each candidate checked on the "
           "sound box of the whole parameter set (any point touching = crash)",
           build=build_adaptive_hull, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("adaptive+robust/told-action-noise", "adaptive+robust told the condition's action-noise level: its car "
           "model drives with the expected clipped command (a diagnostic of what knowing it is worth)",
           build=build_adaptive_told_action_noise, prepare=prepare_adaptive, env_kinds=("parking",)),
    Method("oracle+told", "the episode's true car (lag included; privileged car_params key) + improved CEM",
           build=build_told, env_kinds=("parking",), env_changes=(("expose_car", True),)),
    Method("rs+tracker+filter", "rs+tracker planning and tracking from the grey-box car's filtered state "
           "(the extended Kalman filter of adaptive+robust, on where observation noise is seen)",
           build=build_rs_tracker_filtered, prepare=prepare_adaptive, env_kinds=("parking",), requires=("ompl",),
           extra="baselines"),
    Method("ensemble+robust+filter", "ensemble+robust (the same trained ensemble) planning from the grey-box car's "
           "filtered state (the extended Kalman filter of adaptive+robust, on where observation noise is seen)",
           build=build_main_filtered, prepare=prepare_main_filtered, env_kinds=("parking",)),
)
"""Registered by ``torchrl_park.evaluation.catalogue`` with the other named methods."""

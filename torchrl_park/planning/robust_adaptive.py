"""The robust-adaptive planner: CEM over the current confidence set of the grey-box car.

At each decision, for every running env row (Leurent, Efimov, Maillard 2020):

1. the row's last transition (previous observation, the action actually sent, this
   observation) updates its online estimator (``AdaptiveCarSet.observe``: RLS, O(p^2)); a row
   that starts a new episode (``is_init`` / ``step_count == 0``, a new ``desired_goal``, the
   first call after ``reset()``) restarts from the offline prior instead; by default each
   channel's noise scale is re-estimated from the episode's residuals (``online_noise``) and,
   where the innovations show observation noise, the planner plans from a filtered state with
   the footprint margin grown by ``MARGIN_SIGMAS`` of its standard deviation (``filter_state``)
   and, with ``noisy_speed_limit``, plans slower than that limit (``CostConfig.speed_limit``);
   both for the whole batch at its largest deviation, or with ``noise_per_row`` each row at its
   own (``row_margin``, ``row_speed_limit``); with ``lag_speed_limit``, it plans slower than
   that limit on each row whose set admits an actuator lag over ``LAG_LIMIT_ABOVE``
   (``row_speed_limit``);
2. the planner's model becomes the current model set (``AdaptiveCarSet.model_set()``: the
   estimate first, then the set's points, each carrying the row's actuator state);
3. CEM plans against it with ``SafeNominal`` by default: a candidate crashes when *any*
   member's footprint touches an obstacle, while its progress (goal reward and terminal
   cost-to-go) is scored on the nominal member (the estimate); with ``relax_margin`` a row
   that the grown margin leaves no safe candidate is planned again at smaller margins
   (``RELAX_SIGMAS``), and with ``CEMConfig.stop_when_boxed`` a row still boxed in brakes to a
   stop where that scores better; with ``step_noise_margin`` a row where no observation noise
   is seen grows each predicted pose's footprint with its speed by the one-step corner error
   its own residuals imply (``row_speed_margin``);
4. with ``adapt_cost_to_go`` (default) the cost-to-go's lattice arcs follow the estimate's
   turning circle (``greybox.lattice_wheelbase``): a row's table is rebuilt when its estimate
   is identified (``LATTICE_IDENTIFIED``) and has moved more than ``LATTICE_TOLERANCE`` from
   the car the table was built for. Why: the lattice of the nominal car sends a car that
   turns wider (longer wheelbase, weaker steering) along arcs it cannot follow, and it
   shuffles at the bay's mouth until the episode ends (wheelbase +25%, first 10 evaluation
   episodes: 5/10 parked with the nominal lattice, 9/10 with the learned one, 10/10 with the
   true car's); with ``lattice_margin`` the lattice's footprint also grows with the collision
   margin (up to the real footprint), so that it routes the car the planner checks;
5. with ``staging_distance``, a row under observation noise plans first to a pose that far out
   from its goal along the goal's heading (square in front of a bay), then, once on the goal's
   axis and square to it, to the goal;
6. with ``tracking``, the members follow the estimate's predicted trajectory with feedback
   (``models.greybox.tracking_actions``) rather than replaying each candidate's commands open
   loop, as the re-planned car does; with ``reserve``, the plans' acceleration commands after
   the first step are held inside the range (the tube's tightened bounds).

It follows ``keep_rows(index)`` (finished episodes dropped by ``evaluate_policy``) in its
estimators and remembered transitions, and writes the set into the TensorDict for the Rerun
logger (``set_theta`` / ``set_theta_lo`` / ``set_theta_hi``; ``hull_lo`` / ``hull_hi`` /
``plan_states``: the members' per-dimension hull and the nominal prediction along the chosen
plan). ``planning_ms`` covers the online update and the planning together.

``OraclePlanner`` is the privileged baseline ``oracle+told``: the same CEM, told each row's true
car by the env (``car_params``, ``ParkingConfig(expose_car=True)``), predicting with the exact
lag-aware car (``models.greybox.ExactCarSet``).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from tensordict import TensorDictBase

from torchrl_park import contract as K
from torchrl_park.envs.simulator import PARAM_NAMES as ENV_CAR_FIELDS
from torchrl_park.models.greybox import (
    CHANNELS,
    EXACT_CAR_FIELDS,
    ExactCarSet,
    GreyBoxFit,
    bicycle_turn,
    check_reserve,
    check_tracking,
    lattice_wheelbase,
    physical_parameters,
)
from torchrl_park.planning.adaptive import AdaptiveCarSet
from torchrl_park.planning.cem import CEMConfig, CEMPlanner
from torchrl_park.planning.cost import CostConfig, collides
from torchrl_park.planning.fallback import BrakePolicy
from torchrl_park.planning.objectives import Objective, SafeNominal, WorstCase
from torchrl_park.planning.rollout import rollout_members

__all__ = ["LAG_LIMIT_ABOVE", "LATTICE_IDENTIFIED", "LATTICE_MARGIN_TOLERANCE", "LATTICE_RANGE", "LATTICE_TOLERANCE",
           "MARGIN_SIGMAS", "NOISY_POSITION_STD", "RELAX_SIGMAS", "STAGING_REACHED", "RobustAdaptivePlanner", "OraclePlanner"]

MARGIN_SIGMAS = 2.0
"""``filter_state``: the footprint margin grows by this many standard deviations of the
filtered position where the innovations show observation noise (unchanged without noise)."""
RELAX_SIGMAS = (1.0, 0.0)
"""``relax_margin``: where every candidate crashes at the grown margin, the row is planned again
at these margins in turn (standard deviations of the filtered position over the cost's own):
one sigma first, then the plain margin."""
NOISY_POSITION_STD = 0.02
"""``noisy_speed_limit`` applies once the filtered position's standard deviation exceeds this (m):
the noise test also fires, with a tiny estimate, in some action-noise episodes."""
LAG_LIMIT_ABOVE = 0.2
"""``lag_speed_limit`` applies to a row where a member of its set lags by more than this (s):
two decision periods, a lag that re-planning at 10 Hz does not absorb. The offline set admits
~0.09 s; on a car without lag the set falls back below 0.4 s within ~5 decisions, and on a car
lagging 0.25 s it admits 0.33 s or more for the whole episode."""
LATTICE_TOLERANCE = 0.075
"""``adapt_cost_to_go``: a row's lattice is rebuilt when the estimate's lattice wheelbase differs
from the table's by more than this fraction (a rebuild costs ~0.4-0.9 s of one core)."""
LATTICE_IDENTIFIED = 0.1
"""``adapt_cost_to_go``: the lattice follows the estimate only once the set's half-width of the
yaw gain is below this fraction of it (on clean data within ~2 s; never at observation noise
0.15, where single-step yaw rows are biased and uninformative and the lattice stays the prior's)."""
LATTICE_MARGIN_TOLERANCE = 0.05
"""``lattice_margin``: a row's lattice is rebuilt for the grown footprint when the planner's margin
growth differs from the table's by more than this (m): the filtered position's standard
deviation wanders by ~0.01 m under observation noise 0.15 (~0.04 m at 3 sigma), and a rebuild
costs ~0.4-0.9 s."""
STAGING_REACHED = (0.75, 0.96)
"""``staging_distance``: the car is released to the goal once it is on the goal's axis (within
this lateral distance, m) at, inside or up to this distance short of the staging pose, square
to the goal (the cosine of the heading difference above this, ~16 degrees). The filter's pose is
tested, not the raw observation: at the suite's severe observation noise (0.15 on each of the
heading's cosine and sine) a car 25 degrees askew passes the raw cosine test at roughly a third
of its decisions."""
LATTICE_RANGE = (0.5, 2.0)
"""The lattice wheelbase is kept within these multiples of the nominal lattice's (an estimate
outside is not a car the lattice should be built for)."""


def _in_lattice_range(wheelbase: torch.Tensor, nominal: float) -> torch.Tensor:
    return wheelbase.clamp(LATTICE_RANGE[0] * nominal, LATTICE_RANGE[1] * nominal)


def _optional_speed_limit(name: str, value) -> float | None:
    """``value`` as a speed limit option: None, or a finite number > 0 (m/s)."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                              or not 0.0 < value < math.inf):
        raise ValueError(f"{name} must be None or a finite number > 0 (m/s), got {value!r}")
    return None if value is None else float(value)


def _deviation(name: str, value) -> float:
    """``value`` as a filtered-position deviation option: a finite number >= 0 (m)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < math.inf:
        raise ValueError(f"{name} must be a finite number >= 0 (m), got {value!r}")
    return float(value)


def _heavy_noise_limit(value, noise_per_row: bool) -> tuple[float, float] | None:
    """``value`` as the ``heavy_noise_limit`` option: None, or ``(deviation >= 0 m, speed > 0 m/s)``."""
    if value is None:
        return None
    if not isinstance(value, (tuple, list)) or len(value) != 2 or value[1] is None:
        raise ValueError(f"heavy_noise_limit must be None or a pair (deviation m, speed m/s), got {value!r}")
    if not noise_per_row:
        raise ValueError("heavy_noise_limit needs noise_per_row=True (it limits each row on its own deviation)")
    return (_deviation("heavy_noise_limit's deviation", value[0]),
            _optional_speed_limit("heavy_noise_limit's speed", value[1]))


class _TransitionMemory(CEMPlanner):
    """What both planners share: the previous observation / goal / action of every row."""

    def _init_memory(self) -> None:
        self._last_obs: torch.Tensor | None = None
        self._last_goal: torch.Tensor | None = None
        self._last_action: torch.Tensor | None = None
        self._real_goal: torch.Tensor | None = None  # [B, 6] the env's goal while a staged one is planned to

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._init_memory()

    def keep_rows(self, index: torch.Tensor) -> None:
        super().keep_rows(index)
        index = torch.as_tensor(index, dtype=torch.long)
        for name in ("_last_obs", "_last_goal", "_last_action"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, value[index.to(value.device)])

    def _starts(self, obs: torch.Tensor, goal: torch.Tensor, new_episode: torch.Tensor) -> torch.Tensor | None:
        """Rows starting an episode ``[B]``, or None when every row does (no usable memory)."""
        b = obs.shape[0]
        if self._last_obs is None or self._last_obs.shape[0] != b or self._last_action is None:
            return None
        goal = goal if self._real_goal is None else self._real_goal  # a staged goal is no new episode
        moved_goal = (self._last_goal - goal).abs().amax(-1) > 1e-6
        return new_episode.to(obs.device) | moved_goal

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super().forward(tensordict)
        action = out.get(K.ACTION)
        self._last_action = action.reshape(-1, K.ACTION_DIM).to(self.device, torch.float64).clamp(-1.0, 1.0)
        return out


class RobustAdaptivePlanner(_TransitionMemory):
    """CEM on the online confidence set of the grey-box car (see the module docstring).

    Args:
        prior: the offline ``GreyBoxFit`` (``models.greybox.fit_greybox``), every episode's start.
        config: CEM settings (default ``CEMConfig.improved()``).
        cost: the planning cost (default ``CostConfig()``).
        delta: confidence level of the set (coverage ``>= 1 - delta``).
        prior_weight: how much the offline data counts for this car (1 = the same car; ~0
            for an unknown car: the offline fit then only sets the noise scales and the
            calibrated one-step error, the set starts wide).
        kind, num_axes, num_samples: which points of the set are the members
            (``AdaptiveCarSet``; default ``axes``: the estimate and both ends of the
            ``num_axes`` longest semi-axes, ``2 num_axes + 1`` members).
        objective: default ``SafeNominal()`` (any member crashing is a crash, progress on the
            estimate); ``WorstCase()`` scores the worst member's whole return.
        write_set: write ``set_theta*`` and the members' hull along the plan into the output.
        recentre: centre each episode's set on the offline estimate (``discounted_prior``), not
            on ``GenericCar`` (matters at ``prior_weight`` ~0).
        online_noise: estimate each channel's noise scale from this episode's residuals
            (``AdaptiveCarSet.channel_noise``) instead of trusting the clean offline scale.
        filter_state: plan from a filtered state where the innovations show observation
            noise (``AdaptiveCarSet.filtered``; the raw observation where they do not).
        adapt_cost_to_go: rebuild each row's cost-to-go lattice for the estimate's turning
            circle (see the module docstring); False keeps the nominal lattice.
        physical_members: project the members to physical cars (``greybox.physical_theta``:
            one lag for both actuators, yaw gain >= 0).
        radius_scale: factor on the set's self-normalised radius (``AdaptiveCarSet``; 1 = the
            theorem's worst-case radius).
        noisy_radius_scale: the factor on rows whose observation-noise test fires (None:
            ``radius_scale`` on every row; 0: the estimate alone there). The lattice's
            identification test keeps the quiet rows' radius.
        noisy_min_std: ``noisy_radius_scale`` applies only where the filtered position's
            standard deviation also exceeds this (m; 0: wherever the test fires). The test
            also fires, with deviations under 0.01 m, on some clean and action-noise episodes.
        noisy_prior_weight: from the first decision where that test (and ``noisy_min_std``)
            holds, the row's set is built on the offline data counted this many times instead
            of ``prior_weight`` for the rest of the episode (``AdaptiveCarSet``; None: no change):
            at that noise single-step rows are errors-in-variables data, biased and weak.
        margin_sigmas: standard deviations of the filtered position added to the footprint
            margin where observation noise is seen (``MARGIN_SIGMAS``).
        noisy_margin_sigmas: that factor instead at decisions where the filtered position's
            deviation exceeds ``NOISY_POSITION_STD`` (None: ``margin_sigmas`` throughout); below
            it the noise test's false alarms keep ``margin_sigmas``.
        relax_margin: where every candidate crashes at that grown margin, plan the row again at
            the smaller margins of ``RELAX_SIGMAS`` (``_plan_boxed_rows_again``); False acts on
            the least bad candidate.
        lattice_margin: grow the cost-to-go lattice's footprint with that margin
            (``_lattice_margin_growth``); False keeps the lattice car of ``CostConfig``.
        staging_distance: where observation noise has been seen this episode, plan first to a
            staging pose this many metres out from the goal along its heading (square in front
            of a bay; not where that pose is occupied), then, once on the goal's axis and
            square to it, to the goal (``_staging_goal``); None plans to the goal throughout.
        staging_release: ``(lateral m, cosine)``: where a staged car is released to the goal
            (``STAGING_REACHED``, the default: on the goal's axis within that lateral distance at
            or inside the staging pose, its heading's cosine to the goal's above that).
        tracking: the members follow the estimate's trajectory with feedback of these gains
            (``models.greybox.tracking_actions``: position, speed, heading leads) instead of
            running each candidate's commands open loop; None: open loop.
        lag_speed_limit: plan slower than this (m/s, the speed penalty of ``CostConfig``) on
            the rows whose set admits an actuator lag over ``LAG_LIMIT_ABOVE``, each row on its
            own (``row_speed_limit``; ``noisy_speed_limit`` holds for the whole batch); None: no
            such limit. Why: the set's collision check ends with the horizon, and a lagging car
            that is still fast there brakes later than the plans' last step shows. Needs the
            ``SafeNominal`` objective (its score applies the per-row limit).
        reserve: the predicted acceleration commands after the first step held within
            ±(1 - reserve) (``models.greybox.hold_reserve``): what the feedback of tracking
            members may add, and the real car keeps for its corrections; 0: the whole range.
        noise_per_row: the grown margin and ``noisy_speed_limit`` of each row from its own
            filtered position's deviation (``row_margin``, ``row_speed_limit``; the cost's margin
            is the largest row's, for what reads one number: the obstacles' culling, the hull
            check); False: the batch's largest deviation for every row. Why: lots planned side by
            side are different cars with different filters, and at observation noise 0.15 one
            row's deviation of 0.075 m grew every row's margin to 0.28 m where their own (0.035-
            0.05 m) asks for 0.16-0.2 m: a car's plans depended on which lots shared its batch.
        noisy_speed_above: ``noisy_speed_limit`` applies where the filtered position's deviation
            (the row's own with ``noise_per_row``, else the batch's largest) exceeds this (m;
            default ``NOISY_POSITION_STD``).
        heavy_noise_limit: ``(deviation, speed)``, a second, lower limit (m/s) on the rows whose
            own filtered position deviates by over ``deviation`` (m); needs ``noise_per_row``.
            None: no second limit. Why: at observation noise 0.15 the footprint's corners are
            off by 2.6x the position's error (the heading's error, 2.5 m from the centre), and
            contacts came at 1.2-1.3 m/s, under the one limit.
        lag_profile: hold the members' actuator lags inside the lags each row's own data
            admits (``AdaptiveCarSet(lag_profile=True)``, ``models.lag_profile``); needs
            ``physical_members``. Why: where the throttle is floored from rest and then held at
            the speed limit, the set's members reach a 1.96 s lag on a car with none (the
            split of the gain is not identified on the estimate's actuator history), though
            the car's first decisions refute any such lag; every braking plan then crashes
            under that member and the car is boxed in at speed.
        metric_projection: move members outside the physical region to its nearest point in the
            set's own metric (``greybox.project_to_physical``) instead of clamping each
            coordinate; needs ``physical_members``. Why: driving straight, only the command gain
            minus the rolling resistance is known, and the clamped far end of that axis is a car
            of gain 0.05 m/s^2 that cannot brake.
        footprint_rung: a row still boxed in at the cost's own margin (every candidate, the
            brake included, crashing under some member) is planned once more with the bare
            footprint, no margin (``_plan_boxed_rows_again``; needs ``relax_margin``), on clean
            and noisy rows alike. Why: within the margin of an obstacle every candidate crashes
            at its first step, all score the same and the car acts on any one of them; the
            default's three contacts on 0.20's `perpendicular` noise cells each came after one
            to six such decisions with the true footprint 0.1-7 cm clear. The bare footprint's
            ranking sees the obstacle again. False: the least bad candidate, as before.
        step_noise_margin: on rows whose observation-noise test has run for 1 s and sees none
            (``AdaptiveCarSet.quiet_rows``), every member's footprint at each predicted pose
            grows by this many standard deviations of the one-step displacement of its corner
            that the row's own residuals imply at the pose's speed (``row_speed_margin``: ``dt
            (r sigma_yaw + sigma_slip)`` per m/s, ``r`` the footprint's half-diagonal, the
            yaw and slip channels' noise over the offline scale per m/s, ``noise_per_speed``);
            needs ``online_noise`` and the ``SafeNominal`` objective. None: the margin does not
            grow with speed. Why: no member carries a per-step disturbance, and at action
            noise 0.25 one step moved the footprint's corner a median 4.2 cm (95th percentile
            11.7 cm) from its prediction at >= 2.7 m/s, against the 5 cm margin: 0.20's
            contact there came at 2.4-3 m/s past a parked car, 46, 12, 7, 0.5 cm clear over its
            last four steps. A margin that grows with speed shrinks as the car brakes, so it
            slows the car near obstacles instead of boxing it in; under observation noise the
            residuals are the noise's, and the filter's margin holds instead.
        step_margin_cap: rows whose ``step_noise_margin`` growth exceeds this (m per m/s) get
            none: residuals that large are not actuation noise (at action noise 0.25 the growth
            stayed under 0.06 m per m/s on tuning episodes; where observation noise had not yet
            been seen by the test, 0.4-3.4). None: no cap. Why: 0.22's gate let lots of the
            combined condition through before their noise test fired, with 0.9-3.4 m of margin
            per m/s.
        speed_margin_rung: a row that the speed-grown margin leaves no safe candidate is planned
            again with the same margins but no growth with speed, before the ladder's smaller
            margins (needs ``relax_margin`` and ``step_noise_margin``). Why: a margin grown by
            speed puts a fast car inside it, every candidate crashes at the first step and the
            car acts on any one; 0.22's three contacts at action noise 0.1 each came 1-4
            decisions after that.
        compile: the rollouts' model call through ``torch.compile`` (``CEMPlanner``'s option;
            one graph serves the model set of every decision).
    """

    def __init__(self, prior: GreyBoxFit, config: CEMConfig | None = None, cost: CostConfig | None = None,
                 delta: float = 0.05, prior_weight: float = 0.0, kind: str = "axes", num_axes: int = 2,
                 num_samples: int = 4, objective: Objective | None = None, device="cpu",
                 fallback: BrakePolicy | None = None, write_set: bool = True, seed: int = 0,
                 recentre: bool = True, online_noise: bool = True, filter_state: bool = True,
                 adapt_cost_to_go: bool = True, physical_members: bool = True, radius_scale: float = 1.0,
                 noisy_radius_scale: float | None = None, noisy_min_std: float = 0.0,
                 noisy_prior_weight: float | None = None, noisy_speed_limit: float | None = None,
                 margin_sigmas: float = MARGIN_SIGMAS, noisy_margin_sigmas: float | None = None,
                 relax_margin: bool = False, lattice_margin: bool = False,
                 staging_distance: float | None = None, staging_release: tuple[float, float] = STAGING_REACHED,
                 tracking: tuple[float, float, float] | None = None, reserve: float = 0.0,
                 lag_speed_limit: float | None = None, noise_per_row: bool = False,
                 noisy_speed_above: float = NOISY_POSITION_STD,
                 heavy_noise_limit: tuple[float, float] | None = None, lag_profile: bool = False,
                 metric_projection: bool = False, footprint_rung: bool = False,
                 step_noise_margin: float | None = None, step_margin_cap: float | None = None,
                 speed_margin_rung: bool = False, compile=False):
        if not isinstance(prior, GreyBoxFit):
            raise TypeError(f"prior must be a GreyBoxFit (models.greybox.fit_greybox), got {type(prior).__name__}")
        if not isinstance(adapt_cost_to_go, bool):
            raise TypeError(f"adapt_cost_to_go must be a bool, got {type(adapt_cost_to_go).__name__}")
        self._set_options = dict(delta=delta, prior_weight=prior_weight, kind=kind, num_axes=num_axes,
                                 num_samples=num_samples, seed=seed, recentre=recentre,
                                 online_noise=online_noise, filter_state=filter_state,
                                 physical_members=physical_members, radius_scale=radius_scale,
                                 noisy_radius_scale=noisy_radius_scale, noisy_min_std=noisy_min_std,
                                 lag_profile=lag_profile, metric_projection=metric_projection,
                                 noisy_prior_weight=noisy_prior_weight)
        adaptive = AdaptiveCarSet(prior, 1, **self._set_options)  # validates the options
        self.noisy_speed_limit = _optional_speed_limit("noisy_speed_limit", noisy_speed_limit)
        self.lag_speed_limit = _optional_speed_limit("lag_speed_limit", lag_speed_limit)
        if self.lag_speed_limit is not None and objective is not None and not isinstance(objective, SafeNominal):
            raise ValueError(f"lag_speed_limit needs the SafeNominal objective (its score applies a limit per "
                             f"row), got objective={objective!r}")
        if not isinstance(noise_per_row, bool):
            raise TypeError(f"noise_per_row must be a bool, got {type(noise_per_row).__name__}")
        self.noise_per_row = noise_per_row
        self.noisy_speed_above = _deviation("noisy_speed_above", noisy_speed_above)
        self.heavy_noise_limit = _heavy_noise_limit(heavy_noise_limit, noise_per_row)
        first = (self.noisy_speed_above, self.noisy_speed_limit) \
            if noise_per_row and self.noisy_speed_limit is not None else None
        self._row_noise_limits = tuple(t for t in (first, self.heavy_noise_limit) if t is not None)
        """``noise_per_row``: the ``(deviation, speed)`` limits each row gets above its own deviation."""
        self.row_margin: torch.Tensor | None = None
        """``noise_per_row``: ``[B]`` each row's footprint margin this decision (m), None where
        the cost's one margin holds for every row."""
        self.row_speed_limit: torch.Tensor | None = None
        """``[B]`` this decision's speed limit per row (inf where none; None: no row limited):
        ``lag_speed_limit`` where the row's set admits a long lag and, with ``noise_per_row``,
        ``noisy_speed_limit`` where the row's filtered position deviates by over
        ``noisy_speed_above`` (the lower of the two where both hold)."""
        if isinstance(margin_sigmas, bool) or not isinstance(margin_sigmas, (int, float)) or not (
                0.0 <= margin_sigmas < math.inf):
            raise ValueError(f"margin_sigmas must be a finite number >= 0, got {margin_sigmas!r}")
        self.margin_sigmas = float(margin_sigmas)
        if noisy_margin_sigmas is not None and (isinstance(noisy_margin_sigmas, bool) or not isinstance(
                noisy_margin_sigmas, (int, float)) or not 0.0 <= noisy_margin_sigmas < math.inf):
            raise ValueError(f"noisy_margin_sigmas must be None or a finite number >= 0, got {noisy_margin_sigmas!r}")
        self.noisy_margin_sigmas = None if noisy_margin_sigmas is None else float(noisy_margin_sigmas)
        if not isinstance(relax_margin, bool):
            raise TypeError(f"relax_margin must be a bool, got {type(relax_margin).__name__}")
        self.relax_margin = relax_margin
        if not isinstance(footprint_rung, bool):
            raise TypeError(f"footprint_rung must be a bool, got {type(footprint_rung).__name__}")
        if footprint_rung and not relax_margin:
            raise ValueError("footprint_rung needs relax_margin=True (it is the last rung of that ladder)")
        self.footprint_rung = footprint_rung
        if step_noise_margin is not None and (isinstance(step_noise_margin, bool) or not isinstance(
                step_noise_margin, (int, float)) or not 0.0 < step_noise_margin < math.inf):
            raise ValueError(f"step_noise_margin must be None or a finite number > 0 (standard deviations), "
                             f"got {step_noise_margin!r}")
        if step_noise_margin is not None and not online_noise:
            raise ValueError("step_noise_margin needs online_noise=True (the residual scales come from the "
                             "episode's own data)")
        if step_noise_margin is not None and objective is not None and not isinstance(objective, SafeNominal):
            raise ValueError(f"step_noise_margin needs the SafeNominal objective (its score grows each row's "
                             f"margin), got objective={objective!r}")
        self.step_noise_margin = None if step_noise_margin is None else float(step_noise_margin)
        if step_margin_cap is not None and (isinstance(step_margin_cap, bool) or not isinstance(
                step_margin_cap, (int, float)) or not 0.0 < step_margin_cap < math.inf):
            raise ValueError(f"step_margin_cap must be None or a finite number > 0 (m per m/s), got {step_margin_cap!r}")
        if not isinstance(speed_margin_rung, bool):
            raise TypeError(f"speed_margin_rung must be a bool, got {type(speed_margin_rung).__name__}")
        if (step_margin_cap is not None or speed_margin_rung) and step_noise_margin is None:
            raise ValueError("step_margin_cap and speed_margin_rung need step_noise_margin (they act on its margin)")
        if speed_margin_rung and not relax_margin:
            raise ValueError("speed_margin_rung needs relax_margin=True (it is the first rung of that ladder)")
        self.step_margin_cap = None if step_margin_cap is None else float(step_margin_cap)
        self.speed_margin_rung = speed_margin_rung
        self.row_speed_margin: torch.Tensor | None = None
        """``step_noise_margin``: ``[B]`` metres each row's footprint margin grows by per m/s of a
        predicted pose's speed this decision; None where no row's does."""
        if not isinstance(lattice_margin, bool):
            raise TypeError(f"lattice_margin must be a bool, got {type(lattice_margin).__name__}")
        if staging_distance is not None and (isinstance(staging_distance, bool) or not isinstance(
                staging_distance, (int, float)) or not 0.0 < staging_distance < math.inf):
            raise ValueError(f"staging_distance must be None or a finite number > 0 (m), got {staging_distance!r}")
        self.staging_distance = None if staging_distance is None else float(staging_distance)
        release = tuple(staging_release) if isinstance(staging_release, (tuple, list)) else ()
        if len(release) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in release) \
                or not (0.0 < release[0] < math.inf and -1.0 < release[1] < 1.0):
            raise ValueError(f"staging_release must be (lateral distance > 0 in m, cosine in (-1, 1)), "
                             f"got {staging_release!r}")
        self.staging_release = (float(release[0]), float(release[1]))
        self._staged: torch.Tensor | None = None  # [B] still on the way to the staging pose
        self._noise_seen: torch.Tensor | None = None  # [B] observation noise seen this episode
        self.tracking = check_tracking(tracking)
        self.reserve = check_reserve(reserve)
        super().__init__(adaptive.model_set(tracking=self.tracking, reserve=self.reserve), config, cost, objective=objective or SafeNominal(),
                         device=device, fallback=fallback, compile=compile)
        if str(self.device) != "cpu":
            raise ValueError(f"device must be 'cpu' (the online estimator runs there), got {device!r}")
        self.prior = prior
        self.adaptive = adaptive
        self.base_cost = self.cost
        self.adapt_cost_to_go = adapt_cost_to_go and self.cost_to_go is not None
        self.lattice_margin = lattice_margin and self.cost_to_go is not None
        self.write_set = bool(write_set)
        if self.write_set:
            self.out_keys = [*self.out_keys, K.SET_THETA, K.SET_THETA_LO, K.SET_THETA_HI, K.HULL_LO, K.HULL_HI,
                             K.PLAN_STATES]
        self._init_memory()
        self._written: dict[str, torch.Tensor] = {}
        self.track_plan_states = self.write_set

    def keep_rows(self, index: torch.Tensor) -> None:
        super().keep_rows(index)
        index = torch.as_tensor(index, dtype=torch.long)
        if self.adaptive.batch_size != len(index) or not torch.equal(index, torch.arange(len(index))):
            self.adaptive.keep_rows(index)
        if self._staged is not None:
            self._staged, self._noise_seen = self._staged[index], self._noise_seen[index]

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._staged = self._noise_seen = None

    def _staging_goal(self, obs: torch.Tensor, goal: torch.Tensor, new_episode: torch.Tensor,
                      obstacles: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``staging_distance``: the goal each row plans to ``[B, 6]``: a pose that distance out
        from the goal along its heading (at rest, the goal's heading) until the car is on the
        goal's axis at or inside that pose, square to it (``staging_release``, judged on the
        filter's pose), then the goal; only on rows where observation noise has been seen this
        episode (the filtered position's deviation above ``NOISY_POSITION_STD`` at some
        decision: latched, since the noise test can flicker, and each switch of the planned goal
        rebuilds the row's lattice) and whose staging pose is free (the footprint of
        ``base_cost`` there touches no obstacle: beside a parallel slot it stands in the
        neighbour), the goal elsewhere.
        Why: under observation noise the car checked for contact is 0.15-0.2 m fatter than the
        real one, and most timeouts ended at a bay's mouth on a diagonal the car could not
        straighten from (see docs/RESULTS.md, 0.11); square in front of the bay first, it
        drives straight in. 0.11's version also released a car nearer the goal than the pose,
        at any heading: in both of its contacts on tuning episodes that let a car 20 degrees or
        more askew swing in on a diagonal. The switch is not a new episode (``_starts`` keeps
        the env's goal)."""
        b = goal.shape[0]
        starts = self._starts(obs, goal, new_episode)
        if self._staged is None or self._staged.shape != (b,) or starts is None:
            self._staged = torch.ones(b, dtype=torch.bool)
            self._noise_seen = torch.zeros(b, dtype=torch.bool)
        else:
            self._staged = self._staged | starts.cpu()
            self._noise_seen = self._noise_seen & ~starts.cpu()
        heading = goal[:, 4:6]
        stage = torch.cat([goal[:, :2] - self.staging_distance * heading, torch.zeros_like(heading), heading], -1)
        same_rows = self.adaptive.batch_size == b
        # The filter's pose of the last decision (its update for this one comes with the plan).
        pose = self.adaptive.filtered(obs.to(torch.float64)).to(obs.dtype) if same_rows else obs
        offset = pose[:, :2] - goal[:, :2]
        along = (offset * heading).sum(-1)  # < 0 in front of the goal
        lateral = (offset[:, 0] * heading[:, 1] - offset[:, 1] * heading[:, 0]).abs()
        near, aligned = self.staging_release
        on_axis = (lateral < near) & (along > -(self.staging_distance + near))
        square = (pose[:, 4:6] * heading).sum(-1) > aligned
        self._staged = self._staged & ~(on_axis & square).cpu()
        if same_rows:
            self._noise_seen = self._noise_seen | (self.adaptive.position_std() > NOISY_POSITION_STD)
        free = ~collides(stage, obstacles, mask, self.base_cost).cpu()
        staged = self._staged & self._noise_seen & free
        return torch.where(staged[:, None].to(goal.device), stage, goal)

    def _lattice_wheelbase(self, obs, goal, new_episode):
        """The estimate's lattice car per row once the set pins its yaw gain down to
        ``LATTICE_IDENTIFIED`` (the prior's for a row starting an episode), kept at the table's
        while within ``LATTICE_TOLERANCE`` of it or while not identified."""
        if not self.adapt_cost_to_go:
            return None
        b = goal.shape[0]
        lattice = self.cost_to_go.config
        wheelbase = lambda theta: lattice_wheelbase(theta, self.prior.config, lattice.max_steering)  # noqa: E731
        prior = wheelbase(self.adaptive.prior.theta.reshape(-1, self.adaptive.prior.dim)[:1]).expand(b)
        table = self.cost_to_go.wheelbase
        starts = self._starts(obs, goal, new_episode)
        prior = _in_lattice_range(prior, lattice.wheelbase)
        if starts is None or self.adaptive.batch_size != b or table is None or table.shape != (b,):
            return prior
        est = self.adaptive.estimator
        yaw = torch.zeros(b, 1, est.dim, dtype=est.dtype)
        yaw[..., 4:6] = 1.0  # the yaw gain theta_4 + theta_5 sets the turning circle
        gain = (est.theta[:, 4] + est.theta[:, 5]).abs()
        # Identified at the quiet rows' radius (or the row's own, where larger): a set shrunk
        # under observation noise (noisy_radius_scale) has not pinned the car down any better.
        scale = torch.as_tensor(est.radius_scale, dtype=torch.float64).clamp(min=self.adaptive.radius_scale)
        width = est.prediction_width(yaw, self.adaptive.delta, scale.expand(b))
        identified = width.reshape(b) <= LATTICE_IDENTIFIED * gain
        wanted = _in_lattice_range(wheelbase(est.theta), lattice.wheelbase)
        moved = identified & ((wanted / table).log().abs() > math.log1p(LATTICE_TOLERANCE))
        return torch.where(starts.cpu(), prior, torch.where(moved, wanted, table))

    def _position_std(self) -> float:
        """The filtered position's standard deviation, the largest over the rows (0 without the filter)."""
        return float(self._row_position_std().max())

    def _row_position_std(self) -> torch.Tensor:
        """``[B]``: each row's filtered position's standard deviation (0 without the filter)."""
        if not self.adaptive.filter_state:
            return torch.zeros(self.adaptive.batch_size, dtype=torch.float64)
        return self.adaptive.position_std()

    def _set_max_lag(self) -> torch.Tensor:
        """``[B]``: each row's longest actuator lag (s) over the current model set's members."""
        return physical_parameters(self.model.theta, self.model.config)["actuation_lag"].amax(0)

    def _margin_factor(self, std):
        """Standard deviations the margin grows by at a filtered-position deviation ``std`` (a
        float, or a ``[B]`` tensor: one factor per row): ``noisy_margin_sigmas`` above
        ``NOISY_POSITION_STD`` where set, else ``margin_sigmas``."""
        if torch.is_tensor(std):
            if self.noisy_margin_sigmas is None:
                return torch.full_like(std, self.margin_sigmas)
            return torch.where(std > NOISY_POSITION_STD, self.noisy_margin_sigmas, self.margin_sigmas).to(std)
        if self.noisy_margin_sigmas is not None and std > NOISY_POSITION_STD:
            return self.noisy_margin_sigmas
        return self.margin_sigmas

    def _margin_growth(self, std=None):
        """Metres the footprint margin grows by this decision: ``_margin_factor`` standard
        deviations of the filtered position (``std``: a float or ``[B]`` per row; default
        ``_position_std()``, or each row's own with ``noise_per_row``)."""
        if std is None:
            std = self._row_position_std() if self.noise_per_row else self._position_std()
        return self._margin_factor(std) * std

    def _lattice_margin_growth(self, obs, goal, new_episode):
        """``lattice_margin``: the lattice footprint grows with the collision margin, each row's
        table kept while within ``LATTICE_MARGIN_TOLERANCE`` of it. Why: the lattice car is
        0.2 m slimmer than the real one (``CostToGoConfig.margin``) so that its coarse paths fit
        the bays; the planner's car under observation noise 0.15 is ~0.15 m fatter. The lattice
        then routes the car along paths only a car 0.35 m slimmer could drive, and at a bay's
        mouth the car stalls where that path is blocked to it (on tuning episodes of the
        observation-noise condition most timeouts ended at the mouth 20 degrees or more off the
        bay, with safe plans available and none closer within the horizon). Measured in 0.11 and
        not adopted (docs/RESULTS.md's table: one more contact, 2-3 more parks of 180). The growth stops at
        the real footprint (lattice margin 0): the slimmer lattice car is the coarse grid's
        allowance, and the filter's deviation starts high when the noise test fires (0.1-0.16 m
        for ~1.5 s, margins of 0.3-0.5 m), which would otherwise rebuild the tables several times."""
        if not self.lattice_margin:
            return None
        b = goal.shape[0]
        cap = max(-self.cost_to_go.config.margin, 0.0)
        if self.adaptive.batch_size != b:
            wanted = torch.zeros(b, dtype=torch.float64)
        else:  # each row's own growth (noise_per_row) or the batch's for every row
            wanted = torch.as_tensor(self._margin_growth(), dtype=torch.float64).clamp(max=cap).expand(b).clone()
        table = self.cost_to_go.margin_growth
        starts = self._starts(obs, goal, new_episode)
        if starts is None or table is None or table.shape != (b,):
            return wanted
        moved = (wanted - table).abs() > LATTICE_MARGIN_TOLERANCE
        return torch.where(starts.cpu() | moved, wanted, table)

    def interval_model(self):
        """The current parameter box as a sound interval predictor (``SafeNominal(hull_steps)``)."""
        return self.adaptive.interval_model()

    def _update_set(self, obs: torch.Tensor, goal: torch.Tensor, new_episode: torch.Tensor) -> None:
        starts = self._starts(obs, goal, new_episode)
        b = obs.shape[0]
        if starts is None or self.adaptive.batch_size != b:
            self.adaptive = AdaptiveCarSet(self.prior, b, **self._set_options)
            return
        self.adaptive.advance(self._last_obs, self._last_action, obs.to(torch.float64), starts)

    def _plan(self, obs, goal, obstacles, mask, new_episode):
        self._update_set(obs, goal, new_episode)
        self._last_obs = obs.to(torch.float64).clone()
        self._last_goal = goal.clone()
        self.model = self.adaptive.model_set(tracking=self.tracking, reserve=self.reserve)
        obs = self.adaptive.filtered(obs.to(torch.float64)).to(obs.dtype)
        # The current state is itself a set under observation noise: every footprint check of
        # this decision grows by margin_sigmas standard deviations of the filtered position.
        row_std = self._row_position_std()
        std = float(row_std.max())
        changes = {"safety_margin": self.base_cost.safety_margin + self._margin_growth(std)} if std > 0.0 else {}
        # With noise_per_row each row's footprint grows by its own deviation; the cost carries
        # the largest (the same number as without it, for what reads one margin).
        self.row_margin = self._row_margins(row_std) if changes and self.noise_per_row else None
        if self.noisy_speed_limit is not None and std > self.noisy_speed_above and not self.noise_per_row:
            # ... and the car drives slower there: the pose error grows with speed (the filter
            # lags a fast car), and a lower speed also keeps the filter off the car's top speed,
            # where its clamped prediction biases the estimated speed low.
            changes["speed_limit"] = min(self.base_cost.speed_limit, self.noisy_speed_limit)
        self.cost = dataclasses.replace(self.base_cost, **changes) if changes else self.base_cost
        self.row_speed_limit = self._row_speed_limits(row_std)
        self.row_speed_margin = self._row_speed_margins()
        warm = (self._prev_plan, self._prev_goal)
        plan, ok = super()._plan(obs, goal, obstacles, mask, new_episode)
        speed_rung = self.speed_margin_rung and self.row_speed_margin is not None
        if self.relax_margin and ("safety_margin" in changes or self.footprint_rung or speed_rung) \
                and self._no_safe_plan is not None and bool(self._no_safe_plan.any()):
            plan, ok = self._plan_boxed_rows_again(obs, goal, obstacles, mask, new_episode, plan, ok, warm,
                                                   changes, row_std)
        if self.write_set:
            lo, hi = self.adaptive.parameter_box()
            states = self.plan_states  # [K, B, H, 6]: the plan's own rollout, kept by the CEM
            if states is None:  # a row fell back to the brake: roll the plan out again
                states = rollout_members(self.model, obs, plan[:, None])[:, :, 0]
            self._written = {K.SET_THETA: self.adaptive.theta, K.SET_THETA_LO: lo, K.SET_THETA_HI: hi,
                             K.HULL_LO: states.amin(0), K.HULL_HI: states.amax(0), K.PLAN_STATES: states[0]}
        return plan, ok

    def _row_margins(self, row_std: torch.Tensor, sigmas: float | None = None) -> torch.Tensor:
        """``noise_per_row``: ``[B]`` each row's footprint margin (m), the cost's own plus
        ``sigmas`` (default ``_margin_factor``) standard deviations of its filtered position."""
        growth = self._margin_growth(row_std) if sigmas is None else sigmas * row_std
        return (self.base_cost.safety_margin + growth).to(self.device, torch.float64)

    def _row_speed_margins(self) -> torch.Tensor | None:
        """``step_noise_margin``: ``[B]`` each row's margin growth per m/s of predicted speed
        (m / (m/s)), 0 on rows where observation noise is seen or not yet tested; None where
        the option is off or no row's grows."""
        if self.step_noise_margin is None:
            return None
        per_speed = self.adaptive.noise_per_speed  # [B, 3], per m/s
        radius = math.hypot(0.5 * self.base_cost.car_length, 0.5 * self.base_cost.car_width)
        corner = radius * per_speed[:, CHANNELS.index("yaw")] + per_speed[:, CHANNELS.index("slip")]
        growth = self.step_noise_margin * self.prior.config.dt * corner
        quiet = self.adaptive.quiet_rows()
        if self.step_margin_cap is not None:  # larger residuals than actuation noise gives: not trusted
            quiet = quiet & (growth <= self.step_margin_cap)
        growth = torch.where(quiet, growth, torch.zeros_like(growth))
        if not bool((growth > 0).any()):
            return None
        return growth.to(self.device, torch.float64)

    def _row_speed_limits(self, row_std: torch.Tensor) -> torch.Tensor | None:
        """``[B]`` each row's speed limit, inf on rows without one; None where no row is limited:
        ``lag_speed_limit`` on the rows whose set admits a lag over ``LAG_LIMIT_ABOVE`` and, with
        ``noise_per_row``, ``noisy_speed_limit`` on those whose filtered position deviates by over
        ``noisy_speed_above``. Per row, not for the batch: lots planned side by side are
        different cars, and one lagging car's set held a batch-wide limit for all ten lots at
        298 of 300 decisions (0.16's unknown-car batch)."""
        if self.lag_speed_limit is None and not self._row_noise_limits:
            return None
        limit = torch.full((row_std.shape[0],), math.inf, dtype=torch.float64)
        if self.lag_speed_limit is not None:
            limit = torch.where(self._set_max_lag() > LAG_LIMIT_ABOVE, self.lag_speed_limit, limit)
        for above, speed in self._row_noise_limits:
            limit = torch.where(row_std > above, limit.clamp(max=speed), limit)
        if bool(torch.isinf(limit).all()):
            return None
        return limit.to(self.device, torch.float64)

    def _plan_boxed_rows_again(self, obs, goal, obstacles, mask, new_episode, plan, ok, warm, changes, row_std):
        """``relax_margin``: the rows where every candidate crashed at the grown margin, planned
        again from the same warm start at the smaller margins of ``RELAX_SIGMAS`` in turn (each
        rung only for the rows still boxed in), then, with ``footprint_rung``, with no margin.

        Why: once the car is within the grown margin of an obstacle (3 standard deviations of
        the filtered position are ~0.15-0.4 m at observation noise 0.15), every candidate,
        braking included, crashes at the first step, all score the same, and the least bad one
        is any one: on tuning episodes of the combined condition every contact followed several
        such decisions, with the filtered pose well within the margin of the true one. At a
        smaller margin the ranking sees the obstacle again. Rows boxed in at the last rung act on
        their least bad candidate, as before. A rung plans every row and keeps the boxed rows'
        results (the per-row lattice tables and model-set rows have no temporary sub-batch);
        it runs only on decisions where some row is boxed in.
        """
        grown, grown_rows, grown_speed = self.cost, self.row_margin, self.row_speed_margin
        std = float(row_std.max())
        base = self.base_cost.safety_margin
        grown_by_noise = "safety_margin" in changes
        # with speed_margin_rung, first the same margins without their growth with speed (None)
        rungs = [(None, None)] if self.speed_margin_rung and grown_speed is not None else []
        rungs += [(base + sigmas * std, sigmas) for sigmas in RELAX_SIGMAS
                  if grown_by_noise and sigmas < self._margin_factor(std)]
        if self.footprint_rung:
            rungs.append((0.0, None))  # the bare footprint
        for margin, sigmas in rungs:
            boxed = self._no_safe_plan.clone()
            if not bool(boxed.any()):
                break
            kept_plan, kept_goal, kept_states = self._prev_plan, self._prev_goal, self.plan_states
            self._prev_plan, self._prev_goal = warm
            if margin is None:  # the speed rung: the grown margins as they are
                self.cost, self.row_margin = grown, grown_rows
            else:
                self.cost = dataclasses.replace(self.base_cost, **{**changes, "safety_margin": margin})
                if grown_rows is not None:
                    self.row_margin = torch.zeros_like(grown_rows) if sigmas is None \
                        else torch.minimum(grown_rows, self._row_margins(row_std, sigmas))
            if sigmas is None or self.speed_margin_rung:  # the bare footprint (or past the speed rung): no
                self.row_speed_margin = None  # margin at any speed either
            again, ok_again = super()._plan(obs, goal, obstacles, mask, new_episode)
            self._no_safe_plan = boxed & self._no_safe_plan
            plan = torch.where(boxed[:, None, None], again, plan)
            ok = torch.where(boxed, ok_again, ok)
            if kept_plan is not None and self._prev_plan is not None:  # warm_start on
                self._prev_plan = torch.where(boxed[:, None, None], self._prev_plan, kept_plan)
                self._prev_goal = torch.where(boxed[:, None], self._prev_goal, kept_goal)
            both = kept_states is not None and self.plan_states is not None
            self.plan_states = torch.where(boxed[None, :, None, None], self.plan_states, kept_states) if both else None
        self.cost, self.row_margin, self.row_speed_margin = grown, grown_rows, grown_speed
        return plan, ok

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.staging_distance is not None:
            return self._forward_staged(tensordict)
        return self._forward_to_goal(tensordict)

    def _forward_to_goal(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super().forward(tensordict)
        if self.write_set and self._written:
            batch = tensordict.get(K.OBSERVATION).shape[:-1]
            device = tensordict.device or self.device
            for key, value in self._written.items():
                out.set(key, value.detach().clone().reshape(*batch, *value.shape[1:]).to(device, torch.float32))
        return out


    def _forward_staged(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``forward`` planning to ``_staging_goal``; the TensorDict keeps the env's goal."""
        _, flat, obs, real, obstacles, mask = self._read_inputs(tensordict)  # checked as forward checks them
        goal = tensordict.get(K.DESIRED_GOAL)
        self._real_goal = real
        try:
            staged = self._staging_goal(obs, real, self._episode_starts(tensordict, flat), obstacles, mask)
            tensordict.set(K.DESIRED_GOAL, staged.reshape(goal.shape).to(goal.device, goal.dtype))
            out = self._forward_to_goal(tensordict)
        finally:
            self._real_goal = None
            tensordict.set(K.DESIRED_GOAL, goal)
        self._last_goal = real.clone()  # the next decision's new-episode test compares env goals
        return out


class OraclePlanner(_TransitionMemory):
    """CEM told each row's true car (``car_params``): the exact lag-aware car, one member.

    Needs an env built with ``ParkingConfig(expose_car=True)``; raises ValueError naming the
    key otherwise. The actuator state of each row is carried from the actions it sent (exact
    without action noise; with action noise the real actuators drift from it, as they do for
    every planner). Scored with ``WorstCase`` over its single member (= the nominal return
    along the carried actuator state; ``Nominal``'s mean rollout would restart it each step).
    With ``adapt_cost_to_go`` (default) its cost-to-go lattice turns like the true car too.
    """

    def __init__(self, config: CEMConfig | None = None, cost: CostConfig | None = None, dt: float = 0.1,
                 substeps: int = 5, device="cpu", fallback: BrakePolicy | None = None, adapt_cost_to_go: bool = True):
        if not isinstance(adapt_cost_to_go, bool):
            raise TypeError(f"adapt_cost_to_go must be a bool, got {type(adapt_cost_to_go).__name__}")
        if tuple(ENV_CAR_FIELDS) != tuple(EXACT_CAR_FIELDS):
            raise RuntimeError("envs.simulator.PARAM_NAMES and models.greybox.EXACT_CAR_FIELDS disagree")
        nominal = {k: torch.zeros(1, dtype=torch.float64) for k in EXACT_CAR_FIELDS}
        super().__init__(ExactCarSet(nominal, dt, substeps), config, cost, objective=WorstCase(), device=device,
                         fallback=fallback)
        self.dt, self.substeps = float(dt), int(substeps)
        self._init_memory()
        self._actuator: torch.Tensor | None = None
        self._car: torch.Tensor | None = None
        self.adapt_cost_to_go = adapt_cost_to_go and self.cost_to_go is not None

    def _lattice_wheelbase(self, obs, goal, new_episode):
        """The lattice car turning like each row's true car at full command."""
        if not self.adapt_cost_to_go:
            return None
        params = {k: self._car[:, i] for i, k in enumerate(EXACT_CAR_FIELDS)}
        lattice = self.cost_to_go.config
        lock = torch.minimum(params["steering_gain"], torch.ones_like(params["steering_gain"])) * params["max_steering"]
        wanted = params["wheelbase"] * bicycle_turn(lattice.max_steering) / bicycle_turn(lock)
        return _in_lattice_range(wanted, lattice.wheelbase)

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._actuator = None

    def keep_rows(self, index: torch.Tensor) -> None:
        super().keep_rows(index)
        if self._actuator is not None:
            self._actuator = self._actuator[torch.as_tensor(index, dtype=torch.long)]

    def _read_car(self, tensordict: TensorDictBase) -> None:
        car = tensordict.get(K.CAR_PARAMS, None)
        if car is None:
            raise ValueError(f"the told oracle needs the privileged key {K.CAR_PARAMS!r}: build the env with "
                             "ParkingConfig(expose_car=True)")
        self._car = car.reshape(-1, len(EXACT_CAR_FIELDS)).to(torch.float64)

    def prepare(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        self._read_car(tensordict)
        return super().prepare(tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._read_car(tensordict)
        return super().forward(tensordict)

    def _plan(self, obs, goal, obstacles, mask, new_episode):
        b = obs.shape[0]
        params = {k: self._car[:, i] for i, k in enumerate(EXACT_CAR_FIELDS)}
        starts = self._starts(obs, goal, new_episode)
        if starts is None or self._actuator is None or self._actuator.shape[0] != b:
            actuator = torch.zeros(b, 2, dtype=torch.float64)
        else:  # advance each row's actuators by the action it sent, restart new episodes
            step = ExactCarSet(params, self.dt, self.substeps, self._actuator)
            step.advance(self._last_action)
            actuator = torch.where(starts[:, None], torch.zeros_like(step.actuator), step.actuator)
        self._actuator = actuator
        self._last_obs, self._last_goal = obs.clone(), goal.clone()
        self.model = ExactCarSet(params, self.dt, self.substeps, actuator)
        return super()._plan(obs, goal, obstacles, mask, new_episode)

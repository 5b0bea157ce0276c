"""Online adaptation of the grey-box car's confidence set, one estimator per env row.

The planner-side half of robust-adaptive control (Leurent, Efimov, Maillard 2020): every new
transition of env row b updates row b's ridge estimate (Woodbury, O(p^2) per transition) and
the set shrinks; at each decision the planner asks for the current model set (a
``GreyBoxModelSet`` of ellipsoid points for worst-case CEM/DROP, or a
``GreyBoxIntervalPredictor`` of the parameter box for interval planning). A new episode
restarts its row from the offline prior (``fit_greybox``'s G and moment, optionally discounted
with ``prior_weight`` when the offline car may not be this car). The actuator state each
rollout starts from is tracked here too: as a point (the current lag estimate's filter) and as a
sound box over the parameter box's lags.

``coverage`` measures what the sets promise: the fraction of true next states and of true
H-step trajectories inside the predicted set along held-out episodes.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from torchrl_park.models import interval as iv
from torchrl_park.models.bicycle import speed_from_observation
from torchrl_park.models.confidence import ConfidenceEllipsoid
from torchrl_park.models.greybox import (
    GreyBoxFit,
    GreyBoxIntervalPredictor,
    GreyBoxModelSet,
    clamp_theta,
    episodes_from_dataset,
    filter_rate,
    greybox_step,
    interval_rollout,
    param_boxes,
    physical_theta,
    project_to_physical,
    transition_features,
)
from torchrl_park.models.lag_profile import LagProfile
from torchrl_park.planning import state_filter as sf

SET_KINDS = ("vertices", "axes", "polytope", "samples", "centre")

__all__ = ["AdaptiveCarSet", "SET_KINDS", "coverage"]


def _check_delta(delta) -> float:
    if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not 0.0 < delta < 1.0:
        raise ValueError(f"delta must be a number in (0, 1), got {delta!r}")
    return float(delta)


def discounted_prior(fit: GreyBoxFit, prior_weight: float, recentre: bool = False) -> ConfidenceEllipsoid:
    """The offline estimator with its data counted ``prior_weight`` times (1 = same car).

    ``G = lambda I + w Phi^T Phi``, moment ``w Phi^T (y - Phi theta_0)``: the same estimate
    for w > 0, a wider set, so that data from this car moves it within a few decisions.
    ``recentre=True`` makes the offline estimate the ridge's prior mean instead (moment 0,
    same G): at w = 0 the set is then the a-priori ball around the offline car rather than
    around ``GenericCar`` (the offline data places the centre, this car's data does the rest).
    """
    if not (isinstance(prior_weight, (int, float)) and 0.0 <= prior_weight <= 1.0):
        raise ValueError(f"prior_weight must be in [0, 1], got {prior_weight!r}")
    est = fit.estimator.clone()
    eye = torch.eye(est.dim, dtype=est.dtype, device=est.device)
    theta = est.theta.clone()
    est.gram = est.lam * eye + prior_weight * (est.gram - est.lam * eye)
    est.moment = prior_weight * est.moment
    est.count = (est.count.double() * prior_weight).round().long()
    if recentre:
        est.prior_mean = theta
        est.moment = torch.zeros_like(est.moment)
    est.refresh()
    return est


class AdaptiveCarSet:
    """B online grey-box estimators (one per env row) and the model sets they imply.

    ``observe(observation, action, next_observation, new_episode)`` once per env step;
    ``model_set()`` / ``interval_model()`` before each planning call. Tensors ``[B, ...]``.
    """

    def __init__(self, prior: GreyBoxFit, batch_size: int, delta: float = 0.05, prior_weight: float = 1.0,
                 kind: str = "vertices", num_samples: int = 16, seed: int = 0, num_axes: int = 2,
                 recentre: bool = False, online_noise: bool = False, noise_prior_count: float = 10.0,
                 filter_state: bool = False, physical_members: bool = False, radius_scale: float = 1.0,
                 noisy_radius_scale: float | None = None, noisy_min_std: float = 0.0,
                 noisy_prior_weight: float | None = None, lag_profile: bool = False,
                 metric_projection: bool = False):
        if not isinstance(prior, GreyBoxFit):
            raise TypeError(f"prior must be a GreyBoxFit (fit_greybox), got {type(prior).__name__}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if kind not in SET_KINDS:
            raise ValueError(f"kind must be one of {SET_KINDS}, got {kind!r}")
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}")
        if isinstance(num_axes, bool) or not isinstance(num_axes, int) or not 1 <= num_axes <= prior.estimator.dim:
            raise ValueError(f"num_axes must be an int in [1, {prior.estimator.dim}], got {num_axes!r}")
        for name, value in (("online_noise", online_noise), ("filter_state", filter_state),
                            ("physical_members", physical_members), ("lag_profile", lag_profile),
                            ("metric_projection", metric_projection)):
            if not isinstance(value, bool):
                raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
        for name, value in (("lag_profile", lag_profile), ("metric_projection", metric_projection)):
            if value and not physical_members:
                raise ValueError(f"{name}=True changes the members' physical projection; it needs physical_members=True")
        if isinstance(radius_scale, bool) or not isinstance(radius_scale, (int, float)) or not 0.0 < radius_scale <= 1.0:
            raise ValueError(f"radius_scale must be a number in (0, 1], got {radius_scale!r}")
        if noisy_radius_scale is not None and (isinstance(noisy_radius_scale, bool) or not isinstance(
                noisy_radius_scale, (int, float)) or not 0.0 <= noisy_radius_scale <= 1.0):
            raise ValueError(f"noisy_radius_scale must be None or a number in [0, 1] (0: the estimate alone), "
                             f"got {noisy_radius_scale!r}")
        if isinstance(noisy_min_std, bool) or not isinstance(noisy_min_std, (int, float)) \
                or not 0.0 <= noisy_min_std < math.inf:
            raise ValueError(f"noisy_min_std must be a finite number >= 0 (m), got {noisy_min_std!r}")
        if isinstance(noise_prior_count, bool) or not isinstance(noise_prior_count, (int, float)) \
                or not noise_prior_count > 0:
            raise ValueError(f"noise_prior_count must be a number > 0, got {noise_prior_count!r}")
        self.num_axes = num_axes
        self.online_noise, self.noise_prior_count = online_noise, float(noise_prior_count)
        self.filter_state = filter_state
        self.physical_members = physical_members
        self.delta = _check_delta(delta)
        self.fit = prior
        self.config = prior.config
        self.noise_scale = prior.noise_scale.to(torch.float64)
        self.prior = discounted_prior(prior, prior_weight, recentre)
        self.batch_size = batch_size
        self.kind, self.num_samples = kind, num_samples
        self.generator = torch.Generator().manual_seed(int(seed))
        self.prior.radius_scale = self.radius_scale = float(radius_scale)
        self.noisy_radius_scale = None if noisy_radius_scale is None else float(noisy_radius_scale)
        self.noisy_min_std = float(noisy_min_std)
        if noisy_prior_weight is not None and (isinstance(noisy_prior_weight, bool) or not isinstance(
                noisy_prior_weight, (int, float)) or not 0.0 <= noisy_prior_weight <= 1.0):
            raise ValueError(f"noisy_prior_weight must be None or a number in [0, 1], got {noisy_prior_weight!r}")
        if noisy_prior_weight is not None and not online_noise:
            raise ValueError("noisy_prior_weight needs online_noise=True (the set is rebuilt from its prior "
                             "every transition there)")
        self.noisy_prior = None if noisy_prior_weight is None else discounted_prior(prior, noisy_prior_weight, recentre)
        self.noisy_prior_rows = torch.zeros(batch_size, dtype=torch.bool)
        """``noisy_prior_weight``: the rows whose set is built on that prior for the rest of their episode."""
        self.estimator = self.prior.expand(batch_size)
        self.metric_projection = metric_projection
        """Members outside the physical region moved to its nearest point in the set's own metric
        (``greybox.project_to_physical``) before the projection, instead of clamped."""
        self.lag_profile = LagProfile(batch_size, self.config) if lag_profile else None
        """``lag_profile``: the lags each row's own data admits (``models.lag_profile``); the
        members' lags are held inside them."""
        self._q = filter_rate(self.estimator.theta, self.config)
        self.actuator = torch.zeros(batch_size, 2, dtype=torch.float64)
        self.actuator_lo = torch.zeros_like(self.actuator)
        self.actuator_hi = torch.zeros_like(self.actuator)
        self._zero_channel_stats(torch.ones(batch_size, dtype=torch.bool))
        self.state: torch.Tensor | None = None
        """The filtered current state ``[B, 6]`` (``filter_state``), None before any transition."""
        self.state_variance = torch.zeros(batch_size, 6, dtype=torch.float64)
        """Variance ``[B, 6]`` of the filtered state's error (0 where no observation noise is seen)."""
        self._innovation = torch.zeros(batch_size, 6, dtype=torch.float64)
        self._innovation_ok = torch.zeros(batch_size, dtype=torch.bool)
        self._cross = torch.zeros(batch_size, 6, dtype=torch.float64)
        self._square = torch.zeros(batch_size, 6, dtype=torch.float64)
        self._pairs = torch.zeros(batch_size, dtype=torch.float64)
        self._jac_trace = torch.zeros(batch_size, 6, dtype=torch.float64)
        self._singles = torch.zeros(batch_size, dtype=torch.float64)
        self._ekf_state = torch.zeros(batch_size, sf.STATE_DIM, dtype=torch.float64)
        self._ekf_cov = torch.zeros(batch_size, sf.STATE_DIM, sf.STATE_DIM, dtype=torch.float64)
        self._ekf_on = torch.zeros(batch_size, dtype=torch.bool)
        self._ekf_nis = torch.ones(batch_size, dtype=torch.float64)
        self._ekf_scale = torch.ones(batch_size, dtype=torch.float64)
        self._sync_radius()

    def _sync_radius(self) -> None:
        """With ``noisy_radius_scale``, each row's radius factor follows its observation-noise
        test (``_ekf_on``; with ``noisy_min_std``, only where the filtered position's deviation
        also exceeds it): the noisy rows' factor there, ``radius_scale`` elsewhere."""
        if self.noisy_radius_scale is not None:
            noisy = self._noisy_rows()
            self.estimator.radius_scale = torch.where(
                noisy, torch.tensor(self.noisy_radius_scale, dtype=torch.float64),
                torch.tensor(self.radius_scale, dtype=torch.float64))

    def _noisy_rows(self) -> torch.Tensor:
        """Rows ``[B]`` whose observation-noise test fires (with ``noisy_min_std``, only where the
        filtered position's deviation also exceeds it)."""
        noisy = self._ekf_on
        if self.noisy_min_std > 0.0:
            noisy = noisy & (self.position_std() > self.noisy_min_std)
        return noisy

    # --- online noise scales ---------------------------------------------------------------
    _CHANNEL_STATS = ("_chan_gram", "_chan_moment", "_chan_rss0", "_chan_count", "_chan_speed2")

    def _zero_channel_stats(self, rows: torch.Tensor) -> None:
        """This episode's unscaled per-channel sums (``online_noise``), zeroed for ``rows``."""
        b, p, c = self.batch_size, self.estimator.dim, len(self.noise_scale)
        shapes = {"_chan_gram": (b, c, p, p), "_chan_moment": (b, c, p), "_chan_rss0": (b, c), "_chan_count": (b, c),
                  "_chan_speed2": (b, c)}
        for name, shape in shapes.items():
            old = getattr(self, name, None)
            zero = torch.zeros(shape, dtype=torch.float64)
            if old is None or old.shape != shape:
                setattr(self, name, zero)
            else:
                setattr(self, name, torch.where(rows.view(-1, *([1] * (len(shape) - 1))), zero, old))

    @property
    def channel_noise(self) -> torch.Tensor:
        """Per-row channel noise scales ``[B, 3]`` the set is built with.

        Without ``online_noise`` the offline fit's (``GreyBoxFit.noise_scale``). With it, the
        larger of that and this episode's residual scale: ``sigma^2 = (n0 sigma_0^2 + RSS) /
        (n0 + n)``, RSS of the current estimate on this episode's rows, ``n0 =
        noise_prior_count`` pseudo-rows at the offline scale. Why: under observation or action
        noise the offline (clean-data) scale makes every noisy transition look exact and the
        set becomes confidently wrong; the self-normalised bound assumes the noise scale
        (Abbasi-Yadkori et al. 2011), so the scale is estimated from the car's own data.
        """
        base = self.noise_scale.expand(self.batch_size, -1)
        if not self.online_noise:
            return base
        d = self.estimator.theta - self.estimator.prior_mean  # [B, p]
        rss = self._chan_rss0 - 2.0 * (self._chan_moment * d[:, None]).sum(-1) \
            + torch.einsum("bp,bcpq,bq->bc", d, self._chan_gram, d)
        n0 = self.noise_prior_count
        var = (n0 * base ** 2 + rss.clamp(min=0.0)) / (n0 + self._chan_count)
        return torch.maximum(base, var.sqrt())

    @property
    def noise_per_speed(self) -> torch.Tensor:
        """``[B, 3]``: each channel's noise in excess of the offline scale, per m/s of the
        episode's RMS speed over the rows it learned from (``sqrt(sigma^2 - sigma_0^2) / v_rms``;
        0 without ``online_noise`` or before any row).

        Why per speed: a noisy steering command moves the yaw rate by ``v dYaw/d(command)`` and
        the slip velocity likewise, so the yaw and slip residuals of action noise grow with the
        speed, and a residual scale averaged over the episode's speeds is one at its RMS speed
        (``RobustAdaptivePlanner(step_noise_margin)`` scales it back to each predicted step's)."""
        if not self.online_noise:
            return torch.zeros(self.batch_size, len(self.noise_scale), dtype=torch.float64)
        base = self.noise_scale.expand(self.batch_size, -1)
        excess = (self.channel_noise ** 2 - base ** 2).clamp(min=0.0).sqrt()
        rms = (self._chan_speed2 / self._chan_count.clamp(min=1.0)).sqrt()
        return torch.where(rms > 0, excess / rms.clamp(min=1e-9), torch.zeros_like(excess))

    def _learn_scaled(self, phi: torch.Tensor, y: torch.Tensor, ok: torch.Tensor, speed: torch.Tensor) -> None:
        """``online_noise``: add the rows unscaled, re-estimate the scales, rebuild the set from
        the prior plus this episode's rows at the current scales (a 7 x 7 solve per row);
        ``speed [B]``: each transition's starting speed (``noise_per_speed``)."""
        keep = ok.to(torch.float64)
        self._chan_speed2 = self._chan_speed2 + keep * speed[:, None] ** 2
        phi = torch.where(ok[..., None], phi, torch.zeros_like(phi))
        residual = torch.where(ok, y - (phi * self.estimator.prior_mean[:, None]).sum(-1), torch.zeros_like(y))
        self._chan_gram = self._chan_gram + phi[..., :, None] * phi[..., None, :]
        self._chan_moment = self._chan_moment + phi * residual[..., None]
        self._chan_rss0 = self._chan_rss0 + residual ** 2
        self._chan_count = self._chan_count + keep
        est = self.estimator
        gram, moment = self._prior_sums()
        for _ in range(2):  # scales <- estimate <- scales: one more pass settles both
            inv_var = self.channel_noise.reciprocal() ** 2  # [B, 3]
            est.gram = gram + (self._chan_gram * inv_var[..., None, None]).sum(1)
            est.moment = moment + (self._chan_moment * inv_var[..., None]).sum(1)
            est.refresh()
        self.estimator.count = self.estimator.count + ok.sum(-1)

    def _prior_sums(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's prior Gram matrix ``[B, p, p]`` and moment ``[B, p]``: ``noisy_prior``'s on
        ``noisy_prior_rows``, the prior's elsewhere.

        Why (``noisy_prior_weight``): under observation noise single-step rows are
        errors-in-variables data (noisy regressors), whose fit is biased and whose set stays
        wide; counted against the offline data at full weight they still move the estimate,
        but no longer make it. On development episodes of ``parallel`` under observation noise
        this episode's fit alone, planned on without the set, the grown margin or the speed
        limit, touched in 6 of 10; with the offline data at full weight, in none (docs/RESULTS.md, 0.14)."""
        p = self.estimator.dim
        gram = self.prior.gram.expand(self.batch_size, p, p)
        moment = self.prior.moment.expand(self.batch_size, p)
        if self.noisy_prior is None or not bool(self.noisy_prior_rows.any()):
            return gram, moment
        rows = self.noisy_prior_rows
        return (torch.where(rows[:, None, None], self.noisy_prior.gram.expand_as(gram), gram),
                torch.where(rows[:, None], self.noisy_prior.moment.expand_as(moment), moment))

    # --- the state filter -------------------------------------------------------------------
    _FILTER_STATS = ("_innovation", "_innovation_ok", "_cross", "_jac_trace", "_square", "_pairs", "_singles",
                     "state_variance",
                     "_ekf_state", "_ekf_cov", "_ekf_on", "_ekf_nis", "_ekf_scale")
    MIN_FILTER_PAIRS = 5
    """Innovation pairs a row needs before its observation-noise estimate is used."""
    NOISE_CORRELATION = 0.2
    """A lag-1 position-innovation correlation below ``-NOISE_CORRELATION`` means observation
    noise (measured on free-motion data: -0.58..-0.43 with noise of 0.02-0.15, +0.1..+0.95 clean)."""
    _STATE_ERROR_OF_DIM = (0, 1, 2, 3)
    """``STEP_ERROR_DIMS`` index of each filter state dim (x, y, heading, speed)."""
    NIS_AVERAGING = 0.1
    """Weight of the newest normalised innovation squared in the filter's running mean of it."""
    PROCESS_RATE = 0.1
    """Exponent of the per-step process-covariance update ``scale *= mean_nis ** PROCESS_RATE``
    (chosen on tuning-seed episodes under observation noise / the combined condition among 0,
    0.02, 0.05, 0.1, 0.2: position error 0.20/0.13/0.10/0.09/0.09 and 0.07/0.07/0.06/0.06/0.06
    m rms, raw 0.20; without adaptation a wrong estimate drags a row's filter off by up to 0.8 m)."""
    MAX_PROCESS_SCALE = 1e4
    """Most the filter's process covariance may grow by (a bound, not a tuned value)."""
    MIN_NOISE_VARIANCE = 1e-8
    """Floor of the observation-noise variance in the filter's update (a coordinate whose noise
    is estimated at 0 is trusted almost fully, and the innovation covariance stays invertible)."""

    def _reset_filter(self, rows: torch.Tensor) -> None:
        for name in self._FILTER_STATS:
            value = getattr(self, name)
            mask = rows.view(-1, *([1] * (value.dim() - 1)))
            setattr(self, name, torch.where(mask, torch.zeros_like(value), value))
        if self.state is not None:
            self.state = torch.where(rows[:, None], torch.full_like(self.state, float("nan")), self.state)
        self._sync_radius()

    def observation_noise(self) -> torch.Tensor:
        """Per-row observation-noise variance ``[B, 6]`` (0 until ``MIN_FILTER_PAIRS``).

        White observation noise ``v`` makes consecutive one-step innovations ``e_t = z_{t+1} -
        f(z_t)`` share ``v_{t+1}`` with opposite signs: ``cov(e_t, e_{t+1})_ii = -r_i J_ii``, ``J``
        the step's Jacobian at ``z_{t+1}``, while model error and process noise are positively or
        not correlated. So ``r = max(0, -sum(e_t e_{t+1}) / sum(J_ii))`` over the steps and over
        each pair (x, y), (vx, vy), (cos, sin) -- the trace matters: a position passes through the
        step whole (``J_xx + J_yy = 2``), a unit heading vector's noise only along the circle and a
        velocity's only along the heading (``~1`` each; the plain mean halved their noise) -- in
        rows whose position innovations correlate below ``-NOISE_CORRELATION`` (0 elsewhere).
        """
        pairs = self._pairs.clamp(min=1.0)[:, None]
        cross = (-self._cross / pairs).reshape(self.batch_size, 3, 2).mean(-1)
        passed = (self._jac_trace.reshape(self.batch_size, 3, 2).sum(-1) / pairs).clamp(min=1e-3)
        noise = 2.0 * cross / passed
        square = (self._square / self._singles.clamp(min=1.0)[:, None]).reshape(self.batch_size, 3, 2).mean(-1)
        # Only a clearly negative lag-1 correlation of the position innovations is noise (white
        # noise alone gives -0.5; model error is positively correlated): that decides per row.
        noisy = (cross[:, 0] > self.NOISE_CORRELATION * square[:, 0])[:, None]
        r = torch.where(noisy, noise.clamp(min=0.0), torch.zeros_like(noise)).repeat_interleave(2, dim=-1)
        return torch.where((self._pairs >= self.MIN_FILTER_PAIRS)[:, None], r, torch.zeros_like(r))

    def _step_jacobian_diagonal(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``d f_i / d z_i`` ``[B, 6]`` of the estimate's step at ``obs`` (central differences)."""
        eps = 1e-6
        offsets = torch.eye(6, dtype=torch.float64) * eps
        points = torch.cat([obs[:, None] + offsets, obs[:, None] - offsets], 1).reshape(-1, 6)
        out, _ = greybox_step(sf.repeat_rows(self.estimator.theta, 12), points, sf.repeat_rows(act, 12),
                              sf.repeat_rows(self.actuator, 12), self.config, sf.repeat_rows(self._q, 12))
        out = out.reshape(self.batch_size, 12, 6)
        return torch.diagonal(out[:, :6] - out[:, 6:], dim1=-2, dim2=-1) / (2 * eps)

    def _filter(self, obs: torch.Tensor, act: torch.Tensor, nxt: torch.Tensor, valid) -> None:
        """One predict/correct step per row of the extended Kalman filter (``state_filter``).

        The parameters are the set's: each step starts from its estimate with covariance
        ``G^-1`` and no correlation with the pose (a "consider" filter: their doubt widens the
        prediction, the filter does not re-estimate them). Process noise of the pose: the
        calibrated one-step error of an identified car, scaled up while the innovations are
        larger than the filter expects (the parameters' share included). A row's filter starts,
        from the observation itself with the noise as its covariance, at a transition where
        observation noise is seen, and restarts so after one that is not learned from (contact).
        Rows without observation noise (``r = 0``) keep the observation itself, bit for bit.
        """
        theta, q_rate = self.estimator.theta, self._q
        pred_raw, _ = greybox_step(theta, obs, act, self.actuator, self.config, q_rate)
        innovation = nxt - pred_raw
        ok = torch.ones(self.batch_size, dtype=torch.bool) if valid is None \
            else torch.as_tensor(valid).reshape(self.batch_size).bool()
        ok = ok & torch.isfinite(innovation).all(-1)
        pair = ok & self._innovation_ok
        self._cross = self._cross + torch.where(pair[:, None], innovation * self._innovation, 0.0)
        self._jac_trace = self._jac_trace + torch.where(pair[:, None], self._step_jacobian_diagonal(obs, act), 0.0)
        self._pairs = self._pairs + pair.double()
        self._square = self._square + torch.where(ok[:, None], innovation ** 2, 0.0)
        self._singles = self._singles + ok.double()
        self._innovation = torch.where(ok[:, None], innovation, self._innovation)
        self._innovation_ok = ok
        r = self.observation_noise()
        noisy = (r > 0).any(-1) & ok
        running = self._ekf_on & noisy
        # A coordinate whose noise the lag-1 test cannot separate from model error (r = 0 in a
        # noisy row) gets the most its innovations allow, half their variance: trusting it as
        # exact would let e.g. a slow car's noisy velocity turn the heading around.
        half_var = 0.5 * self._square / self._singles.clamp(min=1.0)[:, None]
        r_floor = torch.where(r > 0, r, half_var).clamp(min=self.MIN_NOISE_VARIANCE)
        d, p = sf.STATE_DIM, self.estimator.dim
        state, cov = self._ekf_state, self._ekf_cov
        if bool(running.any()):
            step = self.fit.step_error
            process = (step[list(self._STATE_ERROR_OF_DIM)] ** 2) if step is not None \
                else torch.zeros(d, dtype=torch.float64)
            joint = torch.cat([state, theta], -1)
            joint_cov = torch.zeros(self.batch_size, d + p, d + p, dtype=torch.float64)
            joint_cov[:, :d, :d] = cov
            # The innovation test's scale applies to the parameters' share of the doubt too.
            joint_cov[:, d:, d:] = self.estimator.gram_inv * self._ekf_scale[:, None, None]
            pred, pred_cov, actuator_next = sf.predict(joint, joint_cov, act, self.actuator, process, self.config,
                                                       q_rate, self._ekf_scale)
            upd, upd_cov, nis = sf.correct(pred, pred_cov, nxt, r_floor, actuator_next, self.config)
            upd, upd_cov = upd[:, :d], upd_cov[:, :d, :d]
            good = running & torch.isfinite(upd).all(-1) & torch.isfinite(upd_cov).flatten(1).all(-1) \
                & torch.isfinite(nis)
            state = torch.where(good[:, None], upd, state)
            cov = torch.where(good[:, None, None], upd_cov, cov)
            # Innovations larger than the filter expects: the model misses more than its process
            # noise says (a wrong estimate's error persists from step to step). The process
            # covariance is integrated up while the innovations' running mean exceeds 1 and back
            # down (never below 1x) while it is under 1.
            a = self.NIS_AVERAGING
            mean_nis = (1.0 - a) * self._ekf_nis + a * nis.clamp(max=self.MAX_PROCESS_SCALE)
            self._ekf_nis = torch.where(good, mean_nis, self._ekf_nis)
            scale = (self._ekf_scale * self._ekf_nis ** self.PROCESS_RATE).clamp(1.0, self.MAX_PROCESS_SCALE)
            self._ekf_scale = torch.where(good, scale, self._ekf_scale)
            running = good
        # (Re)start where the filter is not running: from the observation, its noise as covariance.
        fresh = sf.state_of_observation(nxt)
        start_var = torch.stack([r_floor[:, 0], r_floor[:, 1], r_floor[:, 4:6].mean(-1), r_floor[:, 2:4].mean(-1)], -1)
        self._ekf_nis = torch.where(running, self._ekf_nis, torch.ones_like(self._ekf_nis))
        self._ekf_scale = torch.where(running, self._ekf_scale, torch.ones_like(self._ekf_scale))
        self._ekf_state = torch.where(running[:, None], state, fresh)
        self._ekf_cov = torch.where(running[:, None, None], cov, torch.diag_embed(start_var))
        use = noisy & torch.isfinite(fresh).all(-1)
        self._ekf_on = use
        if bool(use.any()):
            _, actuator_next = greybox_step(theta, nxt, act, self.actuator, self.config, q_rate)
            filtered = sf.observation_of_state(self._ekf_state, actuator_next, theta, self.config)
            self.state = torch.where(use[:, None], filtered, nxt)
            h = sf.observation_jacobian(self._ekf_state, actuator_next, theta, self.config)[..., :d]
            variance = torch.diagonal(h @ self._ekf_cov @ h.transpose(1, 2), dim1=-2, dim2=-1)
            self.state_variance = torch.where(use[:, None], variance, torch.zeros_like(variance))
        else:  # no row filtered (clean observations): the observation itself, no doubt
            self.state, self.state_variance = nxt.clone(), torch.zeros(self.batch_size, 6, dtype=torch.float64)
        self._sync_radius()

    QUIET_PAIRS = 10
    """Innovation pairs (1 s at 10 Hz) before ``quiet_rows`` trusts a row's silent noise test:
    at ``MIN_FILTER_PAIRS`` the test had not yet fired on one lot of the combined condition
    (observation noise 0.15), whose residuals then read as 2.6 m of step margin per m/s; it
    fired a decision later."""

    def quiet_rows(self) -> torch.Tensor:
        """``[B]``: rows whose observation-noise test has run for ``QUIET_PAIRS`` innovation
        pairs and sees no observation noise; every row without ``filter_state`` (no test)."""
        if not self.filter_state:
            return torch.ones(self.batch_size, dtype=torch.bool)
        seen = (self.observation_noise() > 0).any(-1) | self._ekf_on
        return (self._pairs >= self.QUIET_PAIRS) & ~seen

    def position_std(self) -> torch.Tensor:
        """Standard deviation ``[B]`` of the filtered position (per axis, the larger of x and y)."""
        return self.state_variance[:, :2].amax(-1).clamp(min=0.0).sqrt()

    def filtered(self, observation: torch.Tensor) -> torch.Tensor:
        """The filtered state where one exists (``filter_state``), else ``observation`` itself;
        ``observation`` is the one of the last ``observe`` (its ``next_observation``)."""
        if not self.filter_state or self.state is None or self.state.shape != observation.shape:
            return observation
        ok = torch.isfinite(self.state).all(-1)
        return torch.where(ok[:, None], self.state.to(observation.dtype), observation)

    # --- state -----------------------------------------------------------------------------
    def reset(self, rows: torch.Tensor | None = None) -> None:
        """Restart ``rows`` (bool ``[B]``, all when None) from the prior, actuators at rest."""
        if rows is None:
            rows = torch.ones(self.batch_size, dtype=torch.bool)
        rows = torch.as_tensor(rows)
        if rows.dtype != torch.bool or rows.shape != (self.batch_size,):
            raise ValueError(f"rows must be a bool tensor [{self.batch_size}], got {rows.dtype} {tuple(rows.shape)}")
        self.estimator.reset_rows(rows, self.prior)
        self.noisy_prior_rows = self.noisy_prior_rows & ~rows
        self._zero_channel_stats(rows)
        self._reset_filter(rows)
        if self.lag_profile is not None:
            self.lag_profile.reset(rows)
        self._q = filter_rate(self.estimator.theta, self.config)
        zero = torch.zeros_like(self.actuator)
        for name in ("actuator", "actuator_lo", "actuator_hi"):
            setattr(self, name, torch.where(rows[:, None], zero, getattr(self, name)))

    def keep_rows(self, index: torch.Tensor) -> None:
        """Keep only the env rows ``index`` (evaluation drops finished episodes)."""
        index = torch.as_tensor(index, dtype=torch.long)
        est = self.estimator
        for name in ("gram", "gram_inv", "moment", "logdet", "count", "prior_mean"):
            setattr(est, name, getattr(est, name)[index])
        est.batch_size = len(index)
        self.batch_size = len(index)
        self._q = self._q[index]
        self.noisy_prior_rows = self.noisy_prior_rows[index]
        if self.lag_profile is not None:
            self.lag_profile.keep_rows(index)
        if self.state is not None:
            self.state = self.state[index]
        for name in ("actuator", "actuator_lo", "actuator_hi", *self._CHANNEL_STATS, *self._FILTER_STATS):
            setattr(self, name, getattr(self, name)[index])
        self._sync_radius()

    def _check_rows(self, name: str, value: torch.Tensor, last: int) -> torch.Tensor:
        if not torch.is_tensor(value):
            raise TypeError(f"{name} must be a tensor, got {type(value).__name__}")
        if value.shape != (self.batch_size, last):
            raise ValueError(f"{name} must be [{self.batch_size}, {last}], got {tuple(value.shape)}")
        return value.to(torch.float64)

    def observe(self, observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor,
                new_episode: torch.Tensor | None = None, valid: torch.Tensor | None = None,
                learn: bool = True) -> None:
        """Add one transition per env row; ``new_episode [B]`` marks rows whose ``observation``
        starts an episode (restarted first), ``valid [B]`` rows to skip (e.g. in contact).
        ``learn=False`` only advances the actuator states (a frozen set)."""
        obs = self._check_rows("observation", observation, 6)
        act = self._check_rows("action", action, 2).clamp(-1.0, 1.0)
        nxt = self._check_rows("next_observation", next_observation, 6)
        if new_episode is not None:
            self.reset(torch.as_tensor(new_episode).reshape(self.batch_size).bool())
        if self.filter_state:
            self._filter(obs, act, nxt, valid)
        phi, y, ok = transition_features(obs, act, nxt, self.actuator, self._q, self.config)
        if valid is not None:
            ok = ok & torch.as_tensor(valid).reshape(self.batch_size, 1).bool()
        if self.noisy_prior is not None:
            self.noisy_prior_rows = self.noisy_prior_rows | self._noisy_rows()
        # The actuator box follows the current parameter box's lags (before this update).
        _, (q_lo, q_hi) = param_boxes(*self.estimator.box(self.delta), self.config)
        n = self.config.substeps
        r_box = (q_lo[:, None] ** n, q_hi[:, None] ** n)
        lo, hi = iv.add((act, act), iv.mul(iv.sub((self.actuator_lo, self.actuator_hi), (act, act)), r_box))
        self.actuator_lo, self.actuator_hi = lo, hi
        self.actuator = act + (self.actuator - act) * (self._q[:, None] ** n)
        if self.lag_profile is not None:
            self.lag_profile.observe(obs, act, nxt, ok[:, 0] if learn else torch.zeros_like(ok[:, 0]))
        if learn and self.online_noise:
            self._learn_scaled(phi, y, ok, speed_from_observation(obs))
            self._q = filter_rate(self.estimator.theta, self.config)
        elif learn:
            self.estimator.update(phi / self.noise_scale[:, None], y / self.noise_scale, ok)
            self._q = filter_rate(self.estimator.theta, self.config)

    def advance(self, observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor,
                starts: torch.Tensor) -> None:
        """``observe`` the transition a policy saw between two calls, where ``starts [B]`` marks
        the rows whose ``next_observation`` begins an episode: their "transition" spans two
        episodes, so it is not learnt from, and they restart after the actuator update."""
        starts = torch.as_tensor(starts).reshape(self.batch_size).bool().cpu()
        self.observe(observation, action, next_observation, valid=~starts)
        if bool(starts.any()):
            self.reset(starts)

    # --- sets ------------------------------------------------------------------------------
    @property
    def theta(self) -> torch.Tensor:
        return self.estimator.theta

    def parameter_box(self, delta: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.estimator.box(self.delta if delta is None else _check_delta(delta))

    def member_parameters(self, delta: float | None = None) -> torch.Tensor:
        """The finite model set ``[K, B, 7]`` of kind ``self.kind`` (estimate first): ``vertices``
        the 2p axis ends, ``axes`` the ends of the ``num_axes`` longest axes (2 num_axes + 1
        members: the directions the data has not pinned down yet), ``polytope`` the 2^p
        corners, ``samples`` ``num_samples`` surface points, ``centre`` the estimate alone."""
        delta = self.delta if delta is None else _check_delta(delta)
        est = self.estimator
        if self.kind == "vertices":
            points = est.vertices(delta)
        elif self.kind == "axes":  # the num_axes longest semi-axes (both ends): the least-known directions
            axes = est.axes(delta)  # [B, p, p], rows by ascending eigenvalue of G: longest first
            longest = axes[:, : self.num_axes]
            theta = est.theta[:, None]
            points = torch.cat([theta, theta + longest, theta - longest], 1)
        elif self.kind == "polytope":
            points = torch.cat([est.theta[:, None], est.polytope(delta)], 1)
        elif self.kind == "samples":
            points = torch.cat([est.theta[:, None], est.samples(delta, self.num_samples, self.generator)], 1)
        else:
            points = est.theta[:, None]
        if self.physical_members:
            if self.metric_projection:
                points = project_to_physical(points, est.gram)
            points = physical_theta(points, self.lag_weight_bounds(points))
        return points.transpose(0, 1).contiguous()

    def lag_weight_bounds(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(w_lo, w_hi)`` ``[B, M]`` for the cars ``points [B, M, 7]``: the filter weights of
        the lags at which each reproduces its row's speed data at level ``delta``
        (``lag_profile``, ``LagProfile.member_weight_bounds``), None without it."""
        if self.lag_profile is None:
            return None
        t = clamp_theta(points)
        params = torch.stack([t[..., 0] + t[..., 1], t[..., 2], t[..., 3]], -1)
        return self.lag_profile.member_weight_bounds(params, self.channel_noise[:, 0], self.delta)

    def model_set(self, delta: float | None = None, tracking: tuple[float, float, float] | None = None,
                  reserve: float = 0.0) -> GreyBoxModelSet:
        """The current model set for the planner; rollouts start from each row's actuator state
        (``tracking``: the members follow the estimate's trajectory; ``reserve``: the
        acceleration commands after the first step held inside the range; ``GreyBoxModelSet``)."""
        return GreyBoxModelSet(self.member_parameters(delta), self.config, self.actuator, tracking, reserve)

    def interval_model(self, delta: float | None = None, step_error: bool = True) -> GreyBoxIntervalPredictor:
        """The parameter box as an interval model, from each row's actuator box, widened each
        step by the fit's calibrated one-step error unless ``step_error=False``."""
        lo, hi = self.parameter_box(delta)
        return GreyBoxIntervalPredictor(lo, hi, self.config, self.actuator_lo, self.actuator_hi,
                                        self.fit.step_error if step_error else None)

    def widths(self, delta: float | None = None) -> torch.Tensor:
        """Parameter-box widths ``[B, 7]`` (for logging the shrinking set)."""
        lo, hi = self.parameter_box(delta)
        return hi - lo


# --------------------------------------------------------------------------------------------
# Coverage on held-out episodes
# --------------------------------------------------------------------------------------------
def _inside(lo: torch.Tensor, hi: torch.Tensor, truth: torch.Tensor, tolerance: float) -> torch.Tensor:
    return ((truth >= lo - tolerance) & (truth <= hi + tolerance)).all(-1)


def coverage(prior: GreyBoxFit, data: TensorDictBase | dict, horizon: int, delta: float = 0.05,
             mode: str = "interval", online: bool = True, prior_weight: float = 1.0,
             tolerance: float = 1e-6, kind: str = "vertices", step_error: bool = True,
             recentre: bool = False, online_noise: bool = False, physical_members: bool = False,
             radius_scale: float = 1.0) -> dict[str, float]:
    """Fraction of true next states and true ``horizon``-step trajectories inside the predicted set.

    Every held-out episode runs through its own ``AdaptiveCarSet`` row (``online=True``: the
    set is updated with each transition, as during an episode; ``False``: the prior set only).
    At each step whose next ``horizon`` transitions lie in the episode, the set predicts the
    trajectory from the true state along the true actions: ``mode="interval"`` the sound box
    of the parameter box (actuator box included; widened by the fit's calibrated one-step error
    unless ``step_error=False``), ``"members"`` the per-dimension hull of the finite model set's
    trajectories (parameters only). ``online_noise``, ``physical_members``, ``radius_scale`` as
    in ``AdaptiveCarSet``. A step counts as covered when every coordinate of every true state
    is inside (``tolerance`` for float round-off). Also returns the mean widths of the
    predicted position box at the first and last step.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
    if mode not in ("interval", "members"):
        raise ValueError(f"mode must be 'interval' or 'members', got {mode!r}")
    ep = episodes_from_dataset(data) if isinstance(data, TensorDictBase) else data
    if not isinstance(ep, dict) or "observation" not in ep:
        raise TypeError("data must be a dataset TensorDict or episodes_from_dataset's dict")
    obs, act, nxt = ep["observation"], ep["action"], ep["next_observation"]
    ok = ep["valid"] & ~ep.get("crashed", torch.zeros_like(ep["valid"]))
    e, steps = ok.shape
    online_set = AdaptiveCarSet(prior, e, delta=delta, prior_weight=prior_weight, kind=kind, recentre=recentre,
                                online_noise=online_noise, physical_members=physical_members,
                                radius_scale=radius_scale)
    # A window is usable when all its transitions are valid (padding and contact excluded).
    contiguous = torch.zeros(e, steps, dtype=torch.long)  # length of the valid run starting at t
    acc = torch.zeros(e, dtype=torch.long)
    for t in range(steps - 1, -1, -1):
        acc = torch.where(ok[:, t], acc + 1, torch.zeros_like(acc))
        contiguous[:, t] = acc
    hits1 = hitsH = count = 0
    width_first, width_last = [], []
    pad = torch.zeros(e, horizon, 2, dtype=torch.float64)
    for t in range(steps):
        window = contiguous[:, t] >= horizon
        if window.any():
            acts = torch.cat([act[:, t:t + horizon], pad], 1)[:, :horizon]
            truth = nxt[:, t:t + horizon]
            if mode == "interval":
                lo_p, hi_p = online_set.parameter_box()
                lo, hi = interval_rollout(lo_p, hi_p, obs[:, t], obs[:, t], acts, online_set.actuator_lo,
                                          online_set.actuator_hi, online_set.config,
                                          step_error=prior.step_error if step_error else None)
            else:
                model = online_set.model_set()
                states, state = [], obs[:, t]
                for h in range(horizon):
                    state = model(state, acts[:, h])
                    states.append(state)
                traj = torch.stack(states, 2)  # [K, E, H, 6]
                lo, hi = traj.amin(0), traj.amax(0)
            inside = _inside(lo, hi, truth, tolerance)  # [E, H]
            hits1 += int((inside[:, 0] & window).sum())
            hitsH += int((inside.all(-1) & window).sum())
            count += int(window.sum())
            span = (hi - lo)[..., :2].norm(dim=-1)
            width_first.append(span[window, 0])
            width_last.append(span[window, -1])
        online_set.observe(obs[:, t], act[:, t], nxt[:, t], valid=ok[:, t], learn=online)
    if count == 0:
        raise ValueError(f"no window of {horizon} valid transitions in the data")
    return {
        "one_step": hits1 / count,
        "trajectory": hitsH / count,
        "windows": float(count),
        "position_width_first": float(torch.cat(width_first).mean()),
        "position_width_last": float(torch.cat(width_last).mean()),
        "level": 1.0 - delta,
        "horizon_s": horizon * prior.config.dt,
    }

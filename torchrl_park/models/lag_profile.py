"""A data bound on the actuator lag: the profile of the speed channel's fit over a grid of lags.

Why: the grey-box set (``models.greybox``) carries the lag inside its linear parameters, as the
split of the acceleration gain between the command (``theta0``) and the actuator state
(``theta1``), with the actuator states filtered at the *estimate's* lag (pseudo-linear
regression). A car that floors the throttle from rest and then runs at the speed limit gives
rows where command and actuator state agree and no row at the limit, so the split is not
identified: the set's longest axis runs along it and its members reach the ``MAX_LAG_WEIGHT``
cap (a 1.96 s lag) on a car with none. Yet such a member is refuted by the very data the set
was built on: run from rest with its own lag, it would have taken seconds to reach the
acceleration the car showed in its first decisions. The ellipsoid cannot see that, because it
scores every member on the estimate's actuator history.

``LagProfile`` runs each lag of a fixed grid on its own actuator history. For a lag ``L`` the
speed channel is linear in ``p`` = (gain, drag, rolling resistance) given ``L``'s history ``s_L``:
``dv/dt = g ((1 - w_L) c + w_L s_L) - drag v_mid - rolling sign(v)``; per env row and grid lag it
keeps that fit's normal equations (3 x 3, O(G) per transition for G grid lags), from which the
residual sum of any car ``(p, L)`` is a quadratic form. A member of the set keeps its gain,
drag and rolling resistance, and its lag is held inside the grid lags at which *that car*
reproduces the data about as well as at its own best lag: residual sum at most
``sigma^2 chi2_1(1 - delta)`` above that best (the profile-likelihood interval of the lag for
the member's ``p``; ``sigma`` the larger of the channel's noise scale and the best fit's own
residual scale over every lag and ``p``, so that model error widens it), widened to the
neighbouring grid lags (the true lag lies between grid points).

Why per member and not the lags any ``p`` admits: while the throttle is floored the command and
the rolling resistance's ``sign(v)`` feature are both constant, so at any lag a car of zero gain
pushed by a rolling resistance of -3 m/s^2 fits the data exactly (the nominal car's first
second from rest: residual 0 at 1.96 s), and the profile over ``p`` admits every lag. A member
has a physical rolling resistance and a gain near the car's, and at a long lag it misses the
data by orders of magnitude more than the noise. It is an
asymptotic test, not the finite-time bound of the ellipsoid: the planner intersects the two
(``AdaptiveCarSet(lag_profile=True)``, ``greybox.physical_theta``).
"""

from __future__ import annotations

import math

import torch

from torchrl_park.models.bicycle import speed_from_observation
from torchrl_park.models.greybox import (
    MAX_LAG_WEIGHT,
    GreyBoxConfig,
    lag_from_weight,
    lag_weight,
    substep_retention,
)

__all__ = ["MIN_PROFILE_ROWS", "LagProfile", "lag_grid"]

MIN_PROFILE_ROWS = 5
"""Valid speed rows a row needs before its profile bounds anything (fewer: every lag)."""


def lag_grid(config: GreyBoxConfig | None = None, size: int = 24) -> torch.Tensor:
    """``[size + 1]`` lags (s): 0, then ``size`` geometric steps from ``dt / 10`` to the lag of
    ``MAX_LAG_WEIGHT`` (the longest lag the grey box represents); ``config`` default
    ``GreyBoxConfig()``."""
    config = GreyBoxConfig() if config is None else config
    if isinstance(size, bool) or not isinstance(size, int) or size < 2:
        raise ValueError(f"size must be an int >= 2, got {size!r}")
    top = float(lag_from_weight(torch.tensor(MAX_LAG_WEIGHT, dtype=torch.float64), config))
    low = config.dt / 10
    return torch.cat([torch.zeros(1, dtype=torch.float64),
                      torch.logspace(math.log10(low), math.log10(top), size, dtype=torch.float64)])


class LagProfile:
    """B env rows' speed-channel fits at every lag of a grid (tensors ``[B, ...]``).

    ``observe(observation, action, next_observation, valid)`` once per transition (``valid [B]``:
    the speed row is usable, as ``transition_features``' speed validity); ``reset(rows)`` at a new
    episode (actuators at rest); ``member_weight_bounds(params, noise, delta)`` -> the filter
    weights ``(w_lo, w_hi)`` ``[B, M]`` (``greybox.lag_weight``) of the lags at which each of M
    cars reproduces its row's speed data.
    """

    def __init__(self, batch_size: int, config: GreyBoxConfig | None = None, lags: torch.Tensor | None = None):
        config = GreyBoxConfig() if config is None else config
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        lags = lag_grid(config) if lags is None else torch.as_tensor(lags, dtype=torch.float64)
        if lags.dim() != 1 or len(lags) < 2 or not bool((lags[1:] > lags[:-1]).all()) or float(lags[0]) < 0:
            raise ValueError(f"lags must be a 1-D increasing grid of >= 2 lags >= 0 (s), got {lags.tolist()}")
        self.config, self.batch_size, self.lags = config, batch_size, lags
        self.weights = lag_weight(lags, config).clamp(max=MAX_LAG_WEIGHT)  # [G]: the share of the old state
        self.retention = substep_retention(lags, config) ** config.substeps  # [G]: kept over one decision
        g = len(lags)
        self.actuator = torch.zeros(batch_size, g, dtype=torch.float64)
        self.gram = torch.zeros(batch_size, g, 3, 3, dtype=torch.float64)
        self.moment = torch.zeros(batch_size, g, 3, dtype=torch.float64)
        self.square = torch.zeros(batch_size, dtype=torch.float64)
        self.count = torch.zeros(batch_size, dtype=torch.float64)

    _STATE = ("actuator", "gram", "moment", "square", "count")

    def reset(self, rows: torch.Tensor | None = None) -> None:
        """Restart ``rows`` (bool ``[B]``, all when None): no data, actuators at rest."""
        rows = torch.ones(self.batch_size, dtype=torch.bool) if rows is None else torch.as_tensor(rows).bool()
        if rows.shape != (self.batch_size,):
            raise ValueError(f"rows must be a bool tensor [{self.batch_size}], got {tuple(rows.shape)}")
        for name in self._STATE:
            value = getattr(self, name)
            mask = rows.view(-1, *([1] * (value.dim() - 1)))
            setattr(self, name, torch.where(mask, torch.zeros_like(value), value))

    def keep_rows(self, index: torch.Tensor) -> None:
        """Keep only the env rows ``index``."""
        index = torch.as_tensor(index, dtype=torch.long)
        for name in self._STATE:
            setattr(self, name, getattr(self, name)[index])
        self.batch_size = len(index)

    def observe(self, observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor,
                valid: torch.Tensor) -> None:
        """Add one transition per row (``observation``/``next_observation [B, 6]``, ``action
        [B, 2]``, ``valid [B]``), then advance every grid lag's actuator state."""
        obs, nxt = observation.to(torch.float64), next_observation.to(torch.float64)
        c = action.to(torch.float64)[:, 0].clamp(-1.0, 1.0)[:, None]  # [B, 1]
        n, dt = self.config.substeps, self.config.dt
        v0, v1 = speed_from_observation(obs), speed_from_observation(nxt)
        v_drag = v0 + (n - 1) / (2 * n) * (v1 - v0)  # as transition_features' speed row
        applied = (1 - self.weights) * c + self.weights * self.actuator  # [B, G]
        phi = torch.stack([applied, (-v_drag)[:, None].expand_as(applied),
                           (-torch.sign(v0))[:, None].expand_as(applied)], -1)  # [B, G, 3]
        y = (v1 - v0) / dt
        ok = torch.as_tensor(valid).reshape(self.batch_size).bool() & torch.isfinite(y) & torch.isfinite(phi).all(-1).all(-1)
        keep = ok.to(torch.float64)
        phi = torch.where(ok[:, None, None], phi, torch.zeros_like(phi))
        y = torch.where(ok, y, torch.zeros_like(y))
        self.gram = self.gram + phi[..., :, None] * phi[..., None, :]
        self.moment = self.moment + phi * y[:, None, None]
        self.square = self.square + y ** 2
        self.count = self.count + keep
        self.actuator = c + (self.actuator - c) * self.retention

    def member_residuals(self, params: torch.Tensor) -> torch.Tensor:
        """``[B, M, G]``: the speed data's residual sum of M cars per row, ``params [B, M, 3]``
        (acceleration gain, drag, rolling resistance), each run at every grid lag."""
        p = params.to(torch.float64)
        quadratic = torch.einsum("bmi,bgij,bmj->bmg", p, self.gram, p)
        return (self.square[:, None, None] - 2 * torch.einsum("bmi,bgi->bmg", p, self.moment) + quadratic).clamp(min=0.0)

    def best_residual(self) -> torch.Tensor:
        """``[B]``: the least residual sum over every grid lag and every (gain, drag, rolling)."""
        eye = torch.eye(3, dtype=torch.float64)
        ridge = 1e-9 * self.gram.diagonal(dim1=-2, dim2=-1).sum(-1).clamp(min=1.0)[..., None, None] * eye
        solution = torch.linalg.solve(self.gram + ridge, self.moment[..., None])[..., 0]
        return (self.square[:, None] - (solution * self.moment).sum(-1)).clamp(min=0.0).amin(-1)

    def member_weight_bounds(self, params: torch.Tensor, noise: torch.Tensor | float, delta: float
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(w_lo, w_hi)`` ``[B, M]``: for each car ``params [B, M, 3]`` (gain, drag, rolling
        resistance), the filter weights (``greybox.lag_weight``) of the grid lags at which that
        car reproduces its row's speed data about as well as at its best lag (see the module
        docstring), widened to the neighbouring grid lags; every weight where the row has fewer
        than ``MIN_PROFILE_ROWS`` rows. ``noise``: the speed channel's noise scale (m/s^2), a
        float or ``[B]``."""
        if not 0.0 < delta < 1.0:
            raise ValueError(f"delta must be in (0, 1), got {delta!r}")
        if params.dim() != 3 or params.shape[0] != self.batch_size or params.shape[-1] != 3:
            raise ValueError(f"params must be [{self.batch_size}, M, 3] (gain, drag, rolling), got {tuple(params.shape)}")
        rss = self.member_residuals(params)  # [B, M, G]
        dof = (self.count - 4).clamp(min=1.0)
        noise = torch.as_tensor(noise, dtype=torch.float64).expand(self.batch_size)
        variance = torch.maximum(noise ** 2, self.best_residual() / dof).clamp(min=1e-12)
        quantile = float(torch.special.ndtri(torch.tensor(1 - delta / 2, dtype=torch.float64))) ** 2  # chi2_1
        admitted = (rss - rss.amin(-1, keepdim=True)) <= quantile * variance[:, None, None]
        admitted = admitted | (self.count < MIN_PROFILE_ROWS)[:, None, None]
        g = len(self.lags)
        index = torch.arange(g)
        first = torch.where(admitted, index, g).amin(-1)
        last = torch.where(admitted, index, -1).amax(-1)
        return self.weights[(first - 1).clamp(min=0)], self.weights[(last + 1).clamp(max=g - 1)]

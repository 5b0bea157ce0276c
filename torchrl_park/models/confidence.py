"""Regularised least squares with a self-normalised confidence ellipsoid, batched in torch.

Model ``y = phi^T theta + noise`` with sigma-sub-Gaussian noise and ``||theta - theta_0|| <= S``
(``theta_0`` the prior mean, zero by default). With ``G = lambda I + sum phi phi^T`` and
``theta_hat = theta_0 + G^-1 sum phi (y - phi^T theta_0)``, Abbasi-Yadkori et al. (2011, Thm 2)
give, with probability at least ``1 - delta`` simultaneously for all times,

    ||theta - theta_hat||_G <= beta(delta)
        = sigma * sqrt(2 log(det(G)^1/2 det(lambda I)^-1/2 / delta)) + sqrt(lambda) * S,

the set Leurent et al. (2020) plan against. ``ConfidenceEllipsoid`` holds B independent
estimators (one per env-batch row) and updates them recursively (Woodbury on ``G^-1``, the
log-determinant through the matrix determinant lemma: O(p^2 m + m^3) for m new rows), so the
online cost per transition does not grow with the data. The module-level functions mirror
highway-env's NumPy references (``highway_env.utils.confidence_ellipsoid``,
``confidence_polytope``, ``is_consistent_dataset``) with the same arguments and conventions, on
batched tensors, so the two can be compared.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "ConfidenceEllipsoid",
    "confidence_ellipsoid",
    "confidence_polytope",
    "is_consistent_dataset",
    "hypercube_signs",
]


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _check_delta(delta) -> float:
    if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not 0.0 < delta < 1.0:
        raise ValueError(f"delta must be a number in (0, 1), got {delta!r}")
    return float(delta)


def hypercube_signs(dim: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """The ``2^dim`` sign vectors of {-1, 1}^dim, ``[2^dim, dim]`` (itertools.product order)."""
    if not isinstance(dim, int) or not 1 <= dim <= 16:
        raise ValueError(f"dim must be an int in [1, 16] (2^dim vertices), got {dim!r}")
    bits = torch.arange(2 ** dim, device=device)[:, None] >> torch.arange(dim - 1, -1, -1, device=device)
    return (2 * (bits & 1) - 1).to(dtype)


class ConfidenceEllipsoid:
    """B independent ridge estimators with their confidence ellipsoids (tensors ``[B, ...]``).

    Not an ``nn.Module``: it is estimator state, updated in place and restarted per row.
    ``sigma`` is the sub-Gaussian scale of each scalar target (scale rows by 1/noise first when
    channels differ), ``bound`` the a-priori bound S on ``||theta - prior_mean||_2``.
    """

    def __init__(self, dim: int, batch_size: int = 1, lam: float = 1.0, sigma: float = 1.0,
                 bound: float = 1.0, prior_mean: torch.Tensor | None = None,
                 dtype: torch.dtype = torch.float64, device=None):
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be an int >= 1, got {dim!r}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        self.dim, self.batch_size = dim, batch_size
        self.lam = _check_positive("lam", lam)
        self.sigma = _check_positive("sigma", sigma)
        if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not math.isfinite(bound) \
                or bound < 0:
            raise ValueError(f"bound must be a finite number >= 0, got {bound!r}")
        self.bound = float(bound)
        self.radius_scale = 1.0
        """Factor on ``beta`` (1: the theorem's radius): a float, or one per row ``[B]``
        (``AdaptiveCarSet(radius_scale=..., noisy_radius_scale=...)``)."""
        eye = torch.eye(dim, dtype=dtype, device=device)
        self.gram = (self.lam * eye).expand(batch_size, dim, dim).clone()
        self.gram_inv = (eye / self.lam).expand(batch_size, dim, dim).clone()
        self.moment = torch.zeros(batch_size, dim, dtype=dtype, device=device)
        """``sum phi (y - phi^T prior_mean)``."""
        self.logdet = torch.full((batch_size,), dim * math.log(self.lam), dtype=dtype, device=device)
        self.count = torch.zeros(batch_size, dtype=torch.long, device=device)
        if prior_mean is None:
            prior_mean = torch.zeros(dim, dtype=dtype, device=device)
        prior_mean = torch.as_tensor(prior_mean, dtype=dtype, device=device)
        if prior_mean.shape not in ((dim,), (batch_size, dim)):
            raise ValueError(f"prior_mean must have shape [{dim}] or [{batch_size}, {dim}], got "
                             f"{tuple(prior_mean.shape)}")
        self.prior_mean = prior_mean.expand(batch_size, dim).clone()

    # --- construction ------------------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        return self.gram.dtype

    @property
    def device(self) -> torch.device:
        return self.gram.device

    def clone(self) -> ConfidenceEllipsoid:
        out = object.__new__(ConfidenceEllipsoid)
        out.__dict__.update({k: (v.clone() if torch.is_tensor(v) else v) for k, v in self.__dict__.items()})
        return out

    def expand(self, batch_size: int) -> ConfidenceEllipsoid:
        """B copies of a single-row estimator (e.g. the offline prior, one per env row)."""
        if self.batch_size != 1:
            raise ValueError(f"expand needs a batch_size-1 estimator, this one has {self.batch_size}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        out = self.clone()
        for name in ("gram", "gram_inv", "moment", "logdet", "count", "prior_mean"):
            value = getattr(self, name)
            setattr(out, name, value.expand(batch_size, *value.shape[1:]).clone())
        out.batch_size = batch_size
        return out

    def reset_rows(self, rows: torch.Tensor, prior: ConfidenceEllipsoid) -> None:
        """Restart the estimators of ``rows`` (bool ``[B]``) from ``prior`` (batch 1 or B)."""
        rows = torch.as_tensor(rows, device=self.device)
        if rows.dtype != torch.bool or rows.shape != (self.batch_size,):
            raise ValueError(f"rows must be a bool tensor of shape [{self.batch_size}], got "
                             f"{rows.dtype} {tuple(rows.shape)}")
        if not isinstance(prior, ConfidenceEllipsoid) or prior.dim != self.dim \
                or prior.batch_size not in (1, self.batch_size):
            raise TypeError("prior must be a ConfidenceEllipsoid of the same dim with batch 1 or B")
        for name in ("gram", "gram_inv", "moment", "logdet", "count", "prior_mean"):
            mine, theirs = getattr(self, name), getattr(prior, name).to(self.device)
            mask = rows.view(-1, *([1] * (mine.dim() - 1)))
            setattr(self, name, torch.where(mask, theirs.expand_as(mine), mine))

    # --- data -----------------------------------------------------------------------------
    def _rows(self, features: torch.Tensor, targets: torch.Tensor, mask):
        if not torch.is_tensor(features) or not torch.is_tensor(targets):
            raise TypeError("features and targets must be tensors")
        if features.dim() == 2:
            features, targets = features[:, None], targets[:, None]
            mask = None if mask is None else torch.as_tensor(mask)[:, None]
        if features.dim() != 3 or features.shape[0] != self.batch_size or features.shape[-1] != self.dim:
            raise ValueError(f"features must be [B={self.batch_size}, m, p={self.dim}] or [B, p], got "
                             f"{tuple(features.shape)}")
        if targets.shape != features.shape[:2]:
            raise ValueError(f"targets must be {tuple(features.shape[:2])}, got {tuple(targets.shape)}")
        features = features.to(self.dtype)
        targets = targets.to(self.dtype)
        if mask is not None:
            mask = torch.as_tensor(mask, device=features.device)
            if mask.shape != targets.shape:
                raise ValueError(f"mask must be {tuple(targets.shape)}, got {tuple(mask.shape)}")
            # A zero row adds nothing to G or to the moment: masking by zeroing is exact.
            keep = mask.to(self.dtype)
            features, targets = features * keep[..., None], targets * keep
        finite = torch.isfinite(features).all(-1) & torch.isfinite(targets)
        features = torch.where(finite[..., None], features, torch.zeros_like(features))
        targets = torch.where(finite, targets, torch.zeros_like(targets))
        residual = targets - (features * self.prior_mean[:, None, :]).sum(-1)
        used = (features != 0).any(-1)
        return features, residual, used

    def update(self, features: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Add m rows per estimator: ``features [B, m, p]`` (or ``[B, p]``), ``targets [B, m]``.

        Woodbury on ``G^-1`` and the determinant lemma on ``log det G``: O(p^2 m + m^3) per
        estimator, so a transition (m = a few channels) costs the same however much data came
        before. Masked or non-finite rows are skipped exactly.
        """
        phi, residual, used = self._rows(features, targets, mask)
        m = phi.shape[1]
        ginv_phi = self.gram_inv @ phi.transpose(-1, -2)  # [B, p, m]
        inner = torch.eye(m, dtype=self.dtype, device=self.device) + phi @ ginv_phi  # [B, m, m]
        chol = torch.linalg.cholesky(inner)
        solved = torch.cholesky_solve(ginv_phi.transpose(-1, -2), chol)  # [B, m, p]
        self.gram_inv = self.gram_inv - ginv_phi @ solved
        self.gram_inv = 0.5 * (self.gram_inv + self.gram_inv.transpose(-1, -2))
        self.gram = self.gram + phi.transpose(-1, -2) @ phi
        self.logdet = self.logdet + 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        self.moment = self.moment + (phi * residual[..., None]).sum(1)
        self.count = self.count + used.sum(-1)

    def fit(self, features: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Add a whole batch ``[B, N, p]`` at once (Cholesky solve; the reference for ``update``)."""
        phi, residual, used = self._rows(features, targets, mask)
        self.gram = self.gram + phi.transpose(-1, -2) @ phi
        self.moment = self.moment + (phi * residual[..., None]).sum(1)
        self.count = self.count + used.sum(-1)
        self.refresh()

    def refresh(self) -> None:
        """Recompute ``G^-1`` and ``log det G`` from ``G`` (removes recursive round-off)."""
        chol = torch.linalg.cholesky(self.gram)
        eye = torch.eye(self.dim, dtype=self.dtype, device=self.device).expand_as(self.gram)
        self.gram_inv = torch.cholesky_solve(eye, chol)
        self.logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)

    # --- the set ------------------------------------------------------------------------------
    @property
    def theta(self) -> torch.Tensor:
        """The regularised least-squares estimate ``[B, p]``."""
        return self.prior_mean + (self.gram_inv @ self.moment[..., None])[..., 0]

    def radius(self, delta: float, scale=None) -> torch.Tensor:
        """``beta(delta) [B]``: the ellipsoid radius in the ``||.||_G`` norm, times ``scale``
        (a float or ``[B]``; None: ``radius_scale``)."""
        delta = _check_delta(delta)
        log_ratio = 0.5 * (self.logdet - self.dim * math.log(self.lam))
        beta = self.sigma * torch.sqrt(2.0 * (log_ratio - math.log(delta))) + math.sqrt(self.lam) * self.bound
        scale = self.radius_scale if scale is None else scale
        return beta * (scale.to(beta) if torch.is_tensor(scale) else scale)

    def contains(self, theta: torch.Tensor, delta: float) -> torch.Tensor:
        """Whether ``theta [B, p]`` or ``[B, K, p]`` lies in the set (bool ``[B]`` or ``[B, K]``)."""
        theta = torch.as_tensor(theta, dtype=self.dtype, device=self.device)
        squeeze = theta.dim() == 2
        if squeeze:
            theta = theta[:, None]
        if theta.dim() != 3 or theta.shape[0] != self.batch_size or theta.shape[-1] != self.dim:
            raise ValueError(f"theta must be [B, p] or [B, K, p] with B={self.batch_size}, "
                             f"p={self.dim}, got {tuple(theta.shape)}")
        diff = theta - self.theta[:, None]
        dist2 = torch.einsum("bkp,bpq,bkq->bk", diff, self.gram, diff)
        # A relative 1e-9 slack keeps boundary points (vertices, samples) inside despite rounding.
        inside = dist2 <= self.radius(delta)[:, None] ** 2 * (1.0 + 1e-9)
        return inside[:, 0] if squeeze else inside

    def box(self, delta: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-parameter intervals ``theta_i +- beta sqrt((G^-1)_ii)``: the ellipsoid's bounding box."""
        half = self.radius(delta)[:, None] * torch.sqrt(torch.diagonal(self.gram_inv, dim1=-2, dim2=-1))
        theta = self.theta
        return theta - half, theta + half

    def prediction_width(self, features: torch.Tensor, delta: float, scale=None) -> torch.Tensor:
        """Half-width ``beta ||phi||_{G^-1}`` of ``phi^T theta`` over the set, ``features [B, ..., p]``
        (``scale`` on ``beta`` as in :meth:`radius`)."""
        if features.shape[0] != self.batch_size or features.shape[-1] != self.dim:
            raise ValueError(f"features must be [B={self.batch_size}, ..., p={self.dim}], got "
                             f"{tuple(features.shape)}")
        phi = features.to(self.dtype)
        flat = phi.reshape(self.batch_size, -1, self.dim)
        quad = torch.einsum("bnp,bpq,bnq->bn", flat, self.gram_inv, flat).clamp(min=0.0)
        return (self.radius(delta, scale)[:, None] * torch.sqrt(quad)).reshape(phi.shape[:-1])

    def axes(self, delta: float) -> torch.Tensor:
        """Semi-axes of the ellipsoid as rows ``[B, p, p]``: ``beta / sqrt(eig_i) * u_i``."""
        eigvals, eigvecs = torch.linalg.eigh(self.gram)
        scale = self.radius(delta)[:, None] / torch.sqrt(eigvals)
        return (eigvecs * scale[:, None, :]).transpose(-1, -2)

    def vertices(self, delta: float, include_centre: bool = True) -> torch.Tensor:
        """The 2p axis ends of the ellipsoid (plus the estimate first), ``[B, 2p(+1), p]``.

        A small model set that spans every principal direction of the uncertainty; each point is
        on the boundary (the worst cases of a linear functional along each axis).
        """
        axes = self.axes(delta)
        theta = self.theta[:, None]
        points = torch.cat([theta + axes, theta - axes], dim=1)
        return torch.cat([theta, points], dim=1) if include_centre else points

    def polytope(self, delta: float, radius: torch.Tensor | None = None) -> torch.Tensor:
        """The 2^p corners of the box circumscribing the ellipsoid in its principal frame,
        ``[B, 2^p, p]`` (highway-env's polytope; contains the whole ellipsoid)."""
        eigvals, eigvecs = torch.linalg.eigh(self.gram)
        r = self.radius(delta) if radius is None else torch.as_tensor(radius, dtype=self.dtype,
                                                                      device=self.device).expand(self.batch_size)
        signs = hypercube_signs(self.dim, self.dtype, self.device)  # [V, p]
        offsets = torch.einsum("bpq,vq->bvp", eigvecs * (r[:, None] / torch.sqrt(eigvals))[:, None, :], signs)
        return self.theta[:, None] + offsets

    def samples(self, delta: float, num: int, generator: torch.Generator | None = None,
                surface: bool = True) -> torch.Tensor:
        """``num`` random points of the set per estimator ``[B, num, p]`` (on its surface, or
        uniform inside when ``surface=False``)."""
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise ValueError(f"num must be an int >= 1, got {num!r}")
        z = torch.randn(self.batch_size, num, self.dim, generator=generator, dtype=self.dtype)
        z = z.to(self.device)
        z = z / z.norm(dim=-1, keepdim=True)
        if not surface:
            u = torch.rand(self.batch_size, num, 1, generator=generator, dtype=self.dtype).to(self.device)
            z = z * u ** (1.0 / self.dim)
        chol = torch.linalg.cholesky(self.gram_inv)  # G^-1 = L L^T: theta + beta L z has ||.||_G = beta
        return self.theta[:, None] + self.radius(delta)[:, None, None] * torch.einsum("bpq,bnq->bnp", chol, z)


# --------------------------------------------------------------------------------------------
# highway-env's conventions (utils.confidence_ellipsoid & co.), batched over leading dims
# --------------------------------------------------------------------------------------------
def confidence_ellipsoid(features: torch.Tensor, outputs: torch.Tensor, lambda_: float = 1e-5,
                         delta: float = 0.1, sigma: float = 0.1, param_bound: float = 1.0
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(theta [..., d], G [..., d, d], beta [...])`` in highway-env's parameterisation.

    highway-env weights the data by ``1/sigma`` (``G = Phi^T Phi / sigma + lambda I``) and bounds
    the parameter's max-norm by ``param_bound`` (so ``S = sqrt(d) * param_bound``); this is
    ``ConfidenceEllipsoid`` on the rows ``phi / sqrt(sigma)``, ``y / sqrt(sigma)`` with unit noise.
    ``features [..., N, d]``, ``outputs [..., N]``.
    """
    if not torch.is_tensor(features) or not torch.is_tensor(outputs):
        raise TypeError("features and outputs must be tensors")
    if features.dim() < 2 or outputs.shape != features.shape[:-1]:
        raise ValueError(f"features must be [..., N, d] and outputs [..., N], got {tuple(features.shape)} "
                         f"and {tuple(outputs.shape)}")
    sigma = _check_positive("sigma", sigma)
    lead, d = features.shape[:-2], features.shape[-1]
    b = math.prod(lead) if lead else 1
    est = ConfidenceEllipsoid(d, b, lam=lambda_, sigma=1.0, bound=math.sqrt(d) * float(param_bound),
                              dtype=torch.float64, device=features.device)
    scale = 1.0 / math.sqrt(sigma)
    est.fit(features.reshape(b, *features.shape[-2:]).to(torch.float64) * scale,
            outputs.reshape(b, -1).to(torch.float64) * scale)
    return (est.theta.reshape(*lead, d), est.gram.reshape(*lead, d, d), est.radius(delta).reshape(lead))


def confidence_polytope(features: torch.Tensor, outputs: torch.Tensor, parameter_box: torch.Tensor,
                        radius: torch.Tensor | None = None):
    """``(theta, d_theta [..., 2^d, d], G, beta)``: highway-env's polytope, clipped to the box.

    ``parameter_box [2, d]`` is the a-priori ``[theta_min, theta_max]``. The corners are
    ``U diag(r / sqrt(eig)) h`` for ``h`` in {-1, 1}^d with ``G = U diag(eig) U^T`` and
    ``r = beta`` (the ellipsoid's bounding box). highway-env 1.12 uses ``r = sqrt(beta)`` and
    ``inv(U)`` in place of ``U``; pass ``radius=beta.sqrt()`` to reproduce its scale (its corners
    agree with these whenever ``U`` is symmetric, e.g. a diagonal Gramian).
    """
    box = torch.as_tensor(parameter_box, dtype=torch.float64, device=features.device)
    if box.dim() != 2 or box.shape[0] != 2 or box.shape[1] != features.shape[-1]:
        raise ValueError(f"parameter_box must be [2, d={features.shape[-1]}], got {tuple(box.shape)}")
    theta, gram, beta = confidence_ellipsoid(features, outputs, param_bound=float(box.abs().max()))
    eigvals, eigvecs = torch.linalg.eigh(gram)
    r = beta if radius is None else torch.as_tensor(radius, dtype=torch.float64, device=gram.device).expand_as(beta)
    signs = hypercube_signs(gram.shape[-1], torch.float64, gram.device)
    d_theta = torch.einsum("...pq,vq->...vp", eigvecs * (r[..., None] / torch.sqrt(eigvals))[..., None, :], signs)
    theta = torch.maximum(torch.minimum(theta, box[1]), box[0])
    d_theta = torch.maximum(torch.minimum(d_theta, (box[1] - theta)[..., None, :]), (box[0] - theta)[..., None, :])
    return theta, d_theta, gram, beta


def is_consistent_dataset(features: torch.Tensor, outputs: torch.Tensor, parameter_box: torch.Tensor,
                          sigma: float = 0.1) -> torch.Tensor:
    """Whether the last row is consistent with the set fitted on the others (bool ``[...]``).

    highway-env's test: ``|y - theta^T phi| < sqrt(||phi||^2 / eig_min(G)) beta + sigma`` with
    ``theta, G, beta`` from ``confidence_polytope`` on the first N-1 rows (N = 1 is consistent).
    """
    if features.shape[-2] < 2:
        return torch.ones(features.shape[:-2], dtype=torch.bool, device=features.device)
    theta, _, gram, beta = confidence_polytope(features[..., :-1, :], outputs[..., :-1], parameter_box)
    phi = features[..., -1, :].to(torch.float64)
    error = (outputs[..., -1].to(torch.float64) - (theta * phi).sum(-1)).abs()
    bound = torch.sqrt((phi * phi).sum(-1) / torch.linalg.eigvalsh(gram)[..., 0]) * beta + sigma
    return error < bound

"""The batched confidence ellipsoid: recursion = batch solve, highway-env parity, coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from highway_env import utils as hw

from torchrl_park.models.confidence import (
    ConfidenceEllipsoid,
    confidence_ellipsoid,
    confidence_polytope,
    hypercube_signs,
    is_consistent_dataset,
)


def _data(b, n, p, seed=0, noise=0.1):
    g = torch.Generator().manual_seed(seed)
    phi = torch.randn(b, n, p, generator=g, dtype=torch.float64)
    theta = torch.rand(b, p, generator=g, dtype=torch.float64) * 2 - 1
    y = (phi * theta[:, None]).sum(-1) + noise * torch.randn(b, n, generator=g, dtype=torch.float64)
    return phi, y, theta


def test_recursive_update_equals_batch_solve():
    phi, y, _ = _data(4, 60, 5)
    prior = torch.tensor([0.3, -0.2, 0.0, 1.0, 0.5], dtype=torch.float64)
    batch = ConfidenceEllipsoid(5, 4, lam=0.5, sigma=0.1, bound=2.0, prior_mean=prior)
    batch.fit(phi, y)
    rec = ConfidenceEllipsoid(5, 4, lam=0.5, sigma=0.1, bound=2.0, prior_mean=prior)
    for t in range(0, 60, 3):  # rank-3 updates (three channels per transition)
        rec.update(phi[:, t:t + 3], y[:, t:t + 3])
    # Closed form of the regularised solve (shifted by the prior mean).
    gram = 0.5 * torch.eye(5, dtype=torch.float64) + phi.transpose(-1, -2) @ phi
    theta = prior + torch.linalg.solve(gram, (phi * (y - phi @ prior)[..., None]).sum(1))
    assert torch.allclose(batch.theta, theta, atol=1e-10)
    assert torch.allclose(rec.theta, theta, atol=1e-9)
    assert torch.allclose(rec.gram_inv, torch.linalg.inv(gram), atol=1e-9)
    assert torch.allclose(rec.logdet, torch.logdet(gram), atol=1e-9)
    assert torch.allclose(rec.radius(0.05), batch.radius(0.05), atol=1e-9)
    assert (rec.count == 60).all()


def test_mask_and_nonfinite_rows_are_skipped():
    phi, y, _ = _data(2, 10, 3)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[0, 3] = False
    y_bad = y.clone()
    y_bad[1, 5] = float("nan")
    a = ConfidenceEllipsoid(3, 2)
    a.update(phi, y_bad, mask)
    keep = mask.clone()
    keep[1, 5] = False
    b = ConfidenceEllipsoid(3, 2)
    b.fit(phi * keep[..., None], y * keep)
    assert torch.allclose(a.theta, b.theta, atol=1e-10)
    assert a.count.tolist() == [9, 9]


def test_matches_highway_env_confidence_ellipsoid():
    phi, y, _ = _data(3, 40, 4, seed=1)
    theta, gram, beta = confidence_ellipsoid(phi, y, lambda_=1e-3, delta=0.05, sigma=0.2, param_bound=2.0)
    for i in range(3):
        data = {"features": phi[i].numpy(), "outputs": y[i].numpy()}
        t_ref, g_ref, b_ref = hw.confidence_ellipsoid(data, lambda_=1e-3, delta=0.05, sigma=0.2, param_bound=2.0)
        np.testing.assert_allclose(theta[i].numpy(), t_ref, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(gram[i].numpy(), g_ref, rtol=1e-10)
        np.testing.assert_allclose(float(beta[i]), b_ref, rtol=1e-9)


def test_matches_highway_env_polytope_on_diagonal_gramian():
    # Orthogonal features give a diagonal Gramian: highway-env's eigenvectors are the identity
    # there, so its corners (with its sqrt(beta) radius) must equal ours exactly.
    g = torch.Generator().manual_seed(2)
    n, p = 30, 3
    basis = torch.eye(p, dtype=torch.float64)
    phi = basis[torch.arange(n) % p] * (1 + torch.rand(n, 1, generator=g, dtype=torch.float64))
    y = phi @ torch.tensor([0.2, -0.4, 0.1], dtype=torch.float64) + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    box = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    t_ref, d_ref, g_ref, b_ref = hw.confidence_polytope({"features": phi.numpy(), "outputs": y.numpy()}, box)
    theta, d_theta, gram, beta = confidence_polytope(phi, y, torch.tensor(box), radius=None)
    _, d_hw, _, _ = confidence_polytope(phi, y, torch.tensor(box), radius=beta.sqrt())
    np.testing.assert_allclose(theta.numpy(), t_ref, rtol=1e-7)
    np.testing.assert_allclose(float(beta), b_ref, rtol=1e-9)
    # Same set of corners (order-free comparison).
    ours = sorted(map(tuple, np.round(d_hw.numpy(), 9)))
    ref = sorted(map(tuple, np.round(d_ref, 9)))
    np.testing.assert_allclose(np.array(ours), np.array(ref), atol=1e-8)
    # With radius beta (the correct bounding box) every corner is farther out.
    assert (d_theta.abs() >= d_hw.abs() - 1e-12).all()


def test_matches_highway_env_is_consistent_dataset():
    g = torch.Generator().manual_seed(3)
    p, n = 3, 12
    box = np.array([[-2.0] * p, [2.0] * p])
    results, refs = [], []
    for trial in range(12):
        phi = torch.randn(n, p, generator=g, dtype=torch.float64)
        theta = torch.tensor([0.5, -0.3, 0.8], dtype=torch.float64)
        y = phi @ theta + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
        if trial % 2:
            y[-1] += 5.0 * (1 + trial)  # an outlier: inconsistent
        data = {"features": [row for row in phi.numpy()], "outputs": list(y.numpy())}
        refs.append(bool(hw.is_consistent_dataset(data, parameter_box=box)))
        results.append(bool(is_consistent_dataset(phi, y, torch.tensor(box))))
    assert results == refs
    assert any(refs) and not all(refs)


def test_batched_shapes_and_sets():
    phi, y, theta_true = _data(5, 200, 3, seed=4, noise=0.1)
    est = ConfidenceEllipsoid(3, 5, lam=1.0, sigma=0.1, bound=2.0)
    est.fit(phi, y)
    lo, hi = est.box(0.05)
    verts = est.vertices(0.05)
    poly = est.polytope(0.05)
    samp = est.samples(0.05, 7, torch.Generator().manual_seed(0))
    assert verts.shape == (5, 7, 3) and poly.shape == (5, 8, 3) and samp.shape == (5, 7, 3)
    beta = est.radius(0.05)
    # Axis ends and surface samples lie on the boundary; the box bounds them all.
    for pts in (verts[:, 1:], samp):
        d = pts - est.theta[:, None]
        dist = torch.einsum("bkp,bpq,bkq->bk", d, est.gram, d).sqrt()
        assert torch.allclose(dist, beta[:, None].expand_as(dist), rtol=1e-8)
        assert ((pts >= lo[:, None] - 1e-9) & (pts <= hi[:, None] + 1e-9)).all()
    # The box is tight: each face is touched by the ellipsoid (support function = half-width).
    half = 0.5 * (hi - lo)
    support = beta[:, None] * torch.sqrt(torch.diagonal(est.gram_inv, dim1=-2, dim2=-1))
    assert torch.allclose(half, support)
    assert est.contains(theta_true, 0.05).all()
    assert est.contains(verts, 0.05).all()
    assert not est.contains(est.theta + 3 * (hi - lo), 0.05).any()


def test_hypercube_signs_order():
    signs = hypercube_signs(2)
    assert signs.tolist() == [[-1, -1], [-1, 1], [1, -1], [1, 1]]


def test_coverage_at_stated_level():
    # 1000 independent problems with known theta: the set must hold the truth at >= 1 - delta.
    b, p, n, noise, delta = 1000, 4, 50, 0.3, 0.05
    g = torch.Generator().manual_seed(5)
    theta = (torch.rand(b, p, generator=g, dtype=torch.float64) * 2 - 1) * 0.9
    phi = torch.randn(b, n, p, generator=g, dtype=torch.float64)
    y = (phi * theta[:, None]).sum(-1) + noise * torch.randn(b, n, generator=g, dtype=torch.float64)
    est = ConfidenceEllipsoid(p, b, lam=1.0, sigma=noise, bound=math.sqrt(p) * 0.9)
    est.fit(phi, y)
    covered = est.contains(theta, delta).double().mean().item()
    assert covered >= 1 - delta
    # The check can fail: a radius ten times too small misses the truth most of the time.
    d = theta - est.theta
    dist = torch.einsum("bp,bpq,bq->b", d, est.gram, d).sqrt()
    assert (dist <= est.radius(delta) / 10).double().mean().item() < 0.5


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="dim"):
        ConfidenceEllipsoid(0)
    with pytest.raises(ValueError, match="lam"):
        ConfidenceEllipsoid(2, lam=0.0)
    est = ConfidenceEllipsoid(2, 3)
    with pytest.raises(ValueError, match="delta"):
        est.radius(1.5)
    with pytest.raises(ValueError, match="features"):
        est.update(torch.zeros(2, 1, 2), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="targets"):
        est.update(torch.zeros(3, 1, 2), torch.zeros(3, 2))
    with pytest.raises(TypeError, match="features"):
        est.update(np.zeros((3, 2)), torch.zeros(3))
    with pytest.raises(ValueError, match="rows"):
        est.reset_rows(torch.zeros(2, dtype=torch.bool), est)


def test_reset_rows_and_expand():
    prior = ConfidenceEllipsoid(2, 1, lam=2.0)
    prior.fit(torch.tensor([[[1.0, 0.0], [0.0, 1.0]]]), torch.tensor([[1.0, 2.0]]))
    est = prior.expand(3)
    est.update(torch.ones(3, 1, 2), torch.full((3, 1), 5.0))
    est.reset_rows(torch.tensor([True, False, True]), prior)
    assert torch.allclose(est.theta[0], prior.theta[0]) and torch.allclose(est.theta[2], prior.theta[0])
    assert not torch.allclose(est.theta[1], prior.theta[0])
    assert est.count.tolist() == [2, 3, 2]

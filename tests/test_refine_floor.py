"""The edges' systematic-error floor (RefineConfig.floor_*; flightpose.refine.solver.posterior)."""

from __future__ import annotations

import math

import numpy as np

from flightpose.refine.config import RefineConfig
from flightpose.refine.solver import floor_covariance, posterior

T = np.array([300.0, -200.0, 2000.0])  # mm


def _samples(n: int, rng: np.random.Generator):
    """A Gauss-Newton system of ``n`` samples: J (n, 6), unit weights, residuals ~ 0.5 px."""
    J = rng.normal(size=(n, 6)) * np.array([400.0, 400.0, 400.0, 0.5, 0.5, 0.05])
    w = np.ones(n)
    d = rng.normal(0.0, 0.5, n)
    return J.T @ (J * w[:, None]), w, d


def test_the_floor_is_per_rotation_axis_and_across_and_along_the_line_of_sight():
    c = RefineConfig(floor_deg=0.5, floor_lateral=0.001, floor_range=0.005)
    F = floor_covariance(c, T)
    z = float(np.linalg.norm(T))
    u = T / z
    np.testing.assert_allclose(F[:3, :3], np.eye(3) * math.radians(0.5) ** 2)
    assert np.all(F[:3, 3:] == 0.0)
    np.testing.assert_allclose(u @ F[3:, 3:] @ u, (0.005 * z) ** 2)
    across = np.cross(u, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    np.testing.assert_allclose(across @ F[3:, 3:] @ across, (0.001 * z) ** 2)
    np.testing.assert_allclose(F[3:, 3:] @ u, (0.005 * z) ** 2 * u)  # the line of sight is an axis
    assert floor_covariance(RefineConfig(floor_deg=None, floor_lateral=None, floor_range=None), T) is None


def test_without_a_floor_the_posterior_is_the_edges_and_the_prior_together():
    rng = np.random.default_rng(0)
    H, w, d = _samples(400, rng)
    c = RefineConfig(floor_deg=None, floor_lateral=None, floor_range=None)
    D = np.array([1.3] * 3 + [0.8] * 3)
    factor = np.outer(D, D)
    prior = np.diag([1 / math.radians(4.0) ** 2] * 3 + [1 / 40.0**2] * 3)
    cov, info, _ = posterior(H, w, d, prior, 1.0, c, factor, T)
    s2 = float(np.sum(w * d**2)) / (w.sum() - 6.0)
    edges = H / (s2 * c.correlation)
    np.testing.assert_allclose(cov, factor * np.linalg.inv(edges + prior), rtol=1e-8)
    np.testing.assert_allclose(info, edges / factor, rtol=1e-8)


def test_however_many_samples_the_edges_claim_no_more_than_the_floor():
    """A large sharp target: the edges' information grows with the samples; bounded by the floor's
    inverse, and the posterior covariance (no prior) tends to the floor."""
    rng = np.random.default_rng(1)
    c = RefineConfig(floor_deg=0.5, floor_lateral=0.001, floor_range=0.005)
    F = floor_covariance(c, T)
    one = np.ones((6, 6))
    covs = []
    for n in (100, 10_000, 1_000_000):
        H, w, d = _samples(n, rng)
        cov, info, _ = posterior(H, w, d, None, 1.0, c, one, T)
        # the floor bounds the information: F⁻¹ − info is positive semi-definite
        assert np.linalg.eigvalsh(np.linalg.inv(F) - info).min() > -1e-6 * np.abs(np.linalg.inv(F)).max()
        covs.append(cov)
    np.testing.assert_allclose(np.diag(covs[-1]), np.diag(F), rtol=0.01)
    # and fewer samples: more covariance than the floor alone
    assert np.all(np.diag(covs[0]) > np.diag(F))


def test_the_search_extent_of_a_prediction_leaves_the_floor_out():
    """A filter's prediction whose covariance is the floor alone needs no coarser search than the finest
    level's (the floor is the error the last fit shares with this frame); what it has beyond the floor
    sets the extent."""
    from flightpose.refine.edge_model import EdgeModel
    from flightpose.refine.refiner import Refiner
    from sim_link.target import PLY_SUBDIVISIONS, build_swisscube

    mesh = build_swisscube(PLY_SUBDIVISIONS)
    c = RefineConfig(floor_deg=0.5, floor_lateral=0.001, floor_range=0.005)
    refiner = Refiner(EdgeModel.from_mesh(mesh.vertices, mesh.faces), c)
    K = np.array([[607.6, 0.0, 512.0], [0.0, 607.6, 512.0], [0.0, 0.0, 1.0]])
    t = np.array([0.0, 0.0, 3.0 * mesh.diameter])
    F = floor_covariance(c, t)
    assert refiner.prior_extent_px(K, t, F) == 0.0
    extra = np.diag([math.radians(1.0) ** 2] * 3 + [1.0] * 3)
    plain = Refiner(refiner.model, RefineConfig(floor_deg=None, floor_lateral=None, floor_range=None))
    np.testing.assert_allclose(refiner.prior_extent_px(K, t, F + extra), plain.prior_extent_px(K, t, extra))

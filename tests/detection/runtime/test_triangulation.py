"""Triangulation from many views: exact on clean rays, calibrated 95 % radius on noisy ones, outliers out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from detection.runtime.triangulation import RayObservation, radius_95_m, triangulate

POINT = np.array([12.0, 4.0, 0.4])


def rays(rng, n=12, sigma_angle=0.006, sigma_position=0.05, along_m=0.8):
    """A drone flying east at 3 m height past the point, each view's bearing and centre noisy."""
    out = []
    for i in range(n):
        centre = np.array([i * along_m, 0.0, 3.0])
        seen_from = centre + rng.normal(0.0, sigma_position, 3)
        bearing = POINT - seen_from
        bearing = bearing / np.linalg.norm(bearing) + rng.normal(0.0, sigma_angle, 3)
        out.append(RayObservation(centre, bearing / np.linalg.norm(bearing), sigma_angle, sigma_position))
    return out


def test_clean_rays_meet_at_the_point():
    estimate = triangulate(rays(np.random.default_rng(0), sigma_angle=1e-5, sigma_position=0.0))
    assert np.allclose(estimate.position_world_m, POINT, atol=1e-3)
    assert estimate.views_used == 12 and estimate.views_rejected == 0


def test_stated_95_radius_is_calibrated():
    rng = np.random.default_rng(1)
    inside, errors = [], []
    for _ in range(400):
        estimate = triangulate(rays(rng))
        error = float(np.linalg.norm((estimate.position_world_m - POINT)[:2]))
        errors.append(error)
        inside.append(error <= radius_95_m(estimate.covariance_en_m2))
    assert 0.90 <= np.mean(inside) <= 0.98, np.mean(inside)
    assert np.median(errors) < 0.2


def test_a_wrong_ray_is_rejected():
    observations = rays(np.random.default_rng(2), sigma_angle=1e-4, sigma_position=0.0)
    wrong = observations[5]
    off = np.array([0.0, 0.3, 0.0]) + wrong.bearing_world
    observations[5] = RayObservation(wrong.centre_world_m, off / np.linalg.norm(off), 1e-4)
    estimate = triangulate(observations)
    assert estimate.views_rejected == 1
    assert np.linalg.norm(estimate.position_world_m - POINT) < 0.01


def test_one_ray_needs_depth_and_depth_fixes_it_along_the_ray():
    (one,) = rays(np.random.default_rng(3), n=1, sigma_angle=1e-9, sigma_position=0.0)
    assert triangulate([one]) is None
    assert triangulate([]) is None
    depth = float(np.linalg.norm(POINT - one.centre_world_m))
    with_depth = RayObservation(one.centre_world_m, one.bearing_world, 0.006, 0.0, depth, 0.5)
    estimate = triangulate([with_depth])
    assert np.allclose(estimate.position_world_m, POINT, atol=1e-6)
    along = one.bearing_world @ estimate.covariance_m2 @ one.bearing_world
    assert along == pytest.approx(0.25, rel=1e-6)  # the depth sigma, along the ray


def test_parallel_rays_without_depth_fix_nothing():
    bearing = np.array([1.0, 0.0, 0.0])
    observations = [RayObservation(np.array([0.0, 0.0, z]), bearing, 0.006) for z in (0.0, 1e-9)]
    assert triangulate(observations) is None


def test_shared_error_does_not_shrink_with_views():
    rng = np.random.default_rng(4)
    shared = np.diag([0.5**2, 0.5**2, 0.1])
    few, many = triangulate(rays(rng, n=4), shared), triangulate(rays(rng, n=40, along_m=0.1), shared)
    shared_radius = radius_95_m(shared[:2, :2])
    assert shared_radius < radius_95_m(many.covariance_en_m2) <= radius_95_m(few.covariance_en_m2)


def test_radius_95_of_known_shapes():
    assert radius_95_m(np.eye(2)) == pytest.approx(math.sqrt(-2 * math.log(0.05)), rel=0.01)
    assert radius_95_m(np.diag([4.0, 0.0])) == pytest.approx(2 * 1.96, rel=0.01)
    assert radius_95_m(np.zeros((2, 2))) == 0.0

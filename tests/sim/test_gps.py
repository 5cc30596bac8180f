"""GPS model: noise statistics in ENU, dropouts, outliers, correlated noise, rate gating."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from mapping.frames import LocalTangentPlane
from sim.gps import GpsConfig, GpsModel

HOME = LocalTangentPlane(46.5, 7.9, 1800.0)


TRUE_POSITION_M = np.array([120.0, -40.0, 30.0])


def _errors_enu(model: GpsModel, n: int, position=TRUE_POSITION_M):
    errors, fixes = [], []
    for k in range(n):
        fix = model.measure(k * model.period_ns, position, np.array([1.0, 2.0, 0.0]))
        fixes.append(fix)
        errors.append(HOME.to_enu(fix.latitude_deg, fix.longitude_deg, fix.altitude_m) - position)
    return np.array(errors), fixes


def test_noise_matches_config_in_enu():
    config = GpsConfig(horizontal_sigma_m=1.0, vertical_sigma_m=2.0, velocity_sigma_mps=0.2)
    model = GpsModel(config, np.random.default_rng(1), HOME)
    errors, fixes = _errors_enu(model, 3000)
    np.testing.assert_allclose(errors.std(axis=0), [1.0, 1.0, 2.0], rtol=0.1)
    assert np.abs(errors.mean(axis=0)).max() < 0.15
    np.testing.assert_allclose(errors[-1], model.last_error_enu_m, atol=1e-6)  # WGS84 round trip is exact
    velocity_errors = np.array([f.velocity_enu_mps for f in fixes]) - [1.0, 2.0, 0.0]
    np.testing.assert_allclose(velocity_errors.std(axis=0), 0.2, rtol=0.1)
    assert fixes[0].horizontal_accuracy_m == 1.0 and fixes[0].vertical_accuracy_m == 2.0
    assert all(f.is_finite() for f in fixes)


def test_dropouts_produce_no_fix_in_the_window():
    model = GpsModel(GpsConfig(dropouts_s=[(5.0, 8.0), (12.0, 12.5)]), np.random.default_rng(2), HOME)
    times_ns = range(0, 20_000_000_000, model.period_ns)
    got = {t: model.measure(t, np.zeros(3), np.zeros(3)) for t in times_ns}
    for t_ns, fix in got.items():
        in_window = 5.0 <= t_ns * 1e-9 < 8.0 or 12.0 <= t_ns * 1e-9 < 12.5
        assert (fix is None) == in_window, t_ns
        if fix is not None:
            assert fix.t_ns == t_ns
    assert sum(fix is None for fix in got.values()) == 15 + 3  # 5 Hz over 3 s and 0.5 s


def test_outliers_at_configured_rate_and_size():
    config = GpsConfig(outlier_probability=0.05, outlier_jump_m=30.0, horizontal_sigma_m=1.0)
    model = GpsModel(config, np.random.default_rng(3), HOME)
    n = 4000
    flags, horizontal = [], []
    for k in range(n):
        fix = model.measure(k * model.period_ns, np.zeros(3), np.zeros(3))
        flags.append(model.last_was_outlier)
        horizontal.append(np.hypot(*HOME.to_enu(fix.latitude_deg, fix.longitude_deg, fix.altitude_m)[:2]))
    flags, horizontal = np.array(flags), np.array(horizontal)
    rate = flags.mean()
    assert abs(rate - 0.05) < 3 * np.sqrt(0.05 * 0.95 / n)
    assert np.all(np.abs(horizontal[flags] - 30.0) < 5.0)  # the jump, blurred by metre-level noise
    assert np.all(horizontal[~flags] < 6.0)


def test_no_outliers_by_default():
    model = GpsModel(GpsConfig(), np.random.default_rng(4), HOME)
    errors, _ = _errors_enu(model, 500)
    assert np.hypot(errors[:, 0], errors[:, 1]).max() < 6.0


def test_gauss_markov_noise_is_correlated_with_the_configured_sigma():
    config = GpsConfig(correlation_time_s=2.0, horizontal_sigma_m=1.0, vertical_sigma_m=2.0)
    model = GpsModel(config, np.random.default_rng(5), HOME)
    errors, _ = _errors_enu(model, 6000)
    lag1 = np.mean([np.corrcoef(errors[:-1, i], errors[1:, i])[0, 1] for i in range(3)])
    assert lag1 == pytest.approx(np.exp(-0.2 / 2.0), abs=0.03)
    np.testing.assert_allclose(errors.std(axis=0), [1.0, 1.0, 2.0], rtol=0.15)


def test_is_due_gates_to_the_rate():
    model = GpsModel(GpsConfig(rate_hz=5.0), np.random.default_rng(6), HOME)
    due = [t for t in range(0, 2_000_000_000, 5_000_000) if model.is_due(t)]
    assert due == [k * 200_000_000 for k in range(10)]


def test_config_errors_name_the_field():
    with pytest.raises(pydantic.ValidationError, match="dropouts_s"):
        GpsConfig(dropouts_s=[(8.0, 5.0)])
    with pytest.raises(pydantic.ValidationError, match="outlier_probability"):
        GpsConfig(outlier_probability=1.5)

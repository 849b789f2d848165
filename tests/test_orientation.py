"""Orientation histogram f(theta) and order S = <cos 2 theta>."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

from jaxdem.analysis import orientation

angle_bins, wrap_angle = orientation.angle_bins, orientation.wrap_angle
order_parameter = jax.jit(orientation.order_parameter)
orientation_histogram = jax.jit(orientation.orientation_histogram, static_argnums=2)

N_BINS = 18


def test_uniform_orientations_are_flat():
    # chi-square goodness of fit to a uniform distribution at the 0.1 % level
    n = 20_000
    angle = np.random.default_rng(42).uniform(-3 * np.pi, 3 * np.pi, n).astype(np.float32)
    active = jnp.ones(n, bool)
    f = np.asarray(orientation_histogram(jnp.asarray(angle), active, N_BINS))
    counts = f * n * np.pi / N_BINS
    np.testing.assert_allclose(counts.sum(), n, rtol=1e-5)
    expected = n / N_BINS
    statistic = np.sum((counts - expected) ** 2 / expected)
    assert statistic < chi2.ppf(0.999, N_BINS - 1)
    # S has standard error 1 / sqrt(2 n) for isotropic rods
    s = float(order_parameter(jnp.asarray(angle), active))
    assert abs(s) < 4.0 / np.sqrt(2 * n)


def test_horizontal_rods_have_order_one():
    angle = jnp.asarray([0.0, np.pi, -np.pi, 2 * np.pi, 1e-7], jnp.float32)
    active = jnp.ones(5, bool)
    assert float(order_parameter(angle, active)) == pytest.approx(1.0, abs=1e-6)
    f = np.asarray(orientation_histogram(angle, active, N_BINS))
    assert f[0] + f[-1] == pytest.approx(N_BINS / np.pi)  # all mass at theta = 0 ~ pi


def test_upright_rods_have_order_minus_one_and_peak_at_half_pi():
    angle = jnp.full(7, 0.5 * np.pi) + jnp.asarray([0, np.pi, -np.pi, 0, 0, 0, 0])
    f = np.asarray(orientation_histogram(angle, jnp.ones(7, bool), N_BINS))
    assert float(order_parameter(angle, jnp.ones(7, bool))) == pytest.approx(-1.0, abs=1e-6)
    assert np.argmax(f) in (N_BINS // 2 - 1, N_BINS // 2)


def test_unit_integral_and_inactive_slots_ignored():
    rng = np.random.default_rng(1)
    angle = jnp.asarray(rng.normal(0.3, 0.2, 200))
    active = jnp.asarray(np.arange(200) < 150)
    junk = angle.at[150:].set(1.4)  # inactive slots may hold anything
    f = orientation_histogram(junk, active, N_BINS)
    edges = np.asarray(angle_bins(N_BINS))
    assert float(jnp.sum(f) * (edges[1] - edges[0])) == pytest.approx(1.0, rel=1e-6)
    np.testing.assert_allclose(f, orientation_histogram(angle[:150], jnp.ones(150, bool), N_BINS),
                               rtol=1e-6)
    assert float(order_parameter(junk, active)) == pytest.approx(
        float(np.mean(np.cos(2 * np.asarray(angle[:150])))), rel=1e-5)
    assert np.isnan(float(order_parameter(angle, jnp.zeros(200, bool))))
    assert float(jnp.sum(orientation_histogram(angle, jnp.zeros(200, bool), N_BINS))) == 0.0


def test_wrap_angle_range():
    theta = np.asarray(wrap_angle(jnp.asarray(np.linspace(-20, 20, 1001), jnp.float32)))
    assert theta.min() >= 0.0 and theta.max() < np.pi


def test_vmap_equals_one_at_a_time():
    rng = np.random.default_rng(3)
    angle = jnp.asarray(rng.uniform(0, np.pi, (3, 64)), jnp.float32)
    active = jnp.asarray(rng.uniform(size=(3, 64)) < 0.8)
    hist_fn = jax.vmap(lambda a, m: orientation.orientation_histogram(a, m, N_BINS))
    hist = jax.jit(hist_fn)(angle, active)
    order = jax.jit(jax.vmap(orientation.order_parameter))(angle, active)
    for b in range(3):
        np.testing.assert_allclose(hist[b], orientation_histogram(angle[b], active[b], N_BINS),
                                   rtol=1e-6)
        assert float(order[b]) == pytest.approx(float(order_parameter(angle[b], active[b])),
                                                rel=1e-6)

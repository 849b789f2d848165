"""Janssen fit: recovery from synthetic profiles, agreement with scipy, masks, vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import curve_fit

from jaxdem.analysis.janssen import fit_janssen as _fit_eager, janssen

fit_janssen = jax.jit(_fit_eager)

X = (np.arange(40) + 0.5) * 0.125  # depths h / W up to 5
CASES = [(2500.0, 1.2), (4800.0, 2.2), (1000.0, 0.3)]  # the paper's two fits and a shallow one


def _profiles(sigma_m, hs, noise, n, seed):
    rng = np.random.default_rng(seed)
    clean = sigma_m * -np.expm1(-X / hs)
    return clean + noise * sigma_m * rng.standard_normal((n, X.size))


@pytest.mark.parametrize("sigma_m,hs", CASES)
def test_exact_profile_is_recovered(sigma_m, hs):
    fit = fit_janssen(jnp.asarray(X, jnp.float32),
                               jnp.asarray(sigma_m * -np.expm1(-X / hs), jnp.float32))
    assert float(fit.sigma_m) == pytest.approx(sigma_m, rel=1e-4)
    assert float(fit.hs) == pytest.approx(hs, rel=1e-4)
    assert float(fit.residual) < 1e-4 * sigma_m
    assert int(fit.n_points) == X.size


@pytest.mark.parametrize("sigma_m,hs", CASES)
def test_noisy_profiles_within_two_percent(sigma_m, hs):
    # noise of 0.3 % of sigma_m per point: the estimator's scatter is well inside 2 %
    p = _profiles(sigma_m, hs, 0.003, 16, seed=int(hs * 10))
    fit = jax.jit(jax.vmap(_fit_eager, in_axes=(None, 0)))(jnp.asarray(X, jnp.float32),
                                                            jnp.asarray(p, jnp.float32))
    np.testing.assert_allclose(np.asarray(fit.sigma_m), sigma_m, rtol=0.02)
    np.testing.assert_allclose(np.asarray(fit.hs), hs, rtol=0.02)
    # the residual is the noise level
    np.testing.assert_allclose(np.asarray(fit.residual), 0.003 * sigma_m, rtol=0.35)


def test_agrees_with_scipy_least_squares():
    p = _profiles(4800.0, 2.2, 0.02, 4, seed=3)
    fit = jax.jit(jax.vmap(_fit_eager, in_axes=(None, 0)))(jnp.asarray(X), jnp.asarray(p))
    for k in range(p.shape[0]):
        (sm, hs), _ = curve_fit(lambda x, a, b: a * -np.expm1(-x / b), X, p[k], p0=(4000, 2.0))
        assert float(fit.sigma_m[k]) == pytest.approx(sm, rel=2e-3)
        assert float(fit.hs[k]) == pytest.approx(hs, rel=2e-3)


def test_mask_and_nan_leave_points_out():
    p = 2500.0 * -np.expm1(-X / 1.2)
    spoiled = p.copy()
    spoiled[:4] = 0.2 * p[:4]  # a "top layer" that is not Janssen
    spoiled[-3:] = np.nan  # RVEs below the bottom
    mask = np.arange(X.size) >= 4
    fit = fit_janssen(jnp.asarray(X), jnp.asarray(spoiled), jnp.asarray(mask))
    assert float(fit.sigma_m) == pytest.approx(2500.0, rel=1e-4)
    assert float(fit.hs) == pytest.approx(1.2, rel=1e-4)
    assert int(fit.n_points) == X.size - 7
    unmasked = fit_janssen(jnp.asarray(X), jnp.asarray(spoiled))
    assert abs(float(unmasked.hs) / 1.2 - 1) > 0.02


def test_unresolved_fits_give_nan():
    """A profile still linear at the deepest RVE (no saturation in the pile), one
    already flat at the first, and a negative one are not Janssen fits."""
    linear = fit_janssen(jnp.asarray(X), jnp.asarray(300.0 * X))
    flat = fit_janssen(jnp.asarray(X), jnp.full(X.shape, 40.0))
    negative = fit_janssen(jnp.asarray(X), jnp.asarray(-2500.0 * -np.expm1(-X / 1.2)))
    for fit in (linear, flat, negative):
        assert not bool(fit.resolved)
        assert np.isnan(float(fit.sigma_m)) and np.isnan(float(fit.hs))
        assert np.isfinite(float(fit.residual)) and int(fit.n_points) == X.size
    assert bool(fit_janssen(jnp.asarray(X), jnp.asarray(2500.0 * -np.expm1(-X / 1.2))).resolved)


def test_too_few_points_give_nan():
    fit = fit_janssen(jnp.asarray(X[:3]), jnp.asarray([1.0, np.nan, np.nan]))
    assert np.isnan(float(fit.sigma_m)) and np.isnan(float(fit.hs))
    assert int(fit.n_points) == 1


def test_vmap_equals_one_at_a_time_and_eager():
    p = _profiles(2500.0, 1.2, 0.01, 3, seed=1).astype(np.float32)
    x = jnp.asarray(X, jnp.float32)
    batched = jax.jit(jax.vmap(_fit_eager, in_axes=(None, 0)))(x, jnp.asarray(p))
    for k in range(p.shape[0]):
        one = fit_janssen(x, jnp.asarray(p[k]))
        for field in ("sigma_m", "hs", "residual"):
            assert float(getattr(batched, field)[k]) == pytest.approx(float(getattr(one, field)),
                                                                      rel=1e-5)
    # eager (op by op) rounds differently; the cost is flat near its minimum, so in
    # float32 h_s moves by ~1e-5 relative: agreement to 1e-3 is the meaningful check
    eager = _fit_eager(x, jnp.asarray(p[0]))
    for field in ("sigma_m", "hs", "residual"):
        assert float(getattr(eager, field)) == pytest.approx(float(getattr(batched, field)[0]),
                                                             rel=1e-3)


def test_janssen_profile_values():
    assert float(janssen(0.0, 10.0, 2.0)) == 0.0
    assert float(janssen(2.0, 10.0, 2.0)) == pytest.approx(10.0 * (1 - np.exp(-1.0)))


def test_float64_exact_and_eager_equals_jit():
    with jax.enable_x64(True):
        x = jnp.asarray(X, jnp.float64)
        p = jnp.asarray(4800.0 * -np.expm1(-X / 2.2), jnp.float64)
        fit = jax.jit(_fit_eager)(x, p)
        assert fit.sigma_m.dtype == jnp.float64
        assert float(fit.sigma_m) == pytest.approx(4800.0, rel=1e-8)
        assert float(fit.hs) == pytest.approx(2.2, rel=1e-8)
        noisy = jnp.asarray(_profiles(4800.0, 2.2, 0.01, 1, seed=9)[0])
        a, b = _fit_eager(x, noisy), jax.jit(_fit_eager)(x, noisy)
        # the minimum is flat: its position is known to ~sqrt(eps) of the cost
        assert float(a.hs) == pytest.approx(float(b.hs), rel=1e-7)

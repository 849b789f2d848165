"""Janssen fit of a pressure profile: ``sigma(x) = sigma_m (1 - exp(-x / h_s))``.

``x = h / W`` is the depth below the free surface in box widths, so the fitted
``h_s`` is ``h_s / W``. The fit is least squares over the points a mask selects
(in :mod:`jaxdem.analysis.measure`: the RVEs wholly below the surface, i.e. below the top
layer where the profile is not Janssen, and above the bottom).

Method (variable projection): for a given ``h_s`` the best ``sigma_m`` is linear,
``sigma_m = sum g p / sum g^2`` with ``g = 1 - exp(-x / h_s)``, so the fit is a
one-dimensional search over ``h_s``: a log-spaced grid, then golden-section
refinement between the neighbours of the best grid point. No starting guess,
no divergence, a fixed number of operations (jittable, vmappable). ``h_s`` is
confined to ``[hs_min, hs_max]``. A fit is *resolved* when it has at least
three points, a positive ``sigma_m`` and an ``h_s`` off the ends of that range
by more than one grid step: a profile still linear at the deepest point (no
saturation within the pile) runs to ``hs_max``, one saturated above the first
fitted point runs to ``hs_min``. Unresolved fits return NaN for ``sigma_m`` and
``h_s`` (the residual and point count stay, to show why).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class JanssenFit(NamedTuple):
    sigma_m: jnp.ndarray  # () saturation stress, units of the profile [N/m]
    hs: jnp.ndarray  # () saturation depth in units of x (h_s / W)
    residual: jnp.ndarray  # () root-mean-square residual over the fitted points [N/m]
    n_points: jnp.ndarray  # () int32, points fitted
    resolved: jnp.ndarray  # () bool, see the module docstring


def janssen(x, sigma_m, hs):
    """``sigma_m (1 - exp(-x / h_s))``."""
    return sigma_m * -jnp.expm1(-x / hs)


def _project(x, p, m, hs):
    """Best ``sigma_m`` and the sum of squared residuals for one ``h_s``."""
    g = -jnp.expm1(-x / hs)
    gg = jnp.sum(m * g * g)
    sigma_m = jnp.sum(m * g * p) / jnp.where(gg > 0, gg, 1.0)
    r = p - sigma_m * g
    return sigma_m, jnp.sum(m * r * r)


def fit_janssen(x, pressure, mask=None, hs_min=1e-2, hs_max=1e2, n_grid: int = 96,
                n_refine: int = 48) -> JanssenFit:
    """Least-squares Janssen fit of ``pressure(x)``.

    Args:
        x: (n,) depths ``h / W``.
        pressure: (n,) profile [N/m]; NaN entries are left out.
        mask: (n,) bool, points to fit (all finite points if None).
        hs_min, hs_max: search range of ``h_s`` (units of ``x``).
        n_grid, n_refine: static grid size and golden-section iterations.
    Returns:
        :class:`JanssenFit`; ``sigma_m`` and ``h_s`` NaN unless ``resolved``
        (the residual NaN if fewer than two points are fitted).
    """
    x = jnp.asarray(x)
    pressure = jnp.asarray(pressure, x.dtype)
    ok = jnp.isfinite(pressure) & jnp.isfinite(x)
    if mask is not None:
        ok = ok & mask
    m = ok.astype(x.dtype)
    p = jnp.where(ok, pressure, 0.0)
    xs = jnp.where(ok, x, 1.0)

    log_grid = jnp.linspace(math.log(hs_min), math.log(hs_max), n_grid, dtype=x.dtype)
    _, sse = jax.vmap(lambda lh: _project(xs, p, m, jnp.exp(lh)))(log_grid)
    best = jnp.argmin(sse)
    lo = log_grid[jnp.maximum(best - 1, 0)]
    hi = log_grid[jnp.minimum(best + 1, n_grid - 1)]

    def cost(lh):
        return _project(xs, p, m, jnp.exp(lh))[1]

    def golden(_, bracket):
        a, b = bracket
        c = b - _GOLDEN * (b - a)
        d = a + _GOLDEN * (b - a)
        left = cost(c) < cost(d)
        return jnp.where(left, a, c), jnp.where(left, d, b)

    lo, hi = jax.lax.fori_loop(0, n_refine, golden, (lo, hi))
    hs = jnp.exp(0.5 * (lo + hi))
    sigma_m, sse = _project(xs, p, m, hs)
    n = jnp.sum(ok).astype(jnp.int32)
    enough = n >= 2
    step = (math.log(hs_max) - math.log(hs_min)) / (n_grid - 1)
    log_hs = jnp.log(hs)
    inside = (log_hs > math.log(hs_min) + step) & (log_hs < math.log(hs_max) - step)
    resolved = (n >= 3) & (sigma_m > 0) & inside
    nan = jnp.asarray(jnp.nan, x.dtype)
    rms = jnp.sqrt(sse / jnp.maximum(n, 1))
    return JanssenFit(jnp.where(resolved, sigma_m, nan), jnp.where(resolved, hs, nan),
                      jnp.where(enough, rms, nan), n, resolved)

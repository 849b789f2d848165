"""All measurements of a final state, batched: the ``measure/...`` datasets of SPEC 5.

``measure(model, params, state)`` takes a batched simulation (leading axis
``B``) and returns a dict of arrays. Per-scene work is one function
(:func:`measure_scene`) lifted with ``vmap`` and compiled once per static
configuration (model, sample and bin counts). Keys:

=========================  ===========  ==============================================
name                       shape        meaning [unit]
=========================  ===========  ==============================================
packing_fraction           (B,)         bulk volume fraction (region: ``bulk_region``)
density_profile            (B, nz)      volume fraction per band of ``y / y_max``
density_depth              (nz,)        band centres ``y / y_max``
orientation_hist           (B, nt)      ``f(theta)`` on [0, pi), unit integral [1/rad]
orientation_bins           (nt + 1,)    bin edges [rad]
order                      (B,)         ``S = <cos 2 theta>``
principal_hist             (B, np)      ``P(phi)`` of the major principal stress [1/rad]
principal_bins             (np + 1,)    bin edges [rad]
pressure_profile           (B, nh)      ``tr(sigma_bar)`` in a 5d x 5d RVE [N/m]
pressure_depth             (nh,)        RVE centre depth ``x = h / W``
pressure_fitted            (B, nh)      bool, points used by the Janssen fit
janssen_sigma_m            (B,)         saturation stress [N/m] (NaN: fit not resolved)
janssen_hs_over_w          (B,)         saturation depth ``h_s / W`` (NaN: not resolved)
janssen_residual           (B,)         RMS residual of the fit [N/m]
coordination               (B,)         mean contacts per grain, walls included
grain_coordination         (B,)         mean grain-grain contacts per grain
coordination_hist          (B, nc)      fraction of grains with 0 .. nc-1 contacts
load_balance               (B,)         (bottom load + side-wall friction) / weight
bottom_load_fraction       (B,)         bottom load / weight
wall_friction_fraction     (B,)         side-wall vertical force / weight
force_residual             (B,)         max over grains of ``|F_net| / (m g)``, the dashpots left out as in the relaxation test (relaxed: < 1e-2)
kinetic_energy_ratio       (B,)         mean kinetic energy / its largest value (relaxed: < threshold)
max_torque_residual        (B,)         max of ``|T| / (m g L / 2)``, ``T = -A (s_xy - s_yx)``
stress_asymmetry           (B,)         ``sum A |s_xy - s_yx| / sum A |sigma|_F``
surface_height             (B,)         mean free-surface height [w]
y_max                      (B,)         highest grain top [w]
bulk_region                (B, 4)       bulk ``x0, x1, y0, y1`` [w]
box_width                  (B,)         ``W`` [w]
n_grains                   (B,)         active grains
neighbor_overflow          (B,)         bool: the measurement's neighbour list overflowed
=========================  ===========  ==============================================

Stresses are in ``kg / s^2`` internally, which is their SI value in N/m. The
neighbour list is rebuilt at the final positions before forces are evaluated
(springs carried over), so a list left stale by the last step loses nothing; if
``neighbor_overflow`` is set, re-run with larger capacities. Definitions and
excluded boundary layers: :mod:`jaxdem.analysis.packing`, :mod:`jaxdem.analysis.orientation`,
:mod:`jaxdem.analysis.stress`, :mod:`jaxdem.analysis.janssen`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .janssen import fit_janssen
from ..engine.neighbors import build
from .orientation import angle_bins, order_parameter, orientation_histogram
from .packing import packing, samples_along
from ..engine.state import Model, Params, SimState
from .stress import (contact_counts, coordination, forces_now, grain_areas, grain_stress,
                     load_balance, pressure_profile, principal_histogram)

BINS = dict(n_density=20, n_orientation=18, n_principal=18, n_pressure=24, depth_step=0.125,
            n_coordination=12)


def pressure_depths(n_pressure: int = 24, depth_step: float = 0.125, dtype=np.float64):
    """RVE centre depths ``x = h / W``: ``(k + 1/2) depth_step``, (n_pressure,)."""
    return ((np.arange(n_pressure) + 0.5) * depth_step).astype(dtype)


def measure_scene(model: Model, params: Params, state: SimState, n_along: int,
                  n_density=20, n_orientation=18, n_principal=18, n_pressure=24,
                  depth_step=0.125, n_coordination=12) -> dict:
    """Measurements of one scene (no batch axis); see the module table."""
    grains = state.grains
    dtype = grains.position.dtype
    fresh = build(model, params, grains, state.contacts.replace(overflow=jnp.array(False)))
    pair, wall = forces_now(model, params, grains, fresh)
    active = grains.active
    box_width = params.box_width

    pk = packing(grains, box_width, n_density, n_along)
    sigma = grain_stress(grains, pair, wall)
    depth = jnp.asarray(pressure_depths(n_pressure, depth_step), dtype)
    profile = pressure_profile(sigma, grains, box_width, pk.surface_mean, depth)
    fit = fit_janssen(depth, profile.pressure, profile.inside)

    n_grain, n_wall = contact_counts(pair, wall, active)
    z, z_hist = coordination(n_grain + n_wall, active, n_coordination)
    z_grain, _ = coordination(n_grain, active, n_coordination)

    balance = load_balance(model, params, grains, pair, wall)
    area = grain_areas(grains)
    asym = jnp.abs(sigma[:, 0, 1] - sigma[:, 1, 0])
    norm = jnp.sqrt(jnp.sum(sigma * sigma, axis=(1, 2)))
    norm_sum = jnp.sum(area * norm)
    weight = jnp.where(balance.weight > 0, balance.weight, jnp.nan)
    return dict(
        packing_fraction=pk.bulk,
        density_profile=pk.profile,
        orientation_hist=orientation_histogram(grains.angle, active, n_orientation),
        order=order_parameter(grains.angle, active),
        principal_hist=principal_histogram(sigma, active, n_principal),
        pressure_profile=profile.pressure,
        pressure_fitted=profile.inside & jnp.isfinite(profile.pressure),
        janssen_sigma_m=fit.sigma_m,
        janssen_hs_over_w=fit.hs,
        janssen_residual=fit.residual,
        coordination=z,
        grain_coordination=z_grain,
        coordination_hist=z_hist,
        load_balance=(balance.bottom_load + balance.side_friction) / weight,
        bottom_load_fraction=balance.bottom_load / weight,
        wall_friction_fraction=balance.side_friction / weight,
        force_residual=jnp.max(balance.force_residual),
        kinetic_energy_ratio=state.kinetic_energy / jnp.maximum(state.feed.ke_reference, 1e-300),
        max_torque_residual=jnp.max(balance.torque_residual),
        stress_asymmetry=jnp.where(norm_sum > 0, jnp.sum(area * asym)
                                   / jnp.where(norm_sum > 0, norm_sum, 1.0), jnp.nan),
        surface_height=pk.surface_mean,
        y_max=pk.y_max,
        bulk_region=pk.region,
        box_width=box_width,
        n_grains=jnp.sum(active).astype(jnp.int32),
        neighbor_overflow=fresh.overflow,
    )


_COMPILED: dict = {}


def make_measure(model: Model, n_along: int, **bins):
    """Compiled ``(params, state) -> dict`` over a leading batch axis (per-scene keys only)."""
    opts = {**BINS, **bins}
    key = (model, n_along, tuple(sorted(opts.items())))
    if key not in _COMPILED:
        def one(params, state):
            return measure_scene(model, params, state, n_along, **opts)

        _COMPILED[key] = jax.jit(jax.vmap(one))
    return _COMPILED[key]


def measure(model: Model, params: Params, state: SimState, samples_per_width: int = 10,
            **bins) -> dict:
    """Measure a batched final state (leading axis ``B``): the SPEC 5 ``measure/`` dict.

    Args:
        model: static model; params, state: batched (``B`` leading).
        samples_per_width: area samples per width along each grain (``w / 10``).
        bins: override any of ``n_density, n_orientation, n_principal, n_pressure,
            depth_step, n_coordination`` (static).
    Returns:
        dict of ``jnp`` arrays, per-scene keys with leading ``B`` and the shared
        axes ``density_depth``, ``orientation_bins``, ``principal_bins``,
        ``pressure_depth`` without it.
    """
    if np.ndim(state.step) == 0:
        raise ValueError("measure: state needs a leading batch axis (see runner.batched)")
    opts = {**BINS, **bins}
    n_along = samples_along(state.grains.half_length, state.grains.active, samples_per_width)
    out = make_measure(model, n_along, **bins)(params, state)
    dtype = state.grains.position.dtype
    out["density_depth"] = jnp.asarray((np.arange(opts["n_density"]) + 0.5)
                                       / opts["n_density"], dtype)
    out["orientation_bins"] = angle_bins(opts["n_orientation"], dtype)
    out["principal_bins"] = angle_bins(opts["n_principal"], dtype)
    out["pressure_depth"] = jnp.asarray(pressure_depths(opts["n_pressure"],
                                                        opts["depth_step"]), dtype)
    return out


__all__ = ["BINS", "make_measure", "measure", "measure_scene", "pressure_depths"]

"""Stability at the extremes (issue 6): long and short grains, strong and short-range
cohesion, time steps beyond the stable limit, tall boxes, nearly parallel rods.

Internal units: lengths in widths w, time in s, mass in kg; the Hertz stiffness is
``k = k_n sqrt(w)`` and gravity ``g / w``. Scenes are small (a few dozen grains or
fewer) and use softened stiffness where the physics allows, so each test runs in
seconds once compiled; every static model compiles once per file.
"""

import math
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem import ConfigError, Runner, Scene, SimulationError, Wall, prepare_configuration
from jaxdem.engine.forces import list_forces, system_forces
from jaxdem.engine.geometry import Body, slot_geometry
from jaxdem.protocol.model import (box_walls, check_precision, float32_spacing,
                                   grain_constants, prepare_deposition, time_step)
from jaxdem.engine.neighbors import brute_force_pairs, build, core_ends
from jaxdem.run.runner import index
from jaxdem.analysis.stress import forces_now

CHUNK = 1000


def _largest_overlap_fn(model, params, grains, contacts):
    fresh = build(model, params, grains, contacts.replace(overflow=jnp.array(False)))
    pair, wall = forces_now(model, params, grains, fresh)
    return jnp.maximum(jnp.max(pair.overlap), jnp.max(wall.overlap))


_largest_overlap = jax.jit(_largest_overlap_fn, static_argnums=0)


def largest_overlap(runner, b=0):
    """Largest overlap [w] of scene ``b`` (grains and walls), on a list rebuilt now."""
    state = index(runner.state, b)
    return float(_largest_overlap(runner.model, index(runner.params, b), state.grains,
                                  state.contacts))


# ------------------------------------------------------------- 1. extreme depositions
EXTREME_DEPOSITIONS = {
    # the paper's stiffness: cohesion 1e4 m g squeezes contacts to (F_c / k)^(2/3) = 0.42 % w;
    # strong damping so the pile relaxes within a few tenths of a second (not too strong:
    # with gamma_t = 3e4 grains crept, held by their dashpots, and did not become static
    # within 0.3 s; 3e3 relaxes at step 160,534)
    "rods-d10-Bo1e4": Scene(aspect_ratio=10.0, bond_number=1e4, n_grains=6, k_n=1e3,
                            box_width_factor=2.0, insertion="surface", drop_height=6.0,
                            feed_rate=3000.0, gamma_t=3e3, relax_threshold=1e-4,
                            max_relax_time=0.3, chunk_steps=5000),
    # disks (d = 1) without cohesion, softened stiffness: impact overlap 0.36 % w; with
    # gamma_t = 1e4 a disk crept along the wall at 0.08 w/s under 1.6 m g held by its
    # dashpots; 1e3 relaxes at step 37,666
    "disks-d1-Bo0": Scene(aspect_ratio=1.0, bond_number=0.0, n_grains=24, k_n=10.0,
                          box_width_factor=10.0, insertion="surface", drop_height=1.5,
                          feed_rate=3000.0, gamma_t=1e3, relax_threshold=1e-4,
                          max_relax_time=0.3, chunk_steps=5000),
}


@pytest.mark.parametrize("name", sorted(EXTREME_DEPOSITIONS))
def test_extreme_deposition_relaxes_with_small_overlaps(name):
    scene = EXTREME_DEPOSITIONS[name]
    ts = time_step(scene)
    assert ts.max_overlap < 0.01  # the scene is meant to satisfy SPEC 1 by construction
    runner = Runner.from_simulation(prepare_deposition(scene), chunk_steps=scene.chunk_steps)
    runner.run_deposition()
    state = index(runner.state, 0)
    g = state.grains
    n = scene.n_grains
    assert int(state.feed.inserted) == n
    assert bool(state.feed.relaxed), f"{name}: not relaxed after {int(state.step)} steps"
    pos = np.asarray(g.position)[:n]
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(np.asarray(g.velocity)[:n]))
    # inside the box: the walls' inner faces are at x = 0, x = W and y = 0
    assert np.all(pos[:, 0] > 0.0) and np.all(pos[:, 0] < scene.box_width)
    assert np.all(pos[:, 1] > 0.0)
    overlap = largest_overlap(runner)
    assert 0.0 < overlap < 0.01, f"{name}: largest overlap {overlap:.3g} w"
    if scene.bond_number > 0:
        # cohesive contacts sit near the equilibrium overlap (F_c / k)^(2/3), not far beyond
        mass, _, _ = grain_constants(scene)
        k = scene.k_n * math.sqrt(scene.width)
        f_c = scene.bond_number * mass * scene.gravity / scene.width
        assert overlap < 2.0 * (f_c / k) ** (2.0 / 3.0)


# --------------------------------------- 2. very long grains, very short-range cohesion
LONG = Scene(aspect_ratio=30.0, bond_number=1e4, cohesion_range=1e-6, dtype="float64",
             box_width_factor=1.5)  # the paper's k_n, damping and friction
LONG_WALLS = box_walls(LONG, 40.0)
# five d = 30 rods stacked 2 w apart with small tilts, falling and spinning (tips at ~60 w/s)
LONG_POSITION = [[22.5, 1.0], [20.0, 3.0], [25.0, 5.0], [22.0, 7.0], [23.0, 9.0]]
LONG_ANGLE = [0.01, -0.02, 0.02, 0.0, -0.015]
LONG_SPIN = [0.0, 2.0, -3.0, 1.0, 4.0]  # rad/s


def long_rods(scene=LONG, dt=0.0):
    return prepare_configuration(scene, LONG_POSITION, LONG_ANGLE, angular_velocity=LONG_SPIN,
                                 walls=LONG_WALLS, extent=50.0, dt=dt)


def _energy_and_bound_fn(model, params, state):
    """Mechanical energy (kinetic + gravity + Hertz) and what cohesion can have released.

    For the exact dynamics ``E(t) <= E(0) + sum_pairs F_c (d_c + delta_pair)``: damping
    and sliding only remove energy and each cohesive pair's potential well is at most
    ``F_c (d_c + delta)`` deep (constant attraction from a gap of ``d_c`` to an overlap
    ``delta``). Returns ``(E, bound_increment)`` [kg w^2 / s^2].
    """
    g = state.grains
    n = model.n_slots
    kinetic = 0.5 * jnp.sum(g.mass * jnp.sum(g.velocity**2, axis=1)
                            + g.inertia * g.angular_velocity**2)
    potential = jnp.sum(g.mass * params.gravity * g.position[:, 1])
    c = list_forces(model, params, g, state.contacts)
    nb = state.contacts.neighbors
    is_grain = nb < n
    listed = nb < n + model.n_walls
    twice = jnp.ones(nb.shape)  # half list: every pair and wall contact sits in one row
    d = jnp.where(c.overlap > 0, c.overlap, 0.0)
    hertz = jnp.sum(twice[..., None] * 0.4 * params.k_n * d**2.5)
    deepest = jnp.max(c.overlap, axis=-1)
    wall_flag = params.wall_cohesion[jnp.clip(nb - n, 0, model.n_walls - 1)]
    cohesive_wall = jnp.where(is_grain, 1.0, wall_flag)
    engaged = listed & (deepest > -params.cohesion_range) & (cohesive_wall > 0)
    depth = params.cohesion_range + jnp.maximum(deepest, 0.0)
    well = params.cohesion_acceleration * g.mass[:, None] * depth  # equal grains: F_c = Bo m g
    return kinetic + potential + hertz, jnp.sum(jnp.where(engaged, twice * well, 0.0))


_energy_and_bound = jax.jit(_energy_and_bound_fn, static_argnums=0)


def test_long_rods_short_range_cohesion_finite_listed_and_bounded():
    sim = long_rods()
    assert sim.model.n_slots == 5
    runner = Runner.from_simulation(sim, chunk_steps=CHUNK)
    p = index(runner.params, 0)
    e0, _ = _energy_and_bound(runner.model, p, index(runner.state, 0))
    mass, _, _ = grain_constants(LONG)
    mgw = mass * float(p.gravity)  # energy unit: one grain lifted by one width
    excess = []
    for _ in range(60):  # 0.067 s: the stack lands, the rods collide, spin and stick
        runner.advance(CHUNK)
        s = index(runner.state, 0)
        e, bound = _energy_and_bound(runner.model, p, s)
        excess.append(float((e - e0 - bound) / mgw))
        assert np.all(np.isfinite(np.asarray(s.grains.position)))
        assert np.all(np.isfinite(np.asarray(s.grains.velocity)))
    # energy bounded: never more than the cohesive wells can have given back (undamped,
    # the engine breaks this bound: see the issue-6 report)
    assert max(excess) < 1e-8, f"energy above its bound by {max(excess):.3g} m g w"
    s = index(runner.state, 0)
    # no lost contacts: every pair closer than (skin - twice the largest endpoint move since
    # the last build) must be in the list; touching pairs (and cohesive ones) in particular
    moved = np.asarray(core_ends(s.grains) - s.contacts.reference_ends)
    move = float(np.max(np.sqrt(np.maximum(moved[:, 0] ** 2 + moved[:, 1] ** 2,
                                           moved[:, 2] ** 2 + moved[:, 3] ** 2))))
    assert move <= 0.5 * LONG.skin + 1e-12
    n = 5
    nb = np.asarray(s.contacts.neighbors)
    listed = np.zeros((n, n), bool)
    for i in range(n):
        listed[i, nb[i][nb[i] < n]] = True
    listed = listed | listed.T  # half list: each pair once, in the lower row
    for margin in (LONG.skin - 2.0 * move, 0.0, LONG.cohesion_range):
        need = np.asarray(brute_force_pairs(s.grains, margin))
        missing = np.argwhere(need & ~listed)
        assert missing.size == 0, f"pairs within {margin:.3g} w missing from the list: {missing}"
    touching = np.asarray(brute_force_pairs(s.grains, LONG.cohesion_range))
    assert touching.sum() >= 2 * 3, "the stack should end with at least three cohesive pairs"


# --------------------------------------------------- 3. time step beyond the stable limit
def test_time_step_twice_the_stable_limit_warns_before_the_run():
    deposit = Scene(aspect_ratio=5.0, n_grains=10, dtype="float64")
    for scene, prepare in ((deposit, prepare_deposition), (LONG, long_rods)):
        stable = time_step(scene).stable_dt
        assert stable == pytest.approx(time_step(scene).contact_time / 10.0)
        with pytest.warns(RuntimeWarning, match=r"^dt: .* above the stable limit"):
            sim = prepare(scene.replace(dt=2.0 * stable))
        assert float(sim.params.dt) == pytest.approx(2.0 * stable)
        with warnings.catch_warnings(record=True) as caught:  # at the limit itself: silent
            warnings.simplefilter("always")
            prepare(scene.replace(dt=stable))
        assert not [w for w in caught if "stable limit" in str(w.message)]
    # a time step passed to prepare_configuration is checked the same way
    stable = time_step(LONG).stable_dt
    with pytest.warns(RuntimeWarning, match=r"^dt: .* above the stable limit"):
        sim = long_rods(dt=2.0 * stable)
    assert float(sim.params.dt) == pytest.approx(2.0 * stable)


@pytest.mark.parametrize("factor", [2.0, 20.0])
def test_unstable_time_step_stops_with_step_and_grain_never_nan(factor):
    """At 2x the limit the run may survive (finite) or stop; at 20x it must stop, clearly."""
    stable = time_step(LONG).stable_dt
    with pytest.warns(RuntimeWarning):
        sim = long_rods(LONG.replace(dt=factor * stable))
    runner = Runner.from_simulation(sim, chunk_steps=CHUNK)
    try:
        runner.advance(20 * CHUNK)
    except SimulationError as exc:
        msg = str(exc)
        assert re.search(r"step \d+, grain \d+: ", msg), msg
        assert 0 <= exc.grain < 5 and 0 <= exc.step <= 20 * CHUNK
        return
    assert factor == 2.0, "20x the stable time step ran without an error"
    s = index(runner.state, 0)
    assert np.all(np.isfinite(np.asarray(s.grains.position)))
    assert np.all(np.isfinite(np.asarray(s.grains.velocity)))


# ---------------------------------------------------------- 4. tall boxes in float32
COHESIVE = Scene(aspect_ratio=3.0, bond_number=1e3, cohesion_range=1e-4)  # float32 default


def two_rods(height, gap):
    """Rod 1 lying on rod 0 at ``height`` [w], surface gap ``gap`` [w] (< 0: overlap)."""
    return [[10.0, height], [10.0, height + 1.0 + gap]], [0.0, 0.0]


def test_float32_refuses_a_tall_cohesive_box_and_float64_accepts_it():
    # spacing 6.1e-5 w near 600 w: more than a quarter of d_c = 1e-4 w
    assert float32_spacing(600.0) == pytest.approx(2.0**-14)
    pos, angle = two_rods(600.0, -5e-5)
    with pytest.raises(ConfigError, match=r"^dtype: .*float64"):
        prepare_configuration(COHESIVE, pos, angle)
    # a deposition whose box is that tall is refused before anything is compiled
    tall = COHESIVE.replace(n_grains=6000, aspect_ratio=2.0)
    with pytest.raises(ConfigError, match=r"^dtype: float32 spacing .* use dtype = \"float64\""):
        prepare_deposition(tall)
    prepare_deposition(tall.replace(dtype="float64"))  # accepted (nothing compiled yet)
    # the boundary: heights below 256 w keep the spacing (<= 1.5e-5 w) under d_c / 4
    check_precision(COHESIVE, 255.0)
    with pytest.raises(ConfigError):
        check_precision(COHESIVE, 256.0)


@jax.jit
def test_float32_tall_box_without_cohesion_is_accepted_with_a_warning():
    """Without cohesion only overlaps need resolving (1e-4 w): 600 w passes, with a warning
    that the resting overlap under one grain's weight (~6e-6 w) is below the spacing."""
    scene = COHESIVE.replace(bond_number=0.0)
    with pytest.warns(RuntimeWarning, match=r"^dtype: float32 spacing .* resting overlap"):
        check_precision(scene, 600.0)
    with pytest.raises(ConfigError, match=r"cannot resolve overlaps"):
        check_precision(scene, 1024.0)  # spacing 1.2e-4 w


@jax.jit
def _pair_overlap(position, angle):
    """Overlap of the deepest slot between two rods, in the inputs' dtype."""
    p = position
    c, s = jnp.cos(angle), jnp.sin(angle)
    a = jnp.asarray(COHESIVE.half_length, p.dtype)
    r = jnp.asarray(0.5, p.dtype)
    g = slot_geometry(Body(p[1, 0], p[1, 1], c[1], s[1], a, r),
                      Body(p[0, 0], p[0, 1], c[0], s[0], a, r))
    return jnp.max(jnp.where(g.live, g.overlap, -jnp.inf))


def test_float32_far_from_the_origin_cannot_resolve_the_cohesion_range():
    """Why the refusal is right: the same overlap computed at 600 w and at 10 w."""
    errors = {}
    for height in (10.0, 600.0):
        errs = []
        for gap in np.linspace(-8e-5, 8e-5, 17):
            pos, angle = two_rods(height, float(gap))
            got = _pair_overlap(jnp.asarray(pos, jnp.float32), jnp.asarray(angle, jnp.float32))
            errs.append(abs(float(got) + gap))
        errors[height] = max(errs)
    assert errors[10.0] < 1e-6
    assert errors[600.0] > COHESIVE.cohesion_range / 4.0  # the gap is lost in round-off


@pytest.mark.parametrize("sharing", ["pair", "contact"])
def test_float64_resolves_overlap_and_cohesion_range_hundreds_of_widths_up(sharing):
    scene = COHESIVE.replace(dtype="float64", cohesion_sharing=sharing)
    k = scene.k_n * math.sqrt(scene.width)
    mass, _, _ = grain_constants(scene)
    f_c = scene.bond_number * mass * scene.gravity / scene.width
    forces = {}
    for height in (0.75, 600.0):
        for gap in (-3e-5, 5e-5, 1.5e-4):  # overlapping, inside d_c, outside d_c
            pos, angle = two_rods(height, gap)
            sim = prepare_configuration(scene, pos, angle, gravity=False, extent=610.0)
            fy = float(sim.state.grains.acceleration[1, 1]) * mass
            forces[height, gap] = fy
    for gap in (-3e-5, 5e-5, 1.5e-4):
        # two slots (the rods' ends) each carry Hertz, and share the cohesive force
        # ("pair") or each carry it ("contact")
        hertz = 2.0 * k * max(-gap, 0.0) ** 1.5
        cohesion = f_c if gap < scene.cohesion_range else 0.0
        cohesion *= 2.0 if sharing == "contact" else 1.0
        expected = hertz - cohesion
        for height in (0.75, 600.0):
            got = forces[height, gap]
            assert got == pytest.approx(expected, rel=1e-6, abs=1e-9 * f_c), (height, gap)


# ------------------------------------------------------------ 5. nearly parallel rods
# d = 3 (a = 1, R = 1/2), softened so that the resting overlap (5e-5 w) is resolved in
# float32 near the origin; no damping in the static checks
PARALLEL = Scene(aspect_ratio=3.0, k_n=10.0, gamma_t=0.0)
K = PARALLEL.k_n * math.sqrt(PARALLEL.width)
P_MASS, P_INERTIA, _ = grain_constants(PARALLEL)
G = PARALLEL.gravity / PARALLEL.width
DELTA = (P_MASS * G / (2.0 * K)) ** (2.0 / 3.0)  # each of two supports carries m g / 2
TILTS = np.array([-1e-6, -1e-7, -1e-9, 0.0, 1e-9, 1e-7, 1e-6])


def _top_rod_force_fn(model, params, grains, contacts):
    f = system_forces(model, params, grains, contacts)
    return f.force[1], f.torque[1]


_top_rod_force = jax.jit(jax.vmap(_top_rod_force_fn, in_axes=(None, None, 0, 0)),
                         static_argnums=0)


def supported_rod_forces(offset, dtype):
    """Force and torque on rod 1 lying on rod 0 (shifted by ``offset``), for each tilt."""
    scene = PARALLEL.replace(dtype=dtype)
    sims = [prepare_configuration(scene, [[5.0, 0.0], [5.0 + offset, 1.0 - DELTA]], [0.0, t],
                                  gravity=False) for t in TILTS]
    model = sims[0].model
    assert all(s.model == model for s in sims)
    grains = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[s.state.grains for s in sims])
    contacts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[s.state.contacts for s in sims])
    force, torque = _top_rod_force(model, sims[0].params, grains, contacts)
    return np.asarray(force, np.float64), np.asarray(torque, np.float64)


@pytest.mark.parametrize("offset", [0.0, 1.0])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_nearly_parallel_rods_force_and_torque_continuous(offset, dtype):
    """Rod 1 lies on rod 0, aligned or shifted by half its length, tilted by ``t``.

    The supports sit at levers ``l`` from rod 1's centre along its axis: aligned rods
    at ``l = -1, +1`` (each end: two coincident slots sharing the force), shifted by
    one width at ``l = -1`` (rod 1's left end on rod 0) and ``l = 0`` (rod 0's right
    end under rod 1's centre). Tilting by ``t`` changes a support's overlap to
    ``delta - l t``, so by hand ``F_y = sum k (delta - l t)^1.5`` and
    ``T = sum l k (delta - l t)^1.5``: smooth through the parallel configuration,
    with slope ``-kappa``, ``kappa = sum l^2 1.5 k sqrt(delta)``.
    """
    force, torque = supported_rod_forces(offset, dtype)
    levers = np.array([-1.0, 1.0]) if offset == 0.0 else np.array([-1.0, 0.0])
    overlap = DELTA - levers[None, :] * TILTS[:, None]
    fy_hand = np.sum(K * overlap**1.5, axis=1)
    torque_hand = np.sum(levers * K * overlap**1.5, axis=1)
    kappa = np.sum(levers**2) * 1.5 * K * math.sqrt(DELTA)
    fy0 = fy_hand[3]
    # float64: round-off only. float32: the overlap is a difference of coordinates near
    # y = 1 (error ~ spacing(1) relative to delta, times 1.5 in the force) and an endpoint
    # near x = 6 is resolved to half its spacing, an apparent tilt of that over the 1 w lever
    if dtype == "float64":
        rel, tilt_noise = 1e-7, 0.0
    else:
        rel, tilt_noise = 1.5 * float32_spacing(1.0) / DELTA, 0.5 * float32_spacing(6.0)
    for t, f, m, fh, mh in zip(TILTS, force, torque, fy_hand, torque_hand):
        assert f[1] == pytest.approx(fh, rel=rel), t
        assert abs(f[0]) <= fy0 * (abs(t) + tilt_noise + rel), t  # the normal turns with the rod
        bound = 0.02 * kappa * abs(t) + kappa * tilt_noise + rel * fy0 * abs(levers).max()
        assert abs(m - mh) <= bound, t
    if dtype == "float64":
        # the slope through zero, and nothing at zero beyond round-off for the aligned pair
        slope = (torque[5] - torque[1]) / (TILTS[5] - TILTS[1])
        assert slope == pytest.approx(-kappa, rel=0.02)
        if offset == 0.0:
            assert abs(torque[3]) <= 1e-9 * fy0


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_rod_resting_on_a_rod_does_not_spin(dtype):
    """A rod lying on a fixed rod (a wall of the same shape) 1e-7 rad off parallel, under
    gravity with friction: it rocks at most with the tilt it was given, it never spins up."""
    scene = PARALLEL.replace(dtype=dtype, gamma_t=1e2)  # paper damping, mu = 0.5
    tilt = 1e-7
    support = Wall((4.0, 0.0), (6.0, 0.0))  # same core as the rod, centred at x = 5
    sim = prepare_configuration(scene, [[5.0, 1.0 - DELTA]], [tilt], walls=[support],
                                extent=10.0)
    runner = Runner.from_simulation(sim, chunk_steps=CHUNK)
    # rocking period on two supports: 2 pi sqrt(I / (2 l^2 1.5 k sqrt(delta)))
    omega_rock = math.sqrt(2.0 * 1.5 * K * math.sqrt(DELTA) / P_INERTIA)
    # float32 resolves an endpoint near x = 6 to half its spacing: an apparent tilt [rad]
    resolution = 0.0 if dtype == "float64" else 0.5 * float32_spacing(6.0)
    # released at rest with tilt t, the rod rocks with amplitude <= t, |omega| <= t omega_rock
    spin_bound = (tilt + resolution) * omega_rock
    angles, spins = [], []
    for _ in range(10):
        runner.advance(CHUNK)
        g = index(runner.state, 0).grains
        angles.append(float(g.angle[0]))
        spins.append(float(g.angular_velocity[0]))
    assert max(abs(a) for a in angles) <= tilt + resolution
    assert max(abs(w) for w in spins) <= spin_bound
    assert float(g.position[0, 1]) == pytest.approx(1.0 - DELTA, abs=2.0 * DELTA)

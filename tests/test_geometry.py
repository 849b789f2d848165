"""Contact geometry of two spherocylinders (jaxdem.engine.geometry), float64.

Every expected number is derived by hand from the configuration: rods have
core half-length ``a`` and radius ``R = 1/2`` (lengths in widths), so two
rods touch when their cores are 1 apart and the overlap is ``1 - distance``.
Forces are the engine's own (``jaxdem.engine.forces.system_forces``) with friction
and damping off, so a slot carries exactly ``k_n delta^1.5 * weight``.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem import Scene, prepare_configuration
from jaxdem.engine.forces import system_forces
from jaxdem.engine import geometry
from jaxdem.engine.geometry import Body
from jaxdem.protocol.model import dtype_of

SCENE = Scene(dtype="float64", mu=0.0, gamma_t=0.0, aspect_ratio=3.0)  # a = 1, R = 1/2
K_N = SCENE.k_n * math.sqrt(SCENE.width)  # internal Hertz stiffness
F64 = dtype_of(SCENE)  # float64 (enables x64 before any array is made)

# compiled once per input shape (op-by-op dispatch would compile every primitive)
slot_geometry = jax.jit(geometry.slot_geometry)
pair_weights = jax.jit(geometry.pair_weights)
segment_distance = jax.jit(geometry.segment_distance)
segments_cross = jax.jit(geometry.segments_cross)


def body(x, y, angle, a=1.0, r=0.5):
    f = lambda v: jnp.asarray(v, F64)  # noqa: E731
    return Body(f(x), f(y), f(np.cos(angle)), f(np.sin(angle)), f(a), f(r))


def live_slots(bi, bj):
    return np.flatnonzero(np.asarray(slot_geometry(bi, bj).live))


def touching_slots(bi, bj):
    """Live slots with a positive overlap (a live slot may be a far candidate)."""
    g = slot_geometry(bi, bj)
    return np.flatnonzero(np.asarray(g.live) & (np.asarray(g.overlap) > 0))


# ---------------------------------------------------------------- engine force of a pair
_FORCE_FNS = {}


def pair_force_fn(half_lengths=(1.0, 1.0)):
    """Jitted, vmapped ``(position (B,2,2), angle (B,2)) -> (force (B,2,2), torque (B,2))``."""
    key = tuple(half_lengths)
    if key not in _FORCE_FNS:
        sim = prepare_configuration(SCENE, [[0.0, 0.0], [20.0, 0.0]], [0.0, 0.0],
                                    gravity=False, half_length=list(half_lengths))
        model, params, state = sim
        k = model.capacity
        nbr = np.full((2, k), 2, np.int32)
        nbr[0, 0] = 1  # half list: the pair once, in the row of the lower index
        mirror = np.full((2, k), 2 * k, np.int32)
        mirror[1, 0] = 0  # grain 1 is named by entry (0, 0)
        contacts = state.contacts.replace(neighbors=jnp.asarray(nbr), mirror=jnp.asarray(mirror))

        def one(position, angle):
            g = state.grains.replace(position=position, angle=angle)
            f = system_forces(model, params, g, contacts)
            return f.force, f.torque

        _FORCE_FNS[key] = jax.jit(jax.vmap(one))
    return _FORCE_FNS[key]


def forces(positions, angles, half_lengths=(1.0, 1.0)):
    p = jnp.asarray(np.asarray(positions, float).reshape(-1, 2, 2))
    t = jnp.asarray(np.asarray(angles, float).reshape(-1, 2))
    f, tq = pair_force_fn(half_lengths)(p, t)
    return np.asarray(f), np.asarray(tq)


def max_increment(values):
    """Largest change between neighbouring samples, over all components."""
    v = np.asarray(values).reshape(len(values), -1)
    return np.max(np.abs(np.diff(v, axis=0)))


def assert_continuous(sample, lo, hi, n=201, refine=20):
    """A continuous function's largest increment shrinks with the sampling step.

    ``sample(s) -> array`` is sampled on ``n`` points of [lo, hi] and on ``n`` points
    of a window ``refine`` times narrower around the largest increment. A jump keeps
    its size; a continuous (Lipschitz) function's increment shrinks ~``refine`` times.
    """
    s = np.linspace(lo, hi, n)
    v = sample(s)
    inc = np.abs(np.diff(np.asarray(v).reshape(n, -1), axis=0)).max(axis=1)
    k = int(np.argmax(inc))
    coarse = inc[k]
    assert coarse > 0
    half = (hi - lo) / (n - 1) * n / (2 * refine)
    centre = 0.5 * (s[k] + s[k + 1])
    fine = max_increment(sample(np.linspace(centre - half, centre + half, n)))
    assert fine < 3.0 * coarse / refine, (s[k], coarse, fine)


# ---------------------------------------------------------------- slot liveness and values
def test_parallel_rods_two_live_slots_at_the_ends_of_the_overlap():
    delta = 1e-3
    bi, bj = body(0.0, 0.0, 0.0), body(0.7, 1.0 - delta, 0.0)  # overlap interval x in [-0.3, 1]
    g = slot_geometry(bi, bj)
    live = np.asarray(g.live)
    assert live.tolist() == [False, True, True, False]  # v_i+ on j, v_j- on i
    np.testing.assert_allclose(np.asarray(g.overlap)[live], [delta, delta], rtol=1e-9)
    np.testing.assert_allclose(np.sort(np.asarray(g.px)[live]), [-0.3, 1.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(g.py)[live], 0.5 * (1.0 - delta), atol=1e-12)
    np.testing.assert_allclose(np.asarray(g.ny)[live], -1.0, atol=1e-12)  # from j towards i
    # seen from j: the same two points, opposite normal
    h = slot_geometry(bj, bi)
    lj = np.asarray(h.live)
    assert lj.sum() == 2
    np.testing.assert_allclose(np.sort(np.asarray(h.px)[lj]), [-0.3, 1.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(h.ny)[lj], 1.0, atol=1e-12)
    # the engine force: two Hertz contacts, F = 2 k delta^1.5, torque about i's centre
    # from the support points at x = -0.3 and 1 (lever arms), no horizontal force
    f, tq = forces([[0, 0], [0.7, 1 - delta]], [0, 0])
    fn = K_N * delta**1.5
    np.testing.assert_allclose(f[0, 0], [0.0, -2 * fn], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(f[0, 1], [0.0, 2 * fn], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(tq[0, 0], -fn * (-0.3) - fn * 1.0, rtol=1e-9)


def test_anti_parallel_rods_match_parallel_rods():
    delta = 1e-3
    for shift in (0.0, 0.7):
        par = slot_geometry(body(0, 0, 0), body(shift, 1 - delta, 0.0))
        anti = slot_geometry(body(0, 0, 0), body(shift, 1 - delta, math.pi))
        assert np.asarray(anti.live).sum() == 2
        pts = lambda g: np.sort(np.asarray(g.px)[np.asarray(g.live)])  # noqa: E731
        np.testing.assert_allclose(pts(anti), pts(par), atol=1e-12)
        np.testing.assert_allclose(np.asarray(anti.overlap)[np.asarray(anti.live)], delta, rtol=1e-9)
    f_par, t_par = forces([[0, 0], [0.7, 1 - delta]], [0, 0])
    f_anti, t_anti = forces([[0, 0], [0.7, 1 - delta]], [0, math.pi])
    np.testing.assert_allclose(f_anti, f_par, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(t_anti, t_par, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("angle_j", [0.0, math.pi])
def test_end_to_end_exactly_one_live_slot_counted_once(angle_j):
    delta = 1e-3
    bi, bj = body(0, 0, 0.0), body(3.0 - delta, 0, angle_j)  # cores end 1 - delta apart
    for row in ((bi, bj), (bj, bi)):
        g = slot_geometry(*row)
        live = np.asarray(g.live)
        assert live.sum() == 1
        np.testing.assert_allclose(np.asarray(g.overlap)[live], delta, rtol=1e-9)
        np.testing.assert_allclose(np.asarray(g.px)[live], 1.5 - 0.5 * delta, atol=1e-12)
    f, tq = forces([[0, 0], [3 - delta, 0]], [0, angle_j])
    fn = K_N * delta**1.5
    np.testing.assert_allclose(f[0], [[-fn, 0], [fn, 0]], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(tq[0], 0.0, atol=1e-15)


def test_t_shaped_contact_one_live_slot():
    delta = 2e-3
    # j vertical, its lower vertex (0.3, 1 - delta) above the middle of i
    bi, bj = body(0, 0, 0.0), body(0.3, 2.0 - delta, math.pi / 2)
    assert live_slots(bi, bj).tolist() == [2, 3]  # both vertices of j project inside i
    assert touching_slots(bi, bj).tolist() == [2]  # v_j- on segment i touches
    assert touching_slots(bj, bi).tolist() == [0]  # the same vertex, seen from j
    g = slot_geometry(bi, bj)
    np.testing.assert_allclose(np.asarray(g.overlap)[2], delta, rtol=1e-9)
    np.testing.assert_allclose([g.nx[2], g.ny[2]], [0.0, -1.0], atol=1e-12)
    f, tq = forces([[0, 0], [0.3, 2 - delta]], [0, math.pi / 2])
    fn = K_N * delta**1.5
    np.testing.assert_allclose(f[0, 0], [0, -fn], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(tq[0], [-0.3 * fn, 0.0], rtol=1e-9, atol=1e-15)


def test_l_shaped_corner_contacts():
    delta = 2e-3
    # j vertical, its lower vertex exactly above i's right vertex: one contact, either
    # as vertex-vertex (slot 1) or vertex-edge (slot 2) as round-off of cos(pi/2) decides
    bi, bj = body(0, 0, 0.0), body(1.0, 2.0 - delta, math.pi / 2)
    for row in ((bi, bj), (bj, bi)):
        k = touching_slots(*row)
        assert len(k) == 1
        np.testing.assert_allclose(np.asarray(slot_geometry(*row).overlap)[k], delta, rtol=1e-9)
    # the same corner with exact axes: vertex-vertex
    exact_j = Body(*(jnp.asarray(v, F64) for v in (1.0, 2.0 - delta, 0.0, 1.0, 1.0, 0.5)))
    assert live_slots(bi, exact_j).tolist() == [1]
    assert live_slots(exact_j, bi).tolist() == [0]
    # corner just inside: j's vertex on i's edge, i's vertex beside j (no contact)
    bj = body(0.9, 2.0 - delta, math.pi / 2)
    assert touching_slots(bi, bj).tolist() == [2]
    # corner just outside: the vertex-vertex pair, distance to the corner
    bj = body(1.1, 2.0 - delta, math.pi / 2)
    g = slot_geometry(bi, bj)
    assert np.asarray(g.live).tolist() == [False, True, False, False]
    np.testing.assert_allclose(g.overlap[1], 1.0 - math.hypot(0.1, 1 - delta), rtol=1e-9)


def test_crossing_segments():
    x = body(0, 0, 0.0), body(0.2, 0.1, math.pi / 2)
    assert bool(segments_cross(*x)) and bool(segments_cross(x[1], x[0]))
    assert float(segment_distance(*x)) == 0.0
    assert bool(segments_cross(body(0, 0, 0.3), body(0, 0, -0.4)))
    # touching, not crossing: T, L, parallel, end to end
    for bj in (body(0.3, 1.999, math.pi / 2), body(1.1, 1.999, math.pi / 2),
               body(0.5, 0.999, 0.0), body(2.999, 0, 0.0)):
        assert not bool(segments_cross(body(0, 0, 0.0), bj))
    # a crossing vertex lying exactly on the other core: finite, the other rod's normal
    g = slot_geometry(body(0, 0, 0.0), body(0.2, 1.0, math.pi / 2))  # v_j- = (0.2, 0) on i
    k = 2
    assert bool(g.live[k])
    np.testing.assert_allclose(g.overlap[k], 1.0)
    assert np.all(np.isfinite(np.asarray(g.nx))) and np.all(np.isfinite(np.asarray(g.ny)))
    np.testing.assert_allclose(np.hypot(np.asarray(g.nx), np.asarray(g.ny)), 1.0, rtol=1e-12)


def test_disks_single_contact_exactly_the_disk_distance():
    rng = np.random.default_rng(1)
    for _ in range(5):
        d = rng.uniform(0.9, 1.1)
        phi = rng.uniform(0, 2 * np.pi)
        bi = body(0.1, 0.2, rng.uniform(0, 6), a=0.0)
        bj = body(0.1 + d * math.cos(phi), 0.2 + d * math.sin(phi), rng.uniform(0, 6), a=0.0)
        g = slot_geometry(bi, bj)
        assert np.asarray(g.live).tolist() == [True, False, False, False]
        np.testing.assert_allclose(g.overlap[0], 1.0 - d, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose([g.nx[0], g.ny[0]], [-math.cos(phi), -math.sin(phi)], atol=1e-12)
        np.testing.assert_allclose([g.px[0], g.py[0]],
                                   [0.1 + 0.5 * d * math.cos(phi), 0.2 + 0.5 * d * math.sin(phi)],
                                   atol=1e-12)
    # engine force between two disks 0.998 apart: k delta^1.5 along the line of centres
    f, tq = forces([[0, 0], [0.998, 0]], [0.3, 1.2], half_lengths=(0.0, 0.0))
    np.testing.assert_allclose(f[0, 0], [-K_N * 0.002**1.5, 0], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(tq[0], 0.0, atol=1e-18)


def test_disk_against_rod_side_and_end():
    disk_side = body(0.4, 0.999, 0.0, a=0.0)
    disk_end = body(1.0 + 0.6 * math.cos(0.5), 0.6 * math.sin(0.5) + 0.0, 0.0, a=0.0)
    rod = body(0, 0, 0.0)
    for d, expected in ((disk_side, 1e-3), (disk_end, 0.4)):
        assert np.asarray(slot_geometry(d, rod).live).sum() == 1
        g = slot_geometry(rod, d)
        assert np.asarray(g.live).sum() == 1
        np.testing.assert_allclose(np.asarray(g.overlap)[np.asarray(g.live)], expected, rtol=1e-9)


def test_slot_geometry_broadcasts_over_a_neighbour_table():
    rng = np.random.default_rng(0)
    n, k = 5, 3
    bi = Body(*(jnp.asarray(v)[:, None] for v in (rng.normal(size=n), rng.normal(size=n),
                                                  np.ones(n), np.zeros(n), np.ones(n), np.full(n, 0.5))))
    th = rng.uniform(0, 6, (n, k))
    bj = Body(*(jnp.asarray(v) for v in (rng.normal(size=(n, k)), rng.normal(size=(n, k)), np.cos(th),
                                         np.sin(th), np.ones((n, k)), np.full((n, k), 0.5))))
    g = slot_geometry(bi, bj)
    assert g.overlap.shape == (n, k, 4) and g.live.shape == (n, k, 4)
    one = slot_geometry(Body(*(f[2, 0] for f in bi)), Body(*(f[2, 1] for f in bj)))
    np.testing.assert_allclose(np.asarray(g.overlap[2, 1]), np.asarray(one.overlap), rtol=1e-12)


# ---------------------------------------------------------------- continuity
def test_vertex_sliding_past_a_rod_end_force_continuous():
    """A vertical rod's lower vertex slides along i's top and past its end (x = a = 1).

    Before the end it is a vertex-edge contact (slot 2), after it a vertex-vertex
    one (slot 0 seen from j): the switch happens where both give the same points.
    """
    delta = 2e-3

    def sample(xs):
        pos = [[[0, 0], [x, 2 - delta]] for x in xs]
        f, tq = forces(pos, [[0, math.pi / 2]] * len(xs))
        return np.concatenate([f.reshape(len(xs), -1), tq], axis=1) / (K_N * delta**1.5)

    assert_continuous(sample, 0.9, 1.06)


def test_parallel_rod_sliding_off_the_end_force_continuous():
    """A rod lying on a rod (fixed overlap) slides along it and off its end.

    The two supports (ends of the overlap interval) close in on each other as the
    overlap interval shrinks to nothing; they must merge into the one vertex-vertex
    contact that follows without a jump in total force or torque (equal overlaps:
    the exactly parallel case, where neither support is the weaker one).
    """
    delta = 1e-3

    def sample(shifts):
        pos = [[[0, 0], [s, 1 - delta]] for s in shifts]
        f, tq = forces(pos, [[0, 0]] * len(shifts))
        return np.concatenate([f.reshape(len(shifts), -1), tq], axis=1) / (K_N * delta**1.5)

    full = sample([0.0])[0]
    np.testing.assert_allclose(full[1], -2.0, rtol=1e-9)  # two supports, full load
    assert_continuous(sample, 1.0, 2.2)
    # also when the rods are tilted together (ties then broken only by round-off)
    c, s = math.cos(0.3), math.sin(0.3)

    def tilted(shifts):
        pos = [[[0, 0], [sh * c - (1 - delta) * s, sh * s + (1 - delta) * c]] for sh in shifts]
        f, tq = forces(pos, [[0.3, 0.3]] * len(shifts))
        return np.concatenate([f.reshape(len(shifts), -1), tq], axis=1) / (K_N * delta**1.5)

    assert_continuous(tilted, 1.0, 2.2)


@pytest.mark.parametrize("shift", [0.0, 1.5])  # full overlap (supports 2 apart) and 0.5 overlap
def test_nearly_parallel_rods_force_and_torque_continuous(shift):
    delta = 1e-3
    eps = 1e-7
    thetas = np.array([-eps, 0.0, eps])
    pos = [[[0, 0], [shift, 1 - delta]]] * 3
    f, tq = forces(pos, [[0.0, t] for t in thetas])
    scale_f = K_N * delta**1.5
    # no spurious torque (nor sideways force) on exactly parallel stacked rods: the
    # supports sit symmetrically about the middle of the overlap interval, so the
    # torque on i about that point vanishes (tau = sum x_k f_y,k with f_x = 0)
    mid = 0.5 * ((shift - 1.0) + 1.0)  # middle of the overlap interval [shift - 1, 1]
    about_mid = tq[:, 0] - mid * f[:, 0, 1]
    assert abs(about_mid[1]) < 1e-12 * scale_f
    np.testing.assert_allclose(f[1, :, 0], 0.0, atol=1e-12 * scale_f)
    np.testing.assert_allclose(f[1, 0], -f[1, 1], rtol=1e-12)
    # continuity: a 1e-7 rad tilt moves the support overlaps by at most 2e-7 w
    # against delta = 1e-3 w, so each support force changes by <= 1.5 * 2e-4 relative
    bound = 2 * 1.5 * (2 * eps / delta) * scale_f
    for k in (0, 2):
        np.testing.assert_allclose(f[k], f[1], rtol=0, atol=bound)
        assert abs(tq[k, 0] - tq[1, 0]) < 2.0 * bound
    # the restoring torque is odd in the tilt
    assert abs(about_mid[0] + about_mid[2]) < 1e-3 * abs(about_mid[0]) + 1e-12 * scale_f
    assert abs(about_mid[0]) > 0


def test_pair_weights_tie_is_symmetric_and_continuous():
    """Coincident-lobe weights: ``(1, s)`` when one slot is clearly stronger,
    ``((1 + s)/2, (1 + s)/2)`` at an exact tie, continuous in between, with
    ``s = min((separation / lobe_length)^2, 1)``."""
    delta = 1e-3
    bi = body(0, 0, 0.0)

    def w(theta, shift=1.5):
        bj = body(shift, 1 - delta, theta)
        g = slot_geometry(bi, bj)
        return np.asarray(pair_weights(g, 0.0, bi.r + bj.r))[np.asarray(g.live)]

    s = 0.5**2  # supports at x = 0.5 and x = 1: separation 0.5, lobe length 1
    np.testing.assert_allclose(w(0.0), [0.5 * (1 + s)] * 2, rtol=1e-12)
    # overlaps differ by ~5e-4 w (half of delta): the weaker one gets s (the supports
    # are then 0.4995 apart)
    np.testing.assert_allclose(sorted(w(1e-3)), [s, 1.0], rtol=4e-3)
    ws = np.array([w(t) for t in np.linspace(-1e-9, 1e-9, 5)])
    assert max_increment(ws) < 1e-3


# ---------------------------------------------------------------- gradients
def _bodies(x, half_lengths):
    a = [jnp.asarray(h, F64) for h in half_lengths]
    r = jnp.asarray(0.5, F64)
    return (Body(x[0, 0], x[0, 1], jnp.cos(x[0, 2]), jnp.sin(x[0, 2]), a[0], r),
            Body(x[1, 0], x[1, 1], jnp.cos(x[1, 2]), jnp.sin(x[1, 2]), a[1], r))


def _energy(flat, half_lengths):
    x = flat.reshape(2, 3)
    bi, bj = _bodies(x, half_lengths)
    g = slot_geometry(bi, bj)
    w = pair_weights(g, 0.0, bi.r + bj.r)
    d = jnp.where(g.live & (g.overlap > 0), g.overlap, 0.0)
    return jnp.sum(w * 0.4 * d**2.5) + 0.0 * jnp.sum(segment_distance(bi, bj))


@pytest.mark.parametrize("config,half_lengths", [
    ([[0, 0, 0], [0.2, 1.0, math.pi / 2]], (1.0, 1.0)),  # vertex exactly on the other core (d = 0)
    ([[0, 0, 0], [0, 0, 0]], (1.0, 1.0)),  # identical rods: every distance and separation 0
    ([[0, 0, 0], [0, 0, 0]], (0.0, 0.0)),  # coincident disks
    ([[0, 0, 0], [0, 0.999, 0]], (1.0, 1.0)),  # aligned stacked rods (tied, coincident points)
    ([[0, 0, 0], [2.0, 0.999, 0]], (1.0, 1.0)),  # supports merged into one point
    ([[0, 0, 0], [3.0, 0.0, 0]], (1.0, 1.0)),  # end to end, exactly touching (delta = 0)
    ([[0, 0, 0], [0.5, 2.0, 0.0]], (1.0, 1.0)),  # apart
])
def test_gradients_finite_at_degenerate_branches(config, half_lengths):
    flat = jnp.asarray(np.asarray(config, float).ravel())
    grad = jax.jit(jax.grad(_energy), static_argnums=1)(flat, half_lengths)
    assert np.all(np.isfinite(np.asarray(grad))), grad
    # the neighbour distance too
    def dist(fl):
        x = fl.reshape(2, 3)
        bi, bj = _bodies(x, half_lengths)
        return segment_distance(bi, bj)
    assert np.all(np.isfinite(np.asarray(jax.jit(jax.grad(dist))(flat))))


def test_energy_gradient_matches_engine_force_for_a_vertex_contact():
    """For a single vertex-edge contact the engine force is minus the gradient of
    ``(2/5) k delta^2.5`` (the force law is conservative there)."""
    flat = jnp.asarray([0.0, 0.0, 0.1, 0.3, 1.999, math.pi / 2 + 0.2])
    grad = np.asarray(jax.jit(jax.grad(_energy), static_argnums=1)(flat, (1.0, 1.0))) * K_N
    f, tq = forces([[[0, 0], [0.3, 1.999]]], [[0.1, math.pi / 2 + 0.2]])
    np.testing.assert_allclose(f[0, 0], -grad[:2], rtol=1e-7)
    np.testing.assert_allclose(tq[0, 0], -grad[2], rtol=1e-7)
    np.testing.assert_allclose(f[0, 1], -grad[3:5], rtol=1e-7)

"""Grain stress tensors, principal directions, RVE mean stress, contacts, load balance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine.forces import ContactForces
from jaxdem.protocol.model import Wall, box_walls, prepare_configuration
from jaxdem.run.runner import Runner, index
from jaxdem.protocol.scene import Scene
from jaxdem.protocol.shapes import stadium_area
from jaxdem.analysis.stress import (contact_counts, contact_moment, forces_now, grain_areas,
                                    grain_stress, load_balance, mean_stress, pressure_profile,
                                    principal_direction, principal_histogram,
                                    stress_from_moment)


_forces = jax.jit(forces_now, static_argnums=0)


def _rotation(alpha):
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[c, -s], [s, c]])


def _contacts(points, forces):
    """ContactForces for one grain with the given contact points and forces ON it, (1, M, 1)."""
    p, f = np.asarray(points, np.float32), np.asarray(forces, np.float32)
    shape = (1, len(p), 1)
    z = jnp.zeros(shape)
    return ContactForces(jnp.asarray(f[:, 0]).reshape(shape), jnp.asarray(f[:, 1]).reshape(shape),
                         jnp.asarray(p[:, 0]).reshape(shape), jnp.asarray(p[:, 1]).reshape(shape),
                         jnp.ones(shape, bool), z, z, jnp.zeros(shape[:2], bool),
                         jnp.ones(shape[:2], jnp.int32),  # partner 1 = N: no partner grain
                         jnp.full(shape[:2], len(p), jnp.int32))  # and no entry names it


@pytest.mark.parametrize("alpha", [0.0, 0.4, 2.0])
def test_two_opposite_forces_give_the_analytic_tensor(alpha):
    # a rod of length L squeezed along its axis u by F at both tips: sigma = (L F / A) u u
    centre, length, force, area = np.array([3.0, 2.0]), 4.0, 2.5, 3.7
    q = _rotation(alpha)
    u = q @ np.array([1.0, 0.0])
    t = q @ np.array([0.0, 1.0])
    points = [centre + 0.5 * length * u, centre - 0.5 * length * u]
    forces = [-force * u, force * u]  # pushed inwards at both ends
    sigma = stress_from_moment(contact_moment(jnp.asarray([centre], jnp.float32),
                                              _contacts(points, forces)),
                               jnp.asarray([area]), jnp.asarray([True]))[0]
    np.testing.assert_allclose(sigma, length * force / area * np.outer(u, u), atol=1e-5)
    # add a torque-free shear couple: equal and opposite tangential forces at opposite points
    sigma2 = stress_from_moment(contact_moment(jnp.asarray([centre], jnp.float32),
                                               _contacts(points, [forces[0] + 0.7 * t,
                                                                  forces[1] - 0.7 * t])),
                                jnp.asarray([area]), jnp.asarray([True]))[0]
    expected = (length * force * np.outer(u, u) - length * 0.7 * np.outer(u, t)) / area
    np.testing.assert_allclose(sigma2, expected, atol=1e-5)
    # compression positive: the major principal direction is the rod axis
    assert float(principal_direction(sigma[None])[0]) == pytest.approx(alpha % np.pi, abs=1e-5)


def _squeezed_rod(alpha, overlap=0.01):
    """A d = 3 rod between two walls pressing its tips, rotated by alpha about (5, 5)."""
    scene = Scene(aspect_ratio=3.0, k_n=1e2)
    q = _rotation(alpha)
    c = np.array([5.0, 5.0])
    reach = scene.half_length + scene.radius + 0.5 - overlap  # wall core off the rod centre
    walls = []
    for side in (-1.0, 1.0):
        a, b = np.array([side * reach, -3.0]), np.array([side * reach, 3.0])
        walls.append(Wall(tuple(c + q @ a), tuple(c + q @ b), 0.5, False))
    sim = prepare_configuration(scene, [c], [alpha], walls=walls, gravity=False, extent=10.0)
    return scene, sim


def test_float64_analytic_tensor():
    with jax.enable_x64(True):
        u = np.array([np.cos(0.3), np.sin(0.3)])
        c = np.array([[1.0, 2.0]])
        cf = ContactForces(*(jnp.asarray(v, jnp.float64).reshape(1, 2, 1) for v in (
            [-2.0 * u[0], 2.0 * u[0]], [-2.0 * u[1], 2.0 * u[1]],
            [1.0 + 1.5 * u[0], 1.0 - 1.5 * u[0]], [2.0 + 1.5 * u[1], 2.0 - 1.5 * u[1]])),
            jnp.ones((1, 2, 1), bool), jnp.zeros((1, 2, 1)), jnp.zeros((1, 2, 1)),
            jnp.zeros((1, 2), bool), jnp.ones((1, 2), jnp.int32), jnp.full((1, 2), 2, jnp.int32))
        sigma = stress_from_moment(contact_moment(jnp.asarray(c), cf), jnp.asarray([2.0]),
                                   jnp.asarray([True]))
        assert sigma.dtype == jnp.float64
        np.testing.assert_allclose(sigma[0], 3.0 * 2.0 / 2.0 * np.outer(u, u), rtol=1e-12)


def test_engine_contacts_give_the_analytic_tensor_and_rotate():
    sigmas = []
    for alpha in (0.0, 0.7):
        scene, sim = _squeezed_rod(alpha)
        pair, wall = _forces(sim.model, sim.params, sim.state.grains, sim.state.contacts)
        sigmas.append(np.asarray(grain_stress(sim.state.grains, pair, wall)[0], np.float64))
    k = scene.k_n * np.sqrt(scene.width)  # internal Hertz constant
    f = k * 0.01**1.5
    lever = scene.half_length + scene.radius - 0.005  # to the middle of the overlap
    area = stadium_area(scene.half_length, scene.radius)
    expected = np.array([[2 * lever * f / area, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(sigmas[0], expected, rtol=2e-3, atol=1e-6 * expected[0, 0])
    q = _rotation(0.7)
    np.testing.assert_allclose(sigmas[1], q @ sigmas[0] @ q.T, rtol=2e-3,
                               atol=1e-4 * expected[0, 0])


def test_parallel_rods_touch_once_per_pair():
    # a rod lying on a rod: two contact slots, one contact per grain
    scene = Scene(aspect_ratio=3.0, k_n=1e2)
    sim = prepare_configuration(scene, [(5.0, 5.0), (5.5, 5.99)], [0.0, 0.0], gravity=False,
                                extent=10.0)
    pair, wall = _forces(sim.model, sim.params, sim.state.grains, sim.state.contacts)
    assert int(jnp.sum(pair.touching[0])) == 2  # two support points in grain 0's row
    grain, walls = contact_counts(pair, wall, sim.state.grains.active)
    assert np.asarray(grain).tolist() == [1, 1] and np.asarray(walls).tolist() == [0, 0]


def test_contacts_in_the_stack(relaxed):
    state, pair, (grain, walls) = relaxed[1], relaxed[4], relaxed[5]
    slots = np.asarray(jnp.sum(pair.touching, axis=-1))  # (N, K) touching slots per pair
    # each pair once (half list): a grain's contacts are its row's and the rows naming it
    partner = np.asarray(pair.partner)[slots > 0]
    n = len(grain)
    mirrored = np.bincount(partner[partner < n], minlength=n)
    assert np.asarray(grain).tolist() == (np.sum(slots > 0, axis=1) + mirrored).tolist()
    # a middle-row rod: two rods below and two above, one contact each
    row2 = [k for k in range(len(grain)) if abs(float(state.grains.position[k, 1]) - 2.51) < 0.1
            and float(state.grains.half_length[k]) > 0]
    assert row2 and all(int(grain[k]) == 4 for k in row2)
    assert all(int(walls[k]) == 0 for k in row2)


def test_principal_histogram_and_directions():
    # vertical major compression in most grains, horizontal in some, one unstressed grain
    s_vert = np.array([[1.0, 0.0], [0.0, 3.0]])
    s_horz = np.array([[3.0, 0.0], [0.0, 1.0]])
    stress = jnp.asarray(np.stack([s_vert] * 6 + [s_horz] * 2 + [np.zeros((2, 2))]), jnp.float32)
    phi = np.asarray(principal_direction(stress))
    np.testing.assert_allclose(phi[:8], [np.pi / 2] * 6 + [0.0] * 2, atol=1e-6)
    hist = np.asarray(principal_histogram(stress, jnp.ones(9, bool), 4))
    assert hist * (np.pi / 4) == pytest.approx([0.25, 0.0, 0.75, 0.0])  # 8 stressed grains


def test_mean_stress_counts_grains_by_centre():
    stress = jnp.asarray(np.stack([np.eye(2), 2 * np.eye(2), 5 * np.eye(2)]), jnp.float32)
    area = jnp.asarray([1.0, 2.0, 3.0])
    position = jnp.asarray([[0.5, 0.5], [1.5, 1.0], [3.0, 1.0]])  # the last one outside
    active = jnp.asarray([True, True, True])
    sigma_bar = mean_stress(stress, area, position, active, jnp.asarray([1.0, 1.0]), 2.0)
    np.testing.assert_allclose(sigma_bar, (1 * 1 + 2 * 2) / 4.0 * np.eye(2), rtol=1e-6)
    sigma_bar = mean_stress(stress, area, position, jnp.asarray([False, True, True]),
                            jnp.asarray([1.0, 1.0]), 2.0)
    np.testing.assert_allclose(sigma_bar, 4 / 4.0 * np.eye(2), rtol=1e-6)


def relaxed_stack(steps=5_000):
    """A brick stack of d = 2 rods (disks in the gaps at the walls) with two rods leaning
    on the side walls, relaxed under gravity with strong damping (float32).

    Heavy grains (density 4e-2 kg/m^2) keep the contact overlaps (~1e-3 w) far above
    float32 resolution; the default density gives overlaps near 1e-5 w, where float32
    round-off alone leaves residual forces of the order of a grain's weight.
    """
    width, gap, pos, ang, half = 10.1, 0.005, [], [], []
    for j in range(5):
        y = 0.5 + gap + j * (1.0 + gap)
        sizes = [2.0] * 5 if j % 2 == 0 else [1.0, 2.0, 2.0, 2.0, 2.0, 1.0]
        g = (width - sum(sizes)) / (len(sizes) + 1)
        x = g
        for s in sizes:
            pos.append((x + s / 2, y))
            ang.append(0.0)
            half.append(0.5 * (s - 1.0))
            x += s + g
    y_low = y + 1.0 + gap  # lower core end of the leaning rods
    th = np.pi / 3
    for x_low, tilt in ((width - 0.5 - gap - np.cos(th), th), (0.5 + gap, np.pi - th)):
        x_mid = x_low + 0.5 * np.cos(th) if tilt == th else x_low + 0.5 * np.cos(th)
        pos.append((x_mid, y_low + 0.5 * np.sin(th)))
        ang.append(tilt)
        half.append(0.5)
    scene = Scene(aspect_ratio=2.0, box_width_factor=width / 2.0, k_n=1e2, gamma_t=1e3,
                  density=4e-2)
    sim = prepare_configuration(scene, np.array(pos), np.array(ang), half_length=np.array(half),
                                walls=box_walls(scene, 10.0), extent=12.0)
    runner = Runner.from_simulation(sim, chunk_steps=2500)
    runner.advance(steps)
    return runner


@pytest.fixture(scope="module")
def relaxed():
    runner = relaxed_stack()
    model = runner.model

    @jax.jit
    def analyse(params, state):
        pair, wall = forces_now(model, params, state.grains, state.contacts)
        sigma = grain_stress(state.grains, pair, wall)
        counts = contact_counts(pair, wall, state.grains.active)
        return sigma, load_balance(model, params, state.grains, pair, wall), pair, counts, wall

    p, s = index(runner.params, 0), index(runner.state, 0)
    sigma, balance, pair, counts, wall = analyse(p, s)
    return p, s, np.asarray(sigma, np.float64), jax.device_get(balance), pair, counts, wall


def test_relaxed_pile_is_in_equilibrium(relaxed):
    params, state, sigma, balance = relaxed[:4]
    active = np.asarray(state.grains.active)
    assert np.all(balance.force_residual[active] < 1e-2)  # |F_net| / m g
    assert np.all(balance.torque_residual[active] < 1e-2)  # |T| / (m g L / 2)
    # bottom load plus side-wall friction carries the weight within 1 %
    total = float(balance.bottom_load + balance.side_friction)
    assert total == pytest.approx(float(balance.weight), rel=1e-2)
    # the leaning rods push on the side walls, whose friction (its sign and share of the
    # weight are statically indeterminate: 1e-4 of the weight either way) obeys Coulomb
    wall = relaxed[6]
    side = ~(np.abs(np.asarray(params.wall_ux)) >= np.abs(np.asarray(params.wall_uy)))
    touch = np.asarray(wall.touching) & side[None, :, None]
    normal = np.abs(np.asarray(wall.fx))[touch]
    tangential = np.abs(np.asarray(wall.fy))[touch]
    assert normal.size >= 2 and np.all(normal > 0)
    assert np.all(tangential <= float(params.mu) * normal * (1 + 1e-4) + 1e-9)


def test_relaxed_grain_stresses_are_symmetric_within_their_residual(relaxed):
    params, state, sigma, balance = relaxed[:4]
    g = state.grains
    area = np.asarray(grain_areas(g), np.float64)
    mg = np.asarray(g.mass, np.float64) * float(params.gravity)
    lever = np.asarray(g.half_length + g.radius, np.float64)
    asym = np.abs(sigma[:, 0, 1] - sigma[:, 1, 0])
    norm = np.sqrt(np.sum(sigma**2, axis=(1, 2)))
    assert np.all(norm > 0)  # every grain carries load
    # A |s_xy - s_yx| is the residual torque: symmetric exactly as far as torques balance
    np.testing.assert_allclose(area * asym, balance.torque_residual * mg * lever,
                               rtol=1e-3, atol=1e-6 * float(np.max(area * norm)))
    assert np.all(asym <= 1e-2 * norm)
    # under gravity the major principal stress is near vertical in the brick stack
    phi = np.asarray(principal_direction(jnp.asarray(sigma[:25])))
    assert np.median(np.abs(phi - np.pi / 2)) < 0.3


def test_vmap_equals_one_at_a_time():
    rng = np.random.default_rng(0)
    n, m = 5, 3
    partner = rng.integers(0, n + 1, (2, n, m)).astype(np.int32)  # n: a wall, no partner
    mirror = np.full((2, n, n * m), n * m, np.int32)  # entries naming each grain
    for b in range(2):
        for j in range(n):
            named = np.flatnonzero(partner[b].reshape(-1) == j)
            mirror[b, j, :named.size] = named
    pos = jnp.asarray(rng.uniform(0, 5, (2, n, 2)), jnp.float32)
    cf = ContactForces(*(jnp.asarray(rng.normal(size=(2, n, m, 4)), jnp.float32)
                         for _ in range(4)), jnp.asarray(rng.uniform(size=(2, n, m, 4)) < 0.6),
                       jnp.zeros((2, n, m, 4)), jnp.zeros((2, n, m, 4)),
                       jnp.zeros((2, n, m), bool), jnp.asarray(partner), jnp.asarray(mirror))
    area = jnp.full((2, n), 1.8)
    active = jnp.asarray(rng.uniform(size=(2, n)) < 0.8)

    def one(p, c, a, act):
        s = stress_from_moment(contact_moment(p, c), a, act)
        return s, principal_histogram(s, act, 6), mean_stress(s, a, p, act, jnp.asarray([2.5, 2.5]),
                                                              3.0)

    batched = jax.jit(jax.vmap(one))(pos, cf, area, active)
    for b in range(2):
        single = jax.jit(one)(pos[b], index(cf, b), area[b], active[b])
        for x, y in zip(batched, single):
            np.testing.assert_allclose(np.asarray(x)[b], np.asarray(y), rtol=1e-5, atol=1e-6)


def test_pressure_profile_against_direct_sum():
    # horizontal d = 2 rods on a lattice, hydrostatic grain stresses growing with depth
    from jaxdem.engine.state import Grains

    i, j = np.meshgrid(np.arange(16), np.arange(40), indexing="ij")
    pos = np.stack([1.25 + 2.5 * i.ravel(), 0.625 + 1.25 * j.ravel()], -1)
    n = len(pos)
    z, o = jnp.zeros(n), jnp.ones(n)
    grains = Grains(jnp.asarray(pos, jnp.float32), z, jnp.zeros((n, 2)), z, jnp.zeros((n, 2)), z,
                    0.5 * o, 0.5 * o, o, o, jnp.ones(n, bool))
    surface, width = 50.0, 40.0
    p = 3.0 * (surface - pos[:, 1])
    stress = jnp.asarray(p[:, None, None] * np.eye(2), jnp.float32)
    depth = jnp.asarray([0.05, 0.2, 0.5, 1.0, 1.2], jnp.float32)
    prof = jax.jit(pressure_profile)(stress, grains, width, surface, depth)
    size = 5.0 * 2.0
    assert float(prof.rve_size) == pytest.approx(size)
    area = stadium_area(0.5, 0.5)
    for k, x in enumerate(np.asarray(depth)):
        yc = surface - x * width
        inside = (np.abs(pos[:, 0] - 20.0) < 5.0) & (np.abs(pos[:, 1] - yc) < 5.0)
        expected = np.sum(area * 2 * p[inside]) / size**2
        if yc - 5.0 >= 0:
            assert float(prof.pressure[k]) == pytest.approx(expected, rel=1e-5)
        else:
            assert np.isnan(float(prof.pressure[k]))  # RVE reaches below the bottom
    # wholly inside the pile: below the top layer and above the bottom
    assert np.asarray(prof.inside).tolist() == [False, True, True, True, False]

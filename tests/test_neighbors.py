"""Neighbour lists (jaxdem.engine.neighbors) against all-pairs search, the overflow and
re-allocation path, and the rebuild branch of the batched step (float64)."""

import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np

from jaxdem import Runner, Scene, Wall, prepare_configuration
from jaxdem.engine import forces, geometry, neighbors
from jaxdem.engine.geometry import Body
from jaxdem.engine.neighbors import grain_bodies, wall_bodies
from jaxdem.run.runner import index, stack
from jaxdem.engine.step import make_batched_step

SKIN = 0.5
SCENE = Scene(dtype="float64", aspect_ratio=3.0, skin=SKIN)
BOX = 16.0

# compiled (op-by-op dispatch of these costs more than the tests themselves)
system_forces = jax.jit(forces.system_forces, static_argnums=0)
brute_force_pairs = jax.jit(neighbors.brute_force_pairs)
segment_distance = jax.jit(geometry.segment_distance)
WALLS = [Wall((-0.5, -0.5), (BOX + 0.5, -0.5)), Wall((-0.5, -0.5), (-0.5, BOX + 0.5)),
         Wall((BOX + 0.5, -0.5), (BOX + 0.5, BOX + 0.5))]


def _point_segment(px, py, cx, cy, ux, uy, a):
    t = np.clip((px - cx) * ux + (py - cy) * uy, -a, a)
    return np.hypot(px - cx - t * ux, py - cy - t * uy)


def _segment_distance_np(p, th, q, t, a):
    """Core distance of rod (p, th) to rods (q, t), all half-length ``a`` (numpy, no crossing)."""
    u = np.array([np.cos(th), np.sin(th)])
    v = np.stack([np.cos(t), np.sin(t)], axis=1)
    d = []
    for s in (-a, a):
        d.append(_point_segment(p[0] + s * u[0], p[1] + s * u[1], q[:, 0], q[:, 1], v[:, 0], v[:, 1], a))
        d.append(_point_segment(q[:, 0] + s * v[:, 0], q[:, 1] + s * v[:, 1], p[0], p[1], u[0], u[1], a))
    return np.min(d, axis=0)


def random_packing(n=40, seed=0, max_overlap=1e-2):
    """Random sequential addition of d = 3 rods in [0, BOX]^2 (area fraction ~0.44),
    overlaps at most ``max_overlap``; many pairs within the skin, a few touching.
    Then every other rod is slid into contact with its nearest neighbour."""
    rng = np.random.default_rng(seed)
    a = SCENE.half_length
    pos, ang = [], []
    while len(pos) < n:
        th = rng.uniform(0, np.pi)
        reach = a * np.abs(np.array([np.cos(th), np.sin(th)])) + 0.5
        p = rng.uniform(reach, BOX - reach)
        if pos:
            d = _segment_distance_np(p, th, np.array(pos), np.array(ang), a)
            if np.min(d) < 1.0 - max_overlap:
                continue
        pos.append(p)
        ang.append(th)
    pos, ang = np.array(pos), np.array(ang)

    # slide every other rod towards its nearest neighbour until they overlap by
    # max_overlap / 2 (if that makes no deeper overlap elsewhere): a touching packing
    target = 1.0 - 0.5 * max_overlap
    for i in range(0, n, 2):
        d = _segment_distance_np(pos[i], ang[i], pos, ang, a)
        d[i] = np.inf
        j = int(np.argmin(d))
        step = (pos[j] - pos[i]) / np.linalg.norm(pos[j] - pos[i])
        lo, hi = 0.0, float(d[j])
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            dm = _segment_distance_np(pos[i] + mid * step, ang[i], pos[j:j + 1], ang[j:j + 1], a)[0]
            lo, hi = (mid, hi) if dm > target else (lo, mid)
        moved = pos[i] + lo * step
        others = _segment_distance_np(moved, ang[i], pos, ang, a)
        others[i] = np.inf
        if np.min(others) > 1.0 - max_overlap:
            pos[i] = moved
    return pos, ang


def make(capacity=0, seed=0):
    pos, ang = random_packing(seed=seed)
    return prepare_configuration(SCENE.replace(neighbor_capacity=capacity), pos, ang, walls=WALLS,
                                 extent=BOX + 2.0)


def listed_pairs(model, contacts):
    """Set of (i, j) in the list, j < N grains and N + w walls."""
    nbr = np.asarray(contacts.neighbors)
    empty = model.n_slots + model.n_walls
    return {(i, int(j)) for i in range(nbr.shape[0]) for j in nbr[i] if j < empty}


def brute_pairs(model, params, grains, skin=SKIN):
    """All grain pairs (once, ``i < j``: the list is a half list) and grain-wall pairs
    within ``R_i + R_j + skin``."""
    n = model.n_slots
    grains_pairs = np.asarray(brute_force_pairs(grains, skin))
    out = {(i, j) for i, j in zip(*np.nonzero(grains_pairs)) if i < j}
    gb, wb = grain_bodies(grains), wall_bodies(params)
    d = np.asarray(segment_distance(Body(*(f[:, None] for f in gb)), Body(*(f[None, :] for f in wb))))
    cut = np.asarray(grains.radius)[:, None] + np.asarray(params.wall_r)[None, :] + skin
    out |= {(i, n + w) for i, w in zip(*np.nonzero(d < cut))}
    return out


def all_pairs_forces(model, params, grains):
    """Forces with every pair (once, in the lower row) and every wall listed (the
    brute-force reference)."""
    n, nw = model.n_slots, model.n_walls
    big = model.with_capacity(capacity=n - 1 + nw)
    rows = [[j for j in range(i + 1, n + nw)] + [n + nw] * i for i in range(n)]
    from jaxdem.engine.neighbors import empty_contacts, mirror_table
    nbr = jnp.asarray(rows, jnp.int32)
    c = empty_contacts(big, grains.position.dtype).replace(neighbors=nbr,
                                                           mirror=mirror_table(big, nbr)[0])
    return system_forces(big, params, grains, c)


def test_neighbour_list_equals_brute_force_on_random_packings():
    for seed in (0, 1):
        sim = make(capacity=64, seed=seed)
        model, params, state = sim
        assert not bool(state.contacts.overflow)
        got = listed_pairs(model, state.contacts)
        want = brute_pairs(model, params, state.grains)
        assert got == want
        assert len(want) > model.n_slots  # dense: several neighbours each
        # the list is a half list: each grain pair once, in the row of the lower index
        assert all(i < j and (j, i) not in got for i, j in got if j < model.n_slots)
        # forces from the list equal the all-pairs forces, and there are contacts
        f_list = system_forces(model, params, state.grains, state.contacts)
        f_all = all_pairs_forces(model, params, state.grains)
        np.testing.assert_allclose(np.asarray(f_list.force), np.asarray(f_all.force), rtol=1e-12,
                                   atol=1e-18)
        np.testing.assert_allclose(np.asarray(f_list.torque), np.asarray(f_all.torque), rtol=1e-12,
                                   atol=1e-18)
        contact = np.asarray(f_list.touching)
        assert np.sum(contact > 0) > 0


STEPS = 50


_build = jax.jit(neighbors.build, static_argnums=0)


def test_first_list_cut_to_size_equals_a_build_at_that_size():
    """prepare_configuration measures the list with one build and cuts it to the
    measured size on the host (no second compilation): every array of it equals a
    build at that size, bit for bit, and a cut that would drop neighbours is refused."""
    from jaxdem.protocol.model import _initial_state, default_capacity
    for seed in (0, 1):
        sim = make(seed=seed)
        m, g = sim.model, sim.state.grains
        assert m.capacity < default_capacity(SCENE)  # the list was cut, not built again
        fresh = _build(m, sim.params, g, _initial_state(m, g, 0, g.position.dtype).contacts)
        for name in fresh.__dataclass_fields__:
            a, b = np.asarray(getattr(fresh, name)), np.asarray(getattr(sim.state.contacts, name))
            assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), name
        wide = m.with_capacity(capacity=m.capacity + 5)
        built = _build(wide, sim.params, g, _initial_state(wide, g, 0, g.position.dtype).contacts)
        assert neighbors.resized(wide, built, m).pairs.shape == fresh.pairs.shape
        too_narrow = m.with_capacity(capacity=int(fresh.max_neighbors) - 1)
        try:
            neighbors.resized(wide, built, too_narrow)
        except ValueError as err:
            assert "drops neighbours" in str(err)
        else:
            raise AssertionError("a cut below the fullest row was accepted")


def test_overflow_is_detected_reallocated_and_rerun():
    """A list of capacity 2 overflows at a rebuild; the runner grows it, re-runs the
    chunk from its start, and ends exactly where a run with a large list ends."""
    sim = make(capacity=64)
    c = sim.state.contacts
    # the same scene with room for 2 neighbours, rebuilt at its first step
    sim = sim._replace(model=sim.model.with_capacity(capacity=2), state=sim.state.replace(
        contacts=c.replace(neighbors=c.neighbors[:, :2], pair_spring=c.pair_spring[:, :2],
                           pair_energy=c.pair_energy[:, :2], pair_load=c.pair_load[:, :2],
                           mirror=jnp.full_like(c.mirror[:, :2], 2 * c.mirror.shape[0]),
                           reference_ends=jnp.full_like(c.reference_ends, 1e9))))
    r = Runner.from_simulation(sim, chunk_steps=STEPS)
    r.advance(STEPS)
    assert r.reallocations > 0
    assert r.model.capacity >= int(np.asarray(r.state.contacts.max_neighbors)[0]) > 2
    ref = Runner.from_simulation(make(capacity=64), chunk_steps=STEPS)
    ref.advance(STEPS)
    assert ref.reallocations == 0
    a, b = index(r.state, 0), index(ref.state, 0)
    for name in ("position", "angle", "velocity", "angular_velocity"):
        np.testing.assert_allclose(np.asarray(getattr(a.grains, name)),
                                   np.asarray(getattr(b.grains, name)), rtol=1e-10, atol=1e-13)
    # after re-allocation the list again equals the brute-force pairs, and the forces
    # equal the all-pairs forces
    model, params = r.model, index(r.params, 0)
    from jaxdem.engine.neighbors import build
    fresh = jax.jit(build, static_argnums=0)(model, params, a.grains, a.contacts)
    assert not bool(fresh.overflow)
    assert listed_pairs(model, fresh) == brute_pairs(model, params, a.grains)
    fa = system_forces(model, params, a.grains, fresh)
    fb = all_pairs_forces(model, params, a.grains)
    np.testing.assert_allclose(np.asarray(fa.force), np.asarray(fb.force), rtol=1e-12, atol=1e-18)


def test_overflowing_initial_list_gives_the_same_run():
    small = make(capacity=2)
    assert bool(small.state.contacts.overflow)
    r = Runner.from_simulation(small, chunk_steps=STEPS)
    r.advance(STEPS)
    assert r.reallocations > 0
    ref = Runner.from_simulation(make(capacity=64), chunk_steps=STEPS)
    ref.advance(STEPS)
    np.testing.assert_allclose(np.asarray(r.state.grains.position),
                               np.asarray(ref.state.grains.position), rtol=1e-10, atol=1e-13)


def test_cell_overflow_is_detected_and_reallocated():
    sim = make(capacity=64)
    model = sim.model.with_capacity(cell_capacity=1)
    c = sim.state.contacts
    sim = sim._replace(model=model, state=sim.state.replace(contacts=c.replace(
        reference_ends=jnp.full_like(c.reference_ends, 1e9))))  # rebuild at the first step
    r = Runner.from_simulation(sim, chunk_steps=STEPS)
    r.advance(STEPS)
    assert r.reallocations > 0 and r.model.cell_capacity > 1
    ref = Runner.from_simulation(make(capacity=64), chunk_steps=STEPS)
    ref.advance(STEPS)
    np.testing.assert_allclose(np.asarray(r.state.grains.position), np.asarray(ref.state.grains.position),
                               rtol=1e-10, atol=1e-13)


def test_springs_follow_the_neighbour_across_a_rebuild():
    """A rebuild reorders the list; each spring, cohesive load and energy (NaN: unknown)
    must stay with its (i, j) pair."""
    sim = make(capacity=64)
    model, params, state = sim
    rng = np.random.default_rng(3)
    c = state.contacts
    listed = np.asarray(c.neighbors < model.n_slots + model.n_walls)
    springs = rng.normal(size=c.pair_spring.shape) * listed[..., None]
    loads = rng.normal(size=c.pair_load.shape) * listed[..., None]
    # cohesive energies: known (negative) or NaN (a pair new to the list)
    energies = np.where(rng.random(c.pair_energy.shape) < 0.3, np.nan,
                        -rng.random(c.pair_energy.shape))
    energies = np.where(listed, energies, np.nan)
    c = c.replace(pair_spring=jnp.asarray(springs), pair_load=jnp.asarray(loads),
                  pair_energy=jnp.asarray(energies))
    # reverse the order of each row's live entries, then rebuild
    nbr = np.asarray(c.neighbors)
    rev_n, rev_s, rev_l, rev_e = nbr.copy(), springs.copy(), loads.copy(), energies.copy()
    empty = model.n_slots + model.n_walls
    for i in range(nbr.shape[0]):
        live = np.flatnonzero(nbr[i] < empty)
        rev_n[i, live], rev_s[i, live] = nbr[i, live[::-1]], springs[i, live[::-1]]
        rev_l[i, live], rev_e[i, live] = loads[i, live[::-1]], energies[i, live[::-1]]
    shuffled = c.replace(neighbors=jnp.asarray(rev_n), pair_spring=jnp.asarray(rev_s),
                         pair_load=jnp.asarray(rev_l), pair_energy=jnp.asarray(rev_e))
    from jaxdem.engine.neighbors import build
    fresh = jax.jit(build, static_argnums=0)(model, params, state.grains, shuffled)

    def by_pair(contacts):
        n_, s_ = np.asarray(contacts.neighbors), np.asarray(contacts.pair_spring)
        l_, e_ = np.asarray(contacts.pair_load), np.asarray(contacts.pair_energy)
        # NaN as a string, so that an unknown energy compares equal to an unknown one
        return {(i, int(j)): (tuple(s_[i, k]), tuple(l_[i, k]), repr(float(e_[i, k])))
                for i in range(n_.shape[0]) for k, j in enumerate(n_[i]) if j < empty}

    assert by_pair(fresh) == by_pair(c)
    assert np.isnan(np.asarray(fresh.pair_energy)).any()  # unknown energies stayed unknown
    assert not np.array_equal(np.asarray(fresh.neighbors), rev_n)  # the order did change


def _primitives(jaxpr):
    return [e.primitive.name for e in jaxpr.eqns]


def _contains(jaxpr, name):
    """True if primitive ``name`` occurs anywhere inside ``jaxpr`` (sub-jaxprs included)."""
    for e in jaxpr.eqns:
        if e.primitive.name == name:
            return True
        for sub in jax.extend.core.jaxprs_in_params(e.params):
            if _contains(sub, name):
                return True
    return False


def test_batched_rebuild_is_a_real_cond_not_a_select():
    """In the scanned batched step (batch of 2) the rebuild sits behind a top-level
    ``cond`` of the scan body; the list build (its ``sort``) runs only inside it."""
    sims = [make(capacity=64, seed=s) for s in (0, 1)]
    sim = stack(sims)
    step = make_batched_step(sim.model)

    def chunk(params, state):
        return jax.lax.scan(lambda s, _: (step(params, s), None), state, None, length=3)[0]

    closed = jax.make_jaxpr(chunk)(sim.params, sim.state)
    scans = [e for e in closed.jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1
    body = scans[0].params["jaxpr"].jaxpr
    top = _primitives(body)
    assert "cond" in top
    # the build (argsort of cell ids) is inside a cond branch, never at the top level
    assert "sort" not in top
    conds = [e for e in body.eqns if e.primitive.name == "cond"]
    with_build = [e for e in conds if any(_contains(b.jaxpr, "sort") for b in e.params["branches"])]
    assert len(with_build) == 1
    branches = with_build[0].params["branches"]
    assert sum(_contains(b.jaxpr, "sort") for b in branches) == 1  # the other branch keeps the list
    # and the predicate is one scalar for the whole batch (not a per-scene select)
    pred = with_build[0].invars[0]
    assert pred.aval.shape == ()


def test_needs_rebuild_when_an_end_moves_half_the_skin():
    from jaxdem.engine.neighbors import needs_rebuild
    sim = make(capacity=64)
    g, c = sim.state.grains, sim.state.contacts
    assert not bool(needs_rebuild(g, c, SKIN))
    # rotating grain 0 about its centre moves its ends by a * dtheta
    a = SCENE.half_length
    for dth, expected in ((0.49 * SKIN / a, False), (0.51 * SKIN / a, True)):
        moved = g.replace(angle=g.angle.at[0].add(dth))
        ends_move = 2 * a * math.sin(dth / 2)
        assert (ends_move > SKIN / 2) == expected
        assert bool(needs_rebuild(moved, c, SKIN)) == expected


def test_stable_order_is_a_stable_argsort():
    """The list build's sorts (cell table, mirror table) give ``argsort(stable=True)``'s
    permutation: for small keys by one sort of ``key * size + index``, for keys too large
    for int32 by the wider or the two-array form."""
    rng = np.random.default_rng(5)
    for size, bound in ((7000, 1000), (1, 0), (50, 3), (3000, 2 ** 20)):
        keys = jnp.asarray(rng.integers(0, bound + 1, size), jnp.int32)
        got = jax.jit(neighbors.stable_order, static_argnums=1)(keys, bound)
        np.testing.assert_array_equal(np.asarray(got), np.argsort(np.asarray(keys), kind="stable"))

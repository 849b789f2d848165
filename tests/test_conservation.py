"""What the contact laws must conserve (issue 11), checked against exact laws (float64).

- Momentum and angular momentum of an isolated cohesive, frictional, damped
  cluster: exact up to round-off, across slot-type changes (the half list gives
  each contact one record, seen by both bodies).
- Energy of undamped, frictionless impacts on a cohesive floor and on a cohesive
  rod: the cohesive pair force derives from a potential and the crossing of its
  ramp within a step is made up by an impulse (:mod:`jaxdem.engine.cohesion`), so the
  energy error per event falls with ``dt`` (measured, 50 events each, Bo_g = 1e4,
  impact 1 m/s, ``cohesion_sharing = "contact"``)::

      dt        floor: mean |dE| / E_impact   rod: mean |dE| / E_impact
      t_c/20    1.7e-3                        1.8e-3
      t_c/50    4.9e-5                        6.7e-5
      t_c/100   1.6e-5                        2.2e-5
      (orders 2.9 and 2.7; before, on the floor: +2.25, +1.34, +0.26 x E_impact)

- A quasi-static loop of a rod in its two end gaps does no work.
- The tangential spring gives back what it took over a press-and-slide loop
  (``"conservative"``), where the elongation spring gains a share set by hand.

Internal units: lengths in widths, time in s, mass in kg.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem import Runner, Scene, Wall, prepare_configuration
from jaxdem.engine.forces import list_forces, system_forces
from jaxdem.protocol.model import dynamic_overlap, grain_constants, prepare_deposition
from jaxdem.run.runner import index

BASE = Scene(dtype="float64", aspect_ratio=3.0)
W = BASE.width
K = BASE.k_n * math.sqrt(W)
G = BASE.gravity / W
MASS, INERTIA, TIP = grain_constants(BASE)
A = BASE.half_length
CHUNK = 500


def _touching_slots_fn(model, params, state):
    c = list_forces(model, params, state.grains, state.contacts)
    return c.touching


_touching_slots = jax.jit(_touching_slots_fn, static_argnums=0)


def _energies_fn(model, params, state):
    """Per row: kinetic + gravity of grain i, Hertz and cohesion potentials of its entries."""
    g = state.grains
    c = list_forces(model, params, g, state.contacts)
    d = jnp.where(c.overlap > 0, c.overlap, 0.0)
    e = (0.5 * g.mass * jnp.sum(g.velocity**2, 1) + 0.5 * g.inertia * g.angular_velocity**2
         + jnp.sum(0.4 * params.k_n * d**2.5, axis=(1, 2)))
    if model.gravity:
        e = e + g.mass * params.gravity * g.position[:, 1]
    if c.cohesion is not None:
        e = e + jnp.sum(c.cohesion.energy, axis=1)
    return e


_energies = jax.jit(_energies_fn, static_argnums=0)


def momenta(g):
    m, r, v = np.asarray(g.mass), np.asarray(g.position), np.asarray(g.velocity)
    inertia, om = np.asarray(g.inertia), np.asarray(g.angular_velocity)
    p = np.sum(m[:, None] * v, axis=0)
    lz = m * (r[:, 0] * v[:, 1] - r[:, 1] * v[:, 0]) + inertia * om
    return p, np.sum(lz), np.sum(m * np.hypot(v[:, 0], v[:, 1])), np.sum(np.abs(lz))


# ------------------------------------------------------------------ 1. momentum
@pytest.mark.slow
def test_cohesive_cluster_conserves_momentum_across_slot_changes():
    """30 rods in a brick lattice, touching end to end and side by side, Bo_g = 1e3,
    friction and damping on, no walls, no gravity: 100,000 steps. Contacts change
    slot type (vertex-vertex, vertex-edge, sliding past ends) as the cluster
    jiggles. Before the half list, momentum drifted by 180 % of sum |p| here."""
    scene = BASE.replace(bond_number=1e3)
    rng = np.random.default_rng(0)
    n = 30
    pos = np.array([[3.0 * (i % 6) + 1.5 * ((i // 6) % 2), 1.0 * (i // 6)] for i in range(n)]) + 20
    sim = prepare_configuration(scene, pos, rng.uniform(-2e-3, 2e-3, n),
                                velocity=rng.normal(size=(n, 2)) * 0.05,
                                angular_velocity=rng.normal(size=n) * 2.0, gravity=False,
                                extent=60.0)
    r = Runner.from_simulation(sim, chunk_steps=2000)
    p0, l0, sp, sl = momenta(sim.state.grains)
    prev = np.asarray(_touching_slots(r.model, index(r.params, 0), index(r.state, 0)))
    changes = 0
    worst_p = worst_l = 0.0
    for _ in range(50):
        r.advance(2000)
        s = index(r.state, 0)
        now = np.asarray(_touching_slots(r.model, index(r.params, 0), s))
        # an entry that touched before and after with another set of slots
        same_entry = prev.any(-1) & now.any(-1)
        changes += int(np.sum(same_entry & np.any(prev != now, axis=-1)))
        prev = now
        p, lz, _, _ = momenta(s.grains)
        worst_p = max(worst_p, float(np.max(np.abs(p - p0))) / sp)
        worst_l = max(worst_l, abs(lz - l0) / sl)
    print(f"\n[measured] cluster, 1e5 steps: momentum {worst_p:.1e}, angular {worst_l:.1e} "
          f"(relative), {changes} slot changes, {int(s.contacts.rebuilds)} rebuilds")
    assert changes >= 5
    assert worst_p < 1e-10
    assert worst_l < 1e-10


# ------------------------------------------------------------------ 2. energy
def _impacts(frac, target, bond=1e4, mu=0.0, n=50, seed=0, v0=1.0):
    """``n`` undamped rods hitting ``target`` ("floor": a cohesive wall; "rod": a
    free rod of the same shape, head on with tilts) at ``v0`` [m/s] relative speed,
    at random phases (gaps 0.05-0.3 w, tilts +-0.02 rad), ``dt = t_c / frac``. At
    1 m/s every rod leaves the well again (its depth is F_c d_c = m g w per contact point).

    Returns ``(dE / E_impact per event, max over time of that, steps)``.
    """
    scene = BASE.replace(bond_number=bond, gamma_t=0.0, mu=mu)
    rng = np.random.default_rng(seed)
    gap = rng.uniform(0.05, 0.3, n)
    tilt = rng.uniform(-0.02, 0.02, n)
    x = 10.0 + 8.0 * np.arange(n)
    y = 0.5 + gap + A * np.abs(np.sin(tilt)) + 2.0
    v = v0 / W
    if target == "floor":
        pos, ang = np.stack([x, y], 1), tilt
        vel = np.zeros((n, 2))
        vel[:, 1] = -v0
        walls = [Wall((-10.0, 1.5), (8.0 * n + 20.0, 1.5), 0.5, True)]
        m_red, gravity = TIP, True
        impact = 0.5 * MASS * v * v + MASS * G * gap
    else:
        lower = np.stack([x, y - 1.0 - gap - 2.0 * A * np.abs(np.sin(tilt))], 1)
        pos = np.concatenate([np.stack([x, y], 1), lower])
        ang = np.concatenate([tilt, -tilt])
        vel = np.zeros((2 * n, 2))
        vel[:n, 1], vel[n:, 1] = -0.5 * v0, 0.5 * v0
        walls, m_red, gravity = [], 0.5 * TIP, False
        impact = 0.25 * MASS * v * v * np.ones(n)
    # the contact time as jaxdem's default dt sees it: the impact, or the oscillation
    # at the deepest overlap (impact with cohesion engaged at once), if shorter
    impact_time = 2.94 * (1.25 * m_red / K) ** 0.4 * v**-0.2
    deepest = dynamic_overlap(K, (bond + 1.0) * MASS * G, m_red, v)
    t_c = min(impact_time, 2 * math.pi * math.sqrt(m_red / (1.5 * K * math.sqrt(deepest))))
    dt = t_c / frac
    sim = prepare_configuration(scene, pos, ang, velocity=vel, walls=walls, dt=dt,
                                gravity=gravity, extent=8.0 * n + 30.0)
    r = Runner.from_simulation(sim, chunk_steps=CHUNK)

    def per_event():
        e = np.asarray(_energies(r.model, index(r.params, 0), index(r.state, 0)))
        return e if target == "floor" else e[:n] + e[n:]

    e0 = per_event()
    steps = int(math.ceil((0.35 / v + 20 * t_c) / dt / CHUNK)) * CHUNK
    highest = np.full(n, -np.inf)
    for _ in range(4):
        r.advance(steps // 4 if steps // 4 % CHUNK == 0 else steps)
        highest = np.maximum(highest, (per_event() - e0) / impact)
        if steps // 4 % CHUNK:
            break
    return (per_event() - e0) / impact, highest


@pytest.mark.slow
@pytest.mark.parametrize("target", ["floor", "rod"])
def test_cohesive_impacts_keep_energy_and_converge(target):
    errors = {frac: float(np.mean(np.abs(_impacts(frac, target)[0]))) for frac in (20, 50, 100)}
    order = math.log(errors[20] / errors[100]) / math.log(5.0)
    print(f"\n[measured] {target}: mean |dE|/E_impact " +
          ", ".join(f"t_c/{f}: {e:.2e}" for f, e in errors.items()) + f"; order {order:.2f}")
    assert errors[20] < 1e-2  # the default dt is t_c / 20
    assert order >= 1.5


@pytest.mark.slow
def test_cohesive_impacts_with_friction_never_gain_energy():
    _, highest = _impacts(20, "floor", mu=0.5)
    print(f"\n[measured] floor with friction: largest gain {np.max(highest):.2e} E_impact")
    assert np.max(highest) < 1e-2


# ------------------------------------------------------------------ 3. loop
def test_quasi_static_loop_in_the_end_gaps_does_no_work():
    """A rod above a cohesive floor, moved round a rectangle in (gap of end 0, gap
    of end 1) = (0.2 .. 1.5 d_c) x (0.2 .. 0.6 d_c): end 0 leaves the range on the
    way. Work of the contact forces (midpoint rule, 2000 steps a side) is zero: the
    cohesive force derives from one potential (renormalised shares did -0.35 F_c d_c)."""
    scene = BASE.replace(bond_number=1e4, gamma_t=0.0, mu=0.0)
    d_c = scene.cohesion_range
    floor = Wall((-50.0, -0.5), (50.0, -0.5), 0.5, True)
    sim = prepare_configuration(scene, [[0.0, 0.5 + 0.3 * d_c]], [0.0], walls=[floor],
                                gravity=False, extent=40.0)
    model, params, state = sim.model, sim.params, sim.state
    forces = jax.jit(lambda g: system_forces(model, params, g, state.contacts)[:2])

    def config(g0, g1):
        # ends at x = -a, +a with lowest points g0, g1 above the floor's face
        angle = math.asin((g1 - g0) / (2 * A))
        return np.array([0.0, 0.5 + 0.5 * (g0 + g1)]), angle

    corners = [(0.2, 0.2), (1.5, 0.2), (1.5, 0.6), (0.2, 0.6), (0.2, 0.2)]
    work = 0.0
    for (a0, a1), (b0, b1) in zip(corners[:-1], corners[1:]):
        s = np.linspace(0.0, 1.0, 2001)
        path = [config(d_c * (a0 + (b0 - a0) * t), d_c * (a1 + (b1 - a1) * t)) for t in s]
        for (p0, t0), (p1, t1) in zip(path[:-1], path[1:]):
            mid = state.grains.replace(position=jnp.asarray([0.5 * (p0 + p1)]),
                                       angle=jnp.asarray([0.5 * (t0 + t1)]))
            f, torque = forces(mid)
            work += float(f[0, 0]) * (p1[0] - p0[0]) + float(f[0, 1]) * (p1[1] - p0[1]) \
                + float(torque[0]) * (t1 - t0)
    f_c = scene.bond_number * MASS * G
    print(f"\n[measured] loop work {work / (f_c * d_c):.2e} F_c d_c")
    assert abs(work) < 1e-6 * f_c * d_c


# ------------------------------------------------------------------ 4. friction across slots
def test_sliding_through_the_aligned_position_keeps_the_friction():
    """A rod sliding (0.1 m/s) along a fixed rod of the same length under gravity
    passes the aligned position, where the contact moves from a vertex of one rod
    to a vertex of the other (slot 0 -> 2): the sliding friction ``mu m g`` stays
    continuous (before: it fell to 0.004 mu m g in one step)."""
    scene = BASE.replace(gamma_t=0.0)
    support = Wall((10.0 - A, 0.0), (10.0 + A, 0.0), 0.5, False)
    delta = (MASS * G / (2 * K)) ** (2.0 / 3.0)
    sim = prepare_configuration(scene, [[10.0 - 0.004, 1.0 - delta]], [0.0],
                                velocity=[[0.1, 0.0]], walls=[support], extent=30.0)
    r = Runner.from_simulation(sim, chunk_steps=1)
    friction, offset = [], []
    for _ in range(600):
        r.advance(1)
        g = index(r.state, 0).grains
        friction.append(float(g.acceleration[0, 0]) * MASS)
        offset.append(float(g.position[0, 0]) - 10.0)
    friction, offset = np.array(friction), np.array(offset)
    cap = scene.mu * MASS * G
    crossed = np.nonzero(np.diff(np.sign(offset)))[0]
    assert crossed.size == 1, "the rod did not slide through the aligned position"
    jump = np.max(np.abs(np.diff(friction))) / cap
    print(f"\n[measured] friction through the aligned position: {friction.min() / cap:.3f}.."
          f"{friction.max() / cap:.3f} mu m g, largest jump {jump:.1e}")
    assert np.all(friction < 0)  # against the motion
    assert jump < 1e-2


# ------------------------------------------------------------------ 5. soft and sticky
def test_soft_sticky_deposition_runs_without_blow_up():
    """``k_n = 1`` at Bo_g = 1e4 (d = 5): cohesion engaged at once drives contacts
    1.84x deeper than their static overlap; the time step and the blow-up limit
    follow that dynamic overlap (it blew up at step 1637)."""
    scene = Scene(aspect_ratio=5, bond_number=1e4, k_n=1, n_grains=8, box_width_factor=3.0,
                  max_relax_time=0.02, chunk_steps=2000)
    with pytest.warns(RuntimeWarning, match="^k_n: the deepest expected overlap"):
        sim = prepare_deposition(scene)
    runner = Runner.from_simulation(sim, chunk_steps=scene.chunk_steps)
    runner.run_deposition()
    state = index(runner.state, 0)
    assert int(state.feed.inserted) == 8 and int(state.error) == 0
    assert np.all(np.isfinite(np.asarray(state.grains.position)))


# ------------------------------------------------------------------ 6. relaxed means static
def test_a_grain_still_falling_is_not_relaxed():
    """A quiet pile and a slow feed: the last grain is inserted high above it. The
    kinetic energy is far below the threshold at that step, but the pile is not
    relaxed until the grain has landed."""
    scene = Scene(aspect_ratio=2.0, n_grains=3, k_n=2.0, gamma_t=2000.0, box_width_factor=3.0,
                  insertion="surface", drop_height=3.0, feed_rate=20.0, dtype="float64",
                  relax_threshold=0.5, max_relax_time=0.3, chunk_steps=200)
    sim = prepare_deposition(scene)
    runner = Runner.from_simulation(sim, chunk_steps=scene.chunk_steps)
    landed_at = None
    while not bool(np.all(np.asarray(runner.state.feed.done))):
        runner.advance(scene.chunk_steps)
        s = index(runner.state, 0)
        if int(s.feed.inserted) == 3 and landed_at is None and int(s.touching[2]) > 0:
            landed_at = int(s.step)
        if bool(s.feed.relaxed):
            break
    s = index(runner.state, 0)
    assert bool(s.feed.relaxed)
    assert landed_at is not None and int(s.touching[2]) > 0
    # relaxation is declared only once the last grain touches something
    assert int(s.step) >= landed_at - scene.chunk_steps
    assert int(s.step) - int(s.feed.feed_end_step) > 10


@pytest.mark.parametrize("law", ["conservative", "elongation"])
def test_a_press_and_slide_loop_of_the_tangential_spring(law):
    """One contact point, no damping, no slip: slide by ``u`` at the overlap ``delta_1``,
    press to ``delta_2`` with the spring stretched, slide back by ``u``, release.

    The ``"elongation"`` spring (``dxi/dt = v_t``) ends unstretched, back where it
    started, having done the work ``k_t u^2 (sqrt(delta_2) - sqrt(delta_1)) / 2 > 0`` on
    the body (by hand): it gives back more than it took, the energy a strongly cohesive
    pile at the paper's contact gained from it (``benchmarks/ringing_probe.py``). The
    ``"conservative"`` spring (energy ``k_t s^2 / 2``, ``s = delta^(1/4) xi``) balances
    the work it did with the energy it still stores, and gains nothing."""
    from jaxdem.engine.contact import tangential_force

    k_t, dt, u, n = 0.1 * K, 1e-6, 1e-4, 20000
    lo, hi = 2e-3, 4e-3
    v = u / (n * dt)
    big = 1e9  # normal force and mu: the Coulomb cap never acts

    def leg(spring, speeds, overlaps):
        def one(s, x):
            f, s = tangential_force(s, x[0], x[1], big, 1.0, k_t, 0.0, big, dt, law)
            return s, f * x[0] * dt  # force on the body times its tangential displacement
        spring, work = jax.lax.scan(one, spring, jnp.stack([speeds, overlaps], -1))
        return spring, float(jnp.sum(work))

    ones, still = jnp.ones(n), jnp.zeros(200)
    spring, w1 = leg(jnp.asarray(0.0), v * ones, lo * ones)
    spring, _ = leg(spring, still, jnp.linspace(lo, hi, 200))
    spring, w2 = leg(spring, -v * ones, hi * ones)
    spring, _ = leg(spring, still, jnp.linspace(hi, lo, 200))
    work = w1 + w2
    taken = 0.5 * k_t * math.sqrt(lo) * u**2  # the work of the first leg, by hand
    assert w1 == pytest.approx(-taken, rel=1e-3)
    if law == "elongation":
        assert float(spring) == pytest.approx(0.0, abs=1e-12)
        assert work == pytest.approx(taken * (math.sqrt(hi / lo) - 1.0), rel=1e-2)
    else:
        stored = 0.5 * k_t * float(spring) ** 2
        assert abs(work + stored) < 1e-3 * taken, (work, stored, taken)  # quadrature: ~1/n
        assert work <= 0.0

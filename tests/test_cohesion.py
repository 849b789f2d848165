"""The cohesion switch (:mod:`jaxdem.engine.cohesion`) must not drive a vibrating contact.

Two rods lying end on end over half a width (``cohesion_sharing = "contact"``:
two live slots of one lobe, whose weights change with the configuration) are
released at rest from a shallow overlap, cohesive (Bo_g = 1e3), frictional and
damped (``gamma_t`` ten times the default), with no gravity or walls. The weights
make the switch's ``dE`` swing both ways every period; its impulse could give a
gain but take a loss only as far as the normal motion allowed, so the pair rang
at the contact frequency for ever (measured before the switch kept its debt,
float64, 20,000 steps of ``t_c / 20``)::

                                  before            after
    largest net force at the end  17 m g            1e-3 m g
    energy rise, last 10,000 steps 0.092 F_c d_c    3e-6 F_c d_c

(energy: kinetic + Hertz, with the slot weights, + cohesive, sampled every 100
steps; a rise is the excess over the lowest value seen before.)

The deposition of the issue (40 rods, d = 2, Bo_g = 1e3, quench x3) kept one
grain ringing at about 52 m g and ran out of time; it now ends relaxed.

Internal units: lengths in widths, time in s, mass in kg.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem import Runner, Scene, prepare_configuration
from jaxdem.engine.forces import list_forces
from jaxdem.engine.geometry import Body, pair_weights, slot_geometry
from jaxdem.protocol.model import prepare_deposition
from jaxdem.engine.neighbors import all_bodies
from jaxdem.run.runner import index
from jaxdem.run.sweep import load_sweep

SCENE = Scene(dtype="float64", aspect_ratio=3.0, bond_number=1e3, cohesion_sharing="contact",
              gamma_t=1e3)
CHUNK = 100
TINY = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sweeps",
                    "tiny.toml")


def _energy_fn(model, params, state):
    """Kinetic + Hertz (with the slot weights) + cohesive energy [kg w^2/s^2]."""
    g = state.grains
    c = list_forces(model, params, g, state.contacts)
    bodies = all_bodies(g, params)
    j = jnp.minimum(state.contacts.neighbors, model.n_slots + model.n_walls - 1)
    bi = Body(*(f[:model.n_slots, None] for f in bodies))
    bj = Body(*(f[j] for f in bodies))
    weights = pair_weights(slot_geometry(bi, bj), params.cohesion_range, bi.r + bj.r)
    d = jnp.where(c.overlap > 0, c.overlap, 0.0)
    kinetic = jnp.sum(0.5 * g.mass * jnp.sum(g.velocity**2, 1) + 0.5 * g.inertia * g.angular_velocity**2)
    elastic = jnp.sum(weights * 0.4 * params.k_n * d**2.5)
    cohesive = jnp.sum(jnp.where(jnp.isfinite(c.cohesion.energy), c.cohesion.energy, 0.0))
    return kinetic + elastic + cohesive


_energy = jax.jit(_energy_fn, static_argnums=0)


def test_a_vibrating_cohesive_contact_comes_to_rest():
    a = SCENE.half_length
    lobe, tilt, overlap = 0.5, 1e-4, 2e-4  # [w], [rad], [w]: static overlap ~4e-4 w
    pos = [[10.0, 10.0], [10.0 + 2 * a - lobe, 11.0 - overlap + (a - 0.5 * lobe) * tilt]]
    sim = prepare_configuration(SCENE, pos, [0.0, tilt], gravity=False, extent=30.0)
    runner = Runner.from_simulation(sim, chunk_steps=CHUNK)
    model, params = runner.model, index(runner.params, 0)
    energy = []
    for _ in range(20_000 // CHUNK):
        runner.advance(CHUNK)
        energy.append(float(_energy(model, params, index(runner.state, 0))))
    state = index(runner.state, 0)
    mass, g = float(state.grains.mass[0]), float(params.gravity)
    well = SCENE.bond_number * mass * g * float(params.cohesion_range)  # F_c d_c
    late = np.array(energy[len(energy) // 2:])
    rise = float(np.max(late - np.minimum.accumulate(late))) / well
    residual = float(state.force_residual) / g  # no gravity: |F| / m, in g
    print(f"\n[measured] net force {residual:.1e} m g, energy rise (last 10,000 steps) "
          f"{rise:.1e} F_c d_c")
    assert residual < 1e-2
    assert rise < 1e-3


@pytest.mark.slow
def test_the_cohesive_deposition_of_the_issue_ends_relaxed():
    """40 rods, d = 2, Bo_g = 1e3, dropped (fall insertion), quench x3 at 1e-2 of the
    peak kinetic energy: it ran out of time with one grain at 59 m g; now relaxed."""
    sw = load_sweep(TINY)
    scene = sw.scenes[1].replace(max_relax_time=0.15, quench_damping=3.0, quench_threshold=1e-2,
                                 insertion="fall", drop_height=2.0, dtype="float64")
    assert scene.bond_number == 1e3 and scene.aspect_ratio == 2.0
    with pytest.warns(RuntimeWarning, match="^k_n: the deepest expected overlap"):
        sim = prepare_deposition(scene)
    runner = Runner.from_simulation(sim, chunk_steps=scene.chunk_steps)
    runner.run_deposition()
    state = index(runner.state, 0)
    print(f"\n[measured] ended at step {int(state.step)}, relaxed {bool(state.feed.relaxed)}, net force "
          f"{float(state.force_residual):.1e} m g")
    assert bool(state.feed.relaxed)
    assert float(state.force_residual) < 1e-2

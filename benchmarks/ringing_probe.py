"""Why does a strongly cohesive pile at the paper's contact keep ringing?

The 40-rod scene of ``cohesive_relaxation.py`` (d = 10, Bo_g = 1e4, the paper's
contact, cohesive walls) is deposited without any quench until ``--after`` seconds
after every grain has landed; from that one state the run goes on for ``--window``
seconds in variants that each change one thing of the contact or the integration.
Every ``--every`` steps the probe records the kinetic energy and the mechanical
energy

    E = kinetic + m g y + Hertz (2/5 k_n delta^2.5, slot weights) + tangential springs
        (k_t sqrt(delta) xi^2 / 2 = k_t s^2 / 2, slot weights) + cohesive potential,

and the energy the cohesion switch still owes (``Contacts.pair_energy`` minus the
pair's potential). With only the dashpots and Coulomb slip acting, ``E`` can only
fall; a rise is energy put in by the integration or by a non-conservative law. The
table gives per variant the kinetic energy at the end over that at the start, the
rate at which ``E`` falls, and the sum of every rise of ``E`` between records (in
``m g w``: one grain lifted by one width). The deposition uses the elongation
spring (``--law``), the one found to pump energy; the variant ``conservative
spring`` goes on from the same state with the springs converted to ``s = delta^(1/4)
xi`` (the same forces at that instant).

    python benchmarks/ringing_probe.py [--seed 0] [--after 0.05] [--window 0.03]
    python benchmarks/ringing_probe.py --after 0.4 --window 0.05 \
        --variants "as is,conservative spring,dt / 2,k_t / 10"   # the README's table
    python benchmarks/ringing_probe.py --law conservative --after 0.4 --window 0.03 \
        --variants "no dashpots,no dashpots at dt / 2,no dashpots at dt / 4"
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem import Runner
from jaxdem.engine.forces import list_forces
from jaxdem.engine.geometry import Body, pair_weights, slot_geometry
from jaxdem.engine.neighbors import all_bodies
from jaxdem.protocol.model import prepare_deposition
from jaxdem.protocol.presets import preset_scene
from jaxdem.run.runner import index


def energies(model, params, state):
    """``(kinetic, gravitational, hertz, tangential, cohesive, owed)`` [kg w^2/s^2]."""
    g = state.grains
    act = g.active
    c = list_forces(model, params, g, state.contacts)
    bodies = all_bodies(g, params)
    n_all = model.n_slots + model.n_walls
    j = jnp.minimum(state.contacts.neighbors, n_all - 1)
    valid = state.contacts.neighbors < n_all
    bi = Body(*(f[:model.n_slots, None] for f in bodies))
    bj = Body(*(f[j] for f in bodies))
    reach = params.cohesion_range if model.cohesion else 0.0
    w = pair_weights(slot_geometry(bi, bj), reach, bi.r + bj.r)
    d = jnp.where((c.overlap > 0) & valid[..., None], c.overlap, 0.0)
    kinetic = jnp.sum(jnp.where(act, 0.5 * g.mass * jnp.sum(g.velocity**2, 1)
                                + 0.5 * g.inertia * g.angular_velocity**2, 0.0))
    grav = jnp.sum(jnp.where(act, g.mass * params.gravity * g.position[:, 1], 0.0))
    hertz = jnp.sum(w * 0.4 * params.k_n * d**2.5)
    stored = state.contacts.pair_spring
    if model.tangential_spring == "conservative":
        tang = jnp.sum(jnp.where(d > 0, w * 0.5 * params.k_t * stored**2, 0.0))
    else:
        tang = jnp.sum(w * 0.5 * params.k_t * jnp.sqrt(d) * stored**2)
    coh, owed = 0.0, 0.0
    if model.cohesion:
        e = jnp.where(valid & jnp.isfinite(c.cohesion.energy), c.cohesion.energy, 0.0)
        coh = jnp.sum(e)
        stored = state.contacts.pair_energy
        owed = jnp.sum(jnp.where(valid & jnp.isfinite(stored), stored, 0.0)) - coh
    return jnp.stack(jnp.asarray([kinetic, grav, hertz, tang, coh, owed]))


CONSERVATIVE = "conservative spring"  # the deposit's springs converted: s = delta^(1/4) xi
VARIANTS = {
    "as is": {},
    CONSERVATIVE: {},
    "dt / 2": {"dt": 0.5},
    "dt / 4": {"dt": 0.25},
    "mu = 0 (no friction)": {"mu": 0.0},
    "k_t / 10": {"k_t": 0.1},
    "gamma_t x 10": {"gamma_t": 10.0},
    "gamma_n x 10": {"gamma_n": 10.0},
    # without dashpots E may change only by Coulomb slip (a loss) and the integration
    # error; without friction too, only by the integration error (and any
    # non-conservative part of the slot weights)
    "no dashpots": {"gamma_n": 0.0, "gamma_t": 0.0},
    "no dashpots or friction": {"gamma_n": 0.0, "gamma_t": 0.0, "mu": 0.0},
    "no dashpots at dt / 2": {"gamma_n": 0.0, "gamma_t": 0.0, "dt": 0.5},
    "no dashpots at dt / 4": {"gamma_n": 0.0, "gamma_t": 0.0, "dt": 0.25},
}


def deposit(seed: int, after: float, law: str):
    """The pile ``after`` seconds after every grain landed, no quench (runner)."""
    scene = preset_scene("fast", aspect_ratio=10.0, bond_number=1e4, n_grains=40, seed=seed,
                         tangential_spring=law,
                         quench_damping=1.0, quench_local_damping=0.0, quench_after=0.0,
                         max_relax_time=2.0,
                         feed_rate=5000.0)  # the preset's feed when this was measured
    sim = prepare_deposition(scene)
    runner = Runner.from_simulation(sim, chunk_steps=5000)
    dt = float(np.asarray(runner.params.dt)[0])
    while int(np.asarray(runner.state.feed.landed_step)[0]) < 0:
        runner.advance(5000)
    landed = int(np.asarray(runner.state.feed.landed_step)[0])
    runner.advance(round(after / dt) - (int(runner.steps[0]) - landed))
    return runner, landed, dt


def converted(runner):
    """The runner's state and model with the elongation springs as conservative ones."""
    model = dataclasses.replace(runner.model, tangential_spring="conservative")
    state = runner.state
    over = jax.vmap(lambda p, s: list_forces(runner.model, p, s.grains, s.contacts).overlap)(
        runner.params, state)
    spring = state.contacts.pair_spring * jnp.where(over > 0, over, 0.0) ** 0.25
    return model, state.replace(contacts=state.contacts.replace(pair_spring=spring))


def continue_variant(runner0, factors, window, every, dt, name=""):
    """Records ``(n, 6)`` of :func:`energies` every ``every`` steps (at ``dt``) over
    ``window`` seconds from ``runner0``'s state, with the Params fields of ``factors``
    scaled; the wall time; the runner."""
    params = runner0.params
    model, state = runner0.model, runner0.state
    if name == CONSERVATIVE and model.tangential_spring == "elongation":
        model, state = converted(runner0)
    for field, f in factors.items():
        params = params.replace(**{field: getattr(params, field) * f})
    runner = Runner(model, params, state, chunk_steps=every)
    scale = factors.get("dt", 1.0)
    steps = round(window / (dt * scale))
    per = max(1, round(every / scale))
    fn = jax.jit(energies, static_argnums=0)
    out = [np.asarray(fn(runner.model, index(runner.params, 0), index(runner.state, 0)))]
    t0 = time.perf_counter()
    for _ in range(steps // per):
        runner.advance(per)
        out.append(np.asarray(fn(runner.model, index(runner.params, 0), index(runner.state, 0))))
    return np.array(out), time.perf_counter() - t0, runner


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--after", type=float, default=0.05, help="[s] after every grain landed")
    ap.add_argument("--window", type=float, default=0.03, help="[s] simulated per variant")
    ap.add_argument("--every", type=int, default=200, help="steps between records (at dt)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--law", default="elongation", choices=("elongation", "conservative"),
                    help="tangential spring of the deposition (Scene.tangential_spring)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    t0 = time.perf_counter()
    runner, landed, dt = deposit(args.seed, args.after, args.law)
    s = index(runner.state, 0)
    mg = float(s.grains.mass[0]) * float(np.asarray(runner.params.gravity)[0])
    print(f"seed {args.seed}, {args.law} spring: every grain landed at step {landed:,}; probe from step "
          f"{int(s.step):,} ({time.perf_counter() - t0:.0f} s); dt {dt:.3g} s; m g w = {mg:.3g}")
    print("| variant | KE start [m g w] | KE end / start | E falls by [m g w / s] | sum of rises of E [m g w] | "
          "largest rise [m g w] | owed at end [m g w] | wall [s] |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.variants.split(","):
        rec, wall, _ = continue_variant(runner, VARIANTS[name], args.window, args.every, dt, name)
        e = rec[:, :5].sum(1) + rec[:, 5]
        rises = np.clip(np.diff(e), 0.0, None)
        rate = (e[0] - e[-1]) / args.window
        print(f"| {name} | {rec[0, 0] / mg:.3g} | {rec[-1, 0] / rec[0, 0]:.3g} | {rate / mg:.3g} | "
              f"{rises.sum() / mg:.3g} | {rises.max() / mg:.3g} | {rec[-1, 5] / mg:.3g} | "
              f"{wall:.0f} |", flush=True)


if __name__ == "__main__":
    main()

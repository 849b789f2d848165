"""Where the time of one step goes: each part of the step timed alone, in a scan.

Two float64 scenes: a settled brick-stacked pile (``packings.py``, walls,
friction, optional cohesion) and a fast-preset deposition a few thousand steps
into its feed. Each part is jitted as ``lax.scan`` over ``--steps`` steps of a
function of the grains whose output is fed back as a negligible nudge (so XLA
cannot hoist it), and the parts are timed in rounds, interleaved, best of
``--repeats``. The cumulative force stages (gathers, + geometry, + weights, +
normal law, + springs, + cohesion terms) are the force pass cut at successive
points; differences between neighbouring stages are what each adds.

    python benchmarks/profile_step.py --scene pile --n 1000
    python benchmarks/profile_step.py --scene deposition --n 500 --bond 1e4
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxdem as jd  # noqa: E402
from jaxdem.engine import deposition, forces, geometry, integrators, pairs  # noqa: E402
from jaxdem.engine.cohesion import cohesion_impulse, switch_impulse  # noqa: E402
from jaxdem.engine.contact import hertz_normal_force, tangential_force  # noqa: E402
from jaxdem.engine.neighbors import build  # noqa: E402
from jaxdem.run.runner import index  # noqa: E402
from jaxdem.engine.step import _checks, force_residual, make_batched_step, make_step  # noqa: E402


def pile(n, d, bond):
    from packings import brick_packing
    from jaxdem.protocol.model import box_walls

    pos, angle, width = brick_packing(n, d)
    scene = jd.Scene(aspect_ratio=d, n_grains=n, dtype="float64", bond_number=bond)
    top = float(pos[:, 1].max()) + d + 5.0
    sim = jd.prepare_configuration(scene, pos, angle, walls=box_walls(scene, top),
                                   extent=max(top, width) + 2)
    runner = jd.Runner.from_simulation(sim, chunk_steps=500)
    runner.advance(500)
    return runner


def feed(n, d, bond, steps):
    sim = jd.prepare_deposition(jd.preset_scene("fast", aspect_ratio=d, n_grains=n,
                                                bond_number=bond, feed_rate=5000.0))
    runner = jd.Runner.from_simulation(sim, chunk_steps=2000)
    runner.advance(steps)
    return runner


def _stages(model, params, contacts):
    """Force pass cut after each stage: ``{name: grains -> array}``."""
    def gathered(grains):
        n, empty = model.n_slots, model.n_slots + model.n_walls
        other = contacts.neighbors
        bodies, vel, inv_mass, mass, cohesive = forces._body_arrays(model, params, grains)
        valid = (other < empty) & grains.active[:, None]
        j = jnp.minimum(other, empty - 1)
        bi = geometry.Body(*(f[:n, None] for f in bodies))
        bj = geometry.Body(*(f[j] for f in bodies))
        vi = tuple(v[:n, None] for v in vel)
        vj = tuple(v[j] for v in vel)
        m_eff = 1.0 / (inv_mass[:n, None] + inv_mass[j])
        return bi, bj, vi, vj, m_eff, valid

    def g_only(grains):
        bi, bj, vi, vj, m_eff, valid = gathered(grains)
        return sum(jnp.sum(a) for a in (*bj, *vj, m_eff)) + jnp.sum(valid)

    def geom(grains):
        bi, bj, vi, vj, m_eff, valid = gathered(grains)
        g = geometry.slot_geometry(bi, bj)
        return sum(jnp.sum(jnp.where(g.live, a, 0.0)) for a in g[1:]) + jnp.sum(m_eff)

    def weights(grains):
        bi, bj, vi, vj, m_eff, valid = gathered(grains)
        g = geometry.slot_geometry(bi, bj)
        w = geometry.pair_weights(g, 0.0, bi.r + bj.r)
        return jnp.sum(w * g.overlap) + jnp.sum(g.px + g.py + g.nx + g.ny) + jnp.sum(m_eff)

    def normal(grains, friction=False):
        bi, bj, vi, vj, m_eff, valid = gathered(grains)
        g = geometry.slot_geometry(bi, bj)
        live = g.live & valid[..., None]
        w = geometry.pair_weights(g, 0.0, bi.r + bj.r)
        ex = lambda a: a[..., None]  # noqa: E731
        _, _, _, _, v_n, v_t = forces.slot_velocities(g, bi, bj, vi, vj)
        overlap = jnp.where(live, g.overlap, -jnp.inf)
        f_n = hertz_normal_force(overlap, v_n, ex(m_eff), params.k_n, params.gamma_n)
        out = jnp.sum(f_n * w * (g.nx + g.ny + g.px + g.py))
        if friction:
            spring = forces._inherit_springs(contacts.pair_spring, overlap > 0, g, bi.r + bj.r)
            f_t, spring = tangential_force(spring, v_t, overlap, f_n, ex(m_eff), params.k_t,
                                           params.gamma_t, params.mu, params.dt)
            out = out + jnp.sum(f_t * w * (g.nx + g.ny)) + jnp.sum(spring)
        return out

    def list_forces(grains):
        c = forces.list_forces(model, params, grains, contacts)
        out = jnp.sum(c.fx + c.fy + c.px + c.py) + jnp.sum(c.spring) + jnp.sum(c.crossing)
        if c.cohesion is not None:
            out = out + jnp.sum(c.cohesion.load) + jnp.sum(c.cohesion.energy + c.cohesion.nx)
        return out

    def system(grains, entries=None):
        f = forces.system_forces(model, params, grains, contacts, entries)
        return jnp.sum(f.force) + jnp.sum(f.torque) + jnp.sum(f.touching) + jnp.sum(
            f.contacts.spring)

    return {"gathers": g_only, "+ geometry": geom, "+ weights": weights,
            "+ Hertz normal": normal, "+ springs, tangential": lambda g: normal(g, True),
            "list_forces (all, cohesion incl.)": list_forces,
            "system_forces (+ mirror gathers, sums)": system,
            "system_forces, occupied entries (the step's)":
                lambda g: system(g, pairs.occupied(model, contacts))}


def _scan(fn, steps):
    @jax.jit
    def run(grains):
        def body(g, _):
            out = fn(g)
            return g.replace(position=g.position + 1e-300 * jnp.sum(out)), None
        return jax.lax.scan(body, grains, None, length=steps)[0]
    return run


def parts(runner, steps):
    """``{name: (jitted fn, argument)}`` for every timed part."""
    model = runner.model
    params, state = index(runner.params, 0), index(runner.state, 0)
    contacts, grains = state.contacts, state.grains
    out = {name: (_scan(fn, steps), grains) for name, fn in _stages(model, params, contacts).items()}
    f_end = forces.system_forces(model, params, grains, contacts)

    def integ(g):
        zero = lambda gr: (jnp.zeros_like(gr.position), jnp.zeros_like(gr.angle), None)  # noqa
        new, _ = integrators.get(model.integrator)(zero, params, g)
        return new.position[:, 0] + new.velocity[:, 0]
    out["integrator (no forces)"] = (_scan(integ, steps), grains)

    def checks(g):
        s = state.replace(grains=g)
        s = s.replace(force_residual=force_residual(model, params, g, f_end.force))
        s = _checks(params, s, f_end)
        s = s.replace(kinetic_energy=deposition.kinetic_energy(s))
        if model.deposition:
            s = deposition.progress(params, s)
        return s.error_value + s.kinetic_energy + s.force_residual + s.feed.ke_reference
    out["checks + bookkeeping"] = (_scan(checks, steps), grains)

    if model.cohesion:
        terms = f_end.contacts.cohesion

        def impulse(g):
            new, _ = cohesion_impulse(model, params, grains, g, contacts, terms)
            return new.velocity[:, 0] + new.angular_velocity
        out["cohesion impulse"] = (_scan(impulse, steps), grains)
        entries = pairs.occupied(model, contacts)
        flat_terms = forces.system_forces(model, params, grains, contacts,
                                          entries).contacts.cohesion

        def impulse_flat(g):
            new, _ = switch_impulse(model, params, grains, g, entries,
                                    entries.take(contacts.pair_energy),
                                    entries.take(contacts.pair_load), flat_terms)
            return new.velocity[:, 0] + new.angular_velocity
        out["cohesion impulse, occupied entries"] = (_scan(impulse_flat, steps), grains)

    def rebuild(g):
        c = build(model, params, g, contacts)
        return jnp.sum(c.neighbors) + jnp.sum(c.mirror) + jnp.sum(c.pair_spring)
    out["neighbour rebuild (one)"] = (_scan(rebuild, steps), grains)

    step = make_step(model)

    def step_fixed(s0):
        def body(s, _):
            return step(params, s), None
        return jax.lax.scan(body, s0, None, length=steps)[0]
    out["step (list fixed)"] = (jax.jit(step_fixed), state)
    batched = make_batched_step(model)

    def full(s0):
        def body(s, _):
            return batched(runner.params, s), None
        return jax.lax.scan(body, s0, None, length=steps)[0]
    out["full batched step (insert, rebuilds)"] = (jax.jit(full), runner.state)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", choices=("pile", "deposition"), default="pile")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--d", type=float, default=2.0)
    ap.add_argument("--bond", type=float, default=0.0)
    ap.add_argument("--feed-steps", type=int, default=6000)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    runner = (pile(args.n, args.d, args.bond) if args.scene == "pile"
              else feed(args.n, args.d, args.bond, args.feed_steps))
    s = runner.state
    steps_done = int(s.step[0])
    print(f"scene {args.scene} N={args.n} d={args.d:g} Bo={args.bond:g}: K={runner.model.capacity}"
          f" active {int(s.grains.active.sum())}, rebuilds {int(s.contacts.rebuilds[0])} in "
          f"{steps_done} steps, max neighbours {int(s.contacts.max_neighbors[0])}")
    table = parts(runner, args.steps)
    for fn, arg in table.values():
        jax.block_until_ready(fn(arg))
    best = {k: float("inf") for k in table}
    for _ in range(args.repeats):
        for name, (fn, arg) in table.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(arg))
            best[name] = min(best[name], time.perf_counter() - t0)
    ref = best["full batched step (insert, rebuilds)"]
    print("| part | us / step | of full step |")
    print("|---|---|---|")
    for name, t in best.items():
        print(f"| {name} | {1e6 * t / args.steps:.0f} | {t / ref:.2f} |")
    print(f"rebuild amortised: every {steps_done / max(int(s.contacts.rebuilds[0]), 1):.0f} steps")


if __name__ == "__main__":
    main()

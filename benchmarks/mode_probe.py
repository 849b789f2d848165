"""What keeps the most energetic grain of a cohesive pile moving, and why the
dashpots do not stop it.

The 40-rod scene of ``cohesive_relaxation.py`` (d = 10, Bo_g = 1e4, the paper's
contact) is deposited without any quench until ``--after`` seconds after every
grain has landed (``ringing_probe.deposit``). From there the probe follows, for
``--window`` seconds, the grain with the largest kinetic energy and every contact
slot it has (its own row and the rows naming it), and records every ``--every``
steps:

- the grain's kinetic energy, centre and angle;
- at each of its touching slots, the relative velocity of the two bodies at the
  contact point along the normal and the tangent, the overlap, and the power the
  dashpots draw there, ``w (gamma_n m_eff v_n^2 + gamma_t m_eff v_t^2)``;
- the speed of the grain's own material point at each contact, ``|v + omega x l|``.

If the grain moved against its neighbours, the dashpots would draw about
``gamma KE`` from it (e-folding its energy in ``1/gamma_n`` = 3 ms); the ratio of the
relative speeds at its contacts to its own speed says whether it does. It prints
the time series' summary and a per-contact table.

    python benchmarks/mode_probe.py [--seed 0] [--after 0.4] [--window 0.05] [--save F.npz]

Measured (seed 0, conservative spring, 0.4 s after every grain landed, 2 min): grain
29 holds half the pile's kinetic energy (3.2 of 6.3 m g w). It touches only rods 3
and 26, both with its lower tip (slot 2 of their rows: its vertex on their cores),
0.0045 w deep: a rod glued by one tip into the notch where 26's tip meets 3's side.
Over 0.05 s its kinetic energy swings between 0.002 and 12.4 m g w at 300-360 Hz (a
swing at ~170 Hz), its centre moving 0.09 w and its angle 0.03 rad. At its contacts
the relative velocity is 0.2-0.4 w/s along the normal and ~10 w/s along the tangent
against 23-36 w/s of its own material point, and the dashpots there draw 0.007 of
``gamma_n KE``: the swing turns the cap about its centre, which the dashpots see
only through the cap's radius. ``tests/test_cohesive_swing.py`` measures that mode
on one rod in a cohesive corner against the linearised hand model (frequency and
decay rate to 1 %).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from ringing_probe import deposit  # the sibling script (run from this folder's path)

from jaxdem import Runner
from jaxdem.engine.forces import list_forces, slot_velocities
from jaxdem.engine.geometry import Body, pair_weights, slot_geometry
from jaxdem.engine.neighbors import all_bodies
from jaxdem.run.runner import index


def slot_kinematics(model, params, state):
    """Per list slot ``(N, K, 4)``: overlap (``-inf`` where not live), ``v_n``, ``v_t``
    [w/s], speed of row i's material point and of the partner's at the contact [w/s],
    dashpot power [kg w^2/s^3], and the partner's index ``(N, K)`` (-1 where empty)."""
    g = state.grains
    c = list_forces(model, params, g, state.contacts)
    bodies = all_bodies(g, params)
    n, nw = model.n_slots, model.n_walls
    j = jnp.minimum(state.contacts.neighbors, n + nw - 1)
    valid = state.contacts.neighbors < n + nw
    zeros = jnp.zeros((nw,), g.position.dtype)
    vel = (jnp.concatenate([g.velocity[:, 0], zeros]), jnp.concatenate([g.velocity[:, 1], zeros]),
           jnp.concatenate([g.angular_velocity, zeros]))
    inv_m = jnp.concatenate([1.0 / g.mass, zeros])
    bi = Body(*(f[:n, None] for f in bodies))
    bj = Body(*(f[j] for f in bodies))
    vi = tuple(v[:n, None] for v in vel)
    vj = tuple(v[j] for v in vel)
    geo = slot_geometry(bi, bj)
    reach = params.cohesion_range if model.cohesion else 0.0
    w = pair_weights(geo, reach, bi.r + bj.r)
    lix, liy, ljx, ljy, v_n, v_t = slot_velocities(geo, bi, bj, vi, vj)
    ex = lambda a: a[..., None]  # noqa: E731
    speed_i = jnp.hypot(ex(vi[0]) - ex(vi[2]) * liy, ex(vi[1]) + ex(vi[2]) * lix)
    speed_j = jnp.hypot(ex(vj[0]) - ex(vj[2]) * ljy, ex(vj[1]) + ex(vj[2]) * ljx)
    m_eff = ex(1.0 / (inv_m[:n, None] + inv_m[j]))
    touch = c.overlap > 0
    power = jnp.where(touch, w * m_eff * (params.gamma_n * v_n**2 + params.gamma_t * v_t**2), 0.0)
    partner = jnp.where(valid, state.contacts.neighbors, -1)
    return c.overlap, v_n, v_t, speed_i, speed_j, power, partner


def grain_energy(state, i):
    g = state.grains
    return (0.5 * g.mass[i] * jnp.sum(g.velocity[i] ** 2)
            + 0.5 * g.inertia[i] * g.angular_velocity[i] ** 2)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--after", type=float, default=0.4, help="[s] after every grain landed")
    ap.add_argument("--window", type=float, default=0.05, help="[s] followed")
    ap.add_argument("--every", type=int, default=20, help="steps between records")
    ap.add_argument("--law", default="conservative", choices=("elongation", "conservative"))
    ap.add_argument("--save", default="", help="write the grain's time series to this .npz")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    t0 = time.perf_counter()
    runner, landed, dt = deposit(args.seed, args.after, args.law)
    model = runner.model
    p0, s0 = index(runner.params, 0), index(runner.state, 0)
    mg = float(s0.grains.mass[0]) * float(p0.gravity)
    g = s0.grains
    ke = np.where(np.asarray(g.active), 0.5 * np.asarray(g.mass) * np.sum(np.asarray(g.velocity) ** 2, 1)
                  + 0.5 * np.asarray(g.inertia) * np.asarray(g.angular_velocity) ** 2, 0.0)
    hot = int(np.argmax(ke))
    print(f"seed {args.seed}, {args.law} spring: landed at step {landed:,}; probe from step "
          f"{int(s0.step):,} ({time.perf_counter() - t0:.0f} s); dt {dt:.3g} s")
    print(f"pile KE {ke.sum() / mg:.3g} m g w; grain {hot} holds {ke[hot] / mg:.3g} "
          f"({ke[hot] / ke.sum():.2f} of it)")
    kin = jax.jit(slot_kinematics, static_argnums=0)
    runner = Runner(model, runner.params, runner.state, chunk_steps=args.every)
    rec = []
    for _ in range(round(args.window / dt) // args.every + 1):
        s = index(runner.state, 0)
        over, v_n, v_t, sp_i, sp_j, power, partner = (np.asarray(a) for a in kin(model, p0, s))
        rows = np.nonzero((np.arange(over.shape[0])[:, None] == hot) | (partner == hot))
        mine = []
        for r, k in zip(*rows):
            for slot in range(4):
                if over[r, k, slot] > 0:
                    own = sp_i if r == hot else sp_j
                    other = int(partner[r, k]) if r == hot else int(r)
                    mine.append((other, slot, over[r, k, slot], v_n[r, k, slot], v_t[r, k, slot],
                                 own[r, k, slot], power[r, k, slot]))
        gs = s.grains
        rec.append({"t": float(s.step) * dt, "ke": float(grain_energy(s, hot)),
                        "x": float(gs.position[hot, 0]), "y": float(gs.position[hot, 1]),
                        "angle": float(gs.angle[hot]),
                        "v": float(np.hypot(*np.asarray(gs.velocity[hot]))),
                        "omega": float(gs.angular_velocity[hot]), "contacts": mine,
                        "pile_power": float(power.sum())})
        runner.advance(args.every)
    ke_t = np.array([r["ke"] for r in rec]) / mg
    v = np.array([r["v"] for r in rec])
    om = np.array([r["omega"] for r in rec])
    print(f"grain {hot} over {args.window} s ({len(rec)} records): KE {ke_t.min():.3g}-{ke_t.max():.3g} "
          f"m g w (mean {ke_t.mean():.3g}); centre speed {v.min():.3g}-{v.max():.3g} w/s; "
          f"omega {np.abs(om).min():.3g}-{np.abs(om).max():.3g} rad/s")
    print(f"centre moved {np.ptp([r['x'] for r in rec]):.3g} w in x, {np.ptp([r['y'] for r in rec]):.3g} w "
          f"in y; angle {np.ptp([r['angle'] for r in rec]):.3g} rad")
    own_power = np.array([sum(c[6] for c in r["contacts"]) for r in rec])
    ke_si = np.array([r["ke"] for r in rec])
    print(f"dashpot power at its contacts / (gamma_n KE): mean {np.mean(own_power) / (float(p0.gamma_n) * ke_si.mean()):.3g}")
    print("| partner | slot | records touching | overlap [w] | |v_n| [w/s] | |v_t| [w/s] | "
          "own point speed [w/s] | (|v_n| + |v_t|) / own speed |")
    print("|---|---|---|---|---|---|---|---|")
    keys = sorted({(c[0], c[1]) for r in rec for c in r["contacts"]})
    for key in keys:
        rows = np.array([c[2:] for r in rec for c in r["contacts"] if (c[0], c[1]) == key])
        rel = (np.abs(rows[:, 1]) + np.abs(rows[:, 2])) / np.maximum(rows[:, 3], 1e-300)
        print(f"| {key[0]} | {key[1]} | {len(rows)} | {np.median(rows[:, 0]):.3g} | "
              f"{np.median(np.abs(rows[:, 1])):.3g} | {np.median(np.abs(rows[:, 2])):.3g} | "
              f"{np.median(rows[:, 3]):.3g} | {np.median(rel):.3g} |")
    if not args.save:
        return
    np.savez(args.save, ke=ke_t, v=v, omega=om, t=np.array([r["t"] for r in rec]),
             x=np.array([r["x"] for r in rec]), y=np.array([r["y"] for r in rec]),
             angle=np.array([r["angle"] for r in rec]), own_power=own_power,
             pile_power=np.array([r["pile_power"] for r in rec]))


if __name__ == "__main__":
    main()

"""Reference trajectories: small float64 scenes that any change of the engine's
speed must reproduce to round-off (``tests/test_trajectories.py``).

Each scene is built from the public API only, so the same file runs against an
older checkout of the package, which is how ``tests/data/trajectories.npz`` was
written (first by the engine before the speed work, commit 31ee2df; the speed work
reproduced it bit for bit; re-written once the cohesion switch kept its debt, a
change of physics that moves the ``cohesive`` scene by 0.05 w in 1,000 steps and
leaves the other two bit for bit):

    PYTHONPATH=<old checkout> python tests/trajectory_scenes.py tests/data/trajectories.npz

and ``python tests/trajectory_scenes.py --compare tests/data/trajectories.npz``
prints how far this engine's states are from those (``... --compare FILE
tangential_spring=elongation``: with that Scene field changed). Re-written a second
time when the tangential spring became conservative (``Scene.tangential_spring``): with
``tangential_spring=elongation`` this engine reproduces the states written before
to round-off (3.9e-11 w); the conservative spring moves the ``cohesive`` scene by
0.03 w in 1,000 steps, the other two by 2-5e-4 w.

- ``cohesive``: a disturbed brick stack of d = 3 rods in a box, Bo_g = 1e4
  (pair-shared cohesion), friction: contacts open, close and change slots;
- ``deposition``: the fast protocol with the 50x softened contact (the fast
  preset's contact without cohesion), d = 2, Bo_g = 1e4 (contact-shared
  cohesion), grains inserted inside the compiled loop, walls;
- ``walls``: d = 10 rods thrown against the floor and side walls, friction,
  no cohesion, the Gear integrator.
"""

from __future__ import annotations

import sys

import numpy as np

import jaxdem as jd
from jaxdem.protocol.model import box_walls

STEPS = {"cohesive": 1000, "deposition": 3000, "walls": 1000}


def _stack(n, d, rows, width):
    """Rods of aspect ratio ``d`` in ``rows`` brick rows across ``width`` [w], touching."""
    pos = []
    for r in range(rows):
        shift = 0.5 * (d + 0.05) if r % 2 else 0.0
        x = 0.05 + 0.5 * d + shift
        while x + 0.5 * d < width - 0.05 and len(pos) < n:
            pos.append((x, 0.5 - 1e-3 + r * (1.0 - 1e-3)))
            x += d + 0.05
    return np.array(pos)


def _configuration(scene, n, rows, speed, spin, seed, drift=(0.0, 0.0)):
    d = scene.aspect_ratio
    width = scene.box_width
    pos = _stack(n, d, rows, width)
    rng = np.random.default_rng(seed)
    n = len(pos)
    angle = rng.uniform(-0.01, 0.01, n) / d  # tips within 0.005 w of the row
    velocity = np.asarray(drift) + rng.normal(0.0, speed, (n, 2))  # [m/s]
    omega = rng.normal(0.0, spin, n)  # [rad/s]
    top = float(pos[:, 1].max()) + d + 5.0
    return jd.prepare_configuration(scene, pos, angle, velocity=velocity, angular_velocity=omega,
                                    walls=box_walls(scene, top), extent=max(top, width) + 2.0)


def simulation(name, **changes):
    """The scene ``name``, with the Scene fields ``changes`` (none: as in the reference)."""
    if name == "cohesive":
        scene = jd.Scene(aspect_ratio=3.0, bond_number=1e4, cohesion_sharing="pair",
                         box_width_factor=5.0, dtype="float64", seed=1, **changes)
        return _configuration(scene, 16, 4, 0.02, 5.0, 1)
    if name == "deposition":
        soft = jd.preset_scene("fast", bond_number=0.0)
        # the preset's fields when the reference was written (its cohesive points have
        # run at t_c / 10 with walls that do not attract since, and it feeds by a feed
        # number with the paper's 1 s allowance): the scene stays a test of the engine,
        # not of the preset
        scene = jd.preset_scene("fast", aspect_ratio=2.0, n_grains=40, bond_number=1e4,
                                k_n=soft.k_n, gamma_t=soft.gamma_t, dt_fraction=20.0,
                                wall_cohesion=True, feed_rate=5000.0, max_relax_time=0.4,
                                **changes)
        return jd.prepare_deposition(scene)
    if name == "walls":
        scene = jd.Scene(aspect_ratio=10.0, box_width_factor=3.0, integrator="gear",
                         dtype="float64", seed=2, **changes)
        return _configuration(scene, 6, 3, 0.02, 2.0, 2, drift=(0.05, -0.05))
    raise ValueError(name)


def run(name, **changes):
    """The scene's state after ``STEPS[name]`` steps, as numpy arrays."""
    runner = jd.Runner.from_simulation(simulation(name, **changes), chunk_steps=500)
    runner.advance(STEPS[name])
    g = runner.state.grains
    return {"position": np.asarray(g.position[0]), "angle": np.asarray(g.angle[0]),
            "velocity": np.asarray(g.velocity[0]),
            "angular_velocity": np.asarray(g.angular_velocity[0]),
            "active": np.asarray(g.active[0]),
            "touching": np.asarray(runner.state.touching[0]),
            "rebuilds": np.asarray(runner.state.contacts.rebuilds[0])}


def main(path):
    out = {}
    for name in STEPS:
        for key, value in run(name).items():
            out[f"{name}/{key}"] = value
    np.savez_compressed(path, **out)


def compare(path, **changes):
    reference = np.load(path)
    for name in STEPS:
        now = run(name, **changes)
        act = reference[f"{name}/active"]
        diff = {k: float(np.max(np.abs(now[k][act] - reference[f"{name}/{k}"][act])))
                for k in ("position", "angle", "velocity", "angular_velocity")}
        print(f"{name} ({STEPS[name]} steps, {int(act.sum())} grains): max |dx| "
              f"{diff['position']:.2e} w, |d angle| {diff['angle']:.2e}, |dv| "
              f"{diff['velocity']:.2e} w/s, |d omega| {diff['angular_velocity']:.2e} rad/s")


if __name__ == "__main__":
    if sys.argv[1] == "--compare":
        # --compare FILE [FIELD=VALUE ...]: e.g. tangential_spring=elongation
        compare(sys.argv[2], **dict(a.split("=", 1) for a in sys.argv[3:]))
    else:
        main(sys.argv[1])

"""The speed/accuracy trade: every knob a user can turn, against a reference run.

One deposition scene (d = 5, Bo_g in {0, 1e4}) runs under each setting; a
reference (float64, Gear predictor-corrector, dt = t_c / 100, three seeds)
gives the "true" values and their seed-to-seed scatter. For every setting the
table reports wall time, particle-steps per second and the error of what users
measure: bulk volume fraction, order ``S = <cos 2 theta>``, the bottom pressure
(and the Janssen fit where the pile is tall enough), the largest overlap. A
second part measures the energy drift of an elastic gas of rods (no damping, no
friction, no gravity) for each integrator, time step and dtype.

Scaled down for a loaded 2-core CPU (see ``SCALE`` below and the report):
100 grains instead of ~1,000 in a box ``W = 6 d = 30 w`` (not 20 d: a 100-grain
pile in a 100 w box is 1.5 grains deep), Hertz stiffness ``k_n = 10 N/m^1.5``
(the paper's 1e3 softened 100x: t_c grows as k^-0.4, 6.3x fewer steps), tenfold
damping ``gamma_t = 1e3 1/s`` for quicker relaxation, grains dropped 3 w above
the surface at 3,000 grains/s requested (room-limited to a few hundred per
second). Knobs change one thing at a time from the default (velocity Verlet,
float32, dt = t_c / 20).

Every setting runs alone, in its own process: batching settings that share a
static model (``jaxdem.protocol.model.prepare_depositions``) gave no throughput gain for
100-grain scenes on this CPU (four seeds as one batch ran at 0.93x, in an earlier
try 1.15x, the particle-steps/s of one scene: noise level), a batch runs until
its slowest member is done, and per-setting wall time is what the table reports.
The compiled step is cached on disk, so a repeated static model compiles once.
Wall time excludes compilation (a warm-up chunk runs first on a throwaway copy of
the state). On a shared machine wall times carry +-30 % noise (two identical
runs differed by that much): ``steps`` is the deterministic cost, and the cost
of one step is about 1.4x for float64 and 1.2x for Gear (best of three,
interleaved, ``verlet/float32`` = 1).

    python benchmarks/accuracy_vs_speed.py --workers 2  # everything (~2 h, loaded 2 cores)
    python benchmarks/accuracy_vs_speed.py --report     # table + plot from saved runs
    python benchmarks/accuracy_vs_speed.py --quick      # smoke test, minutes
    python benchmarks/accuracy_vs_speed.py --only 'bo0/*'

Results accumulate in ``benchmarks/results/accuracy_vs_speed.jsonl`` (a run
already there is skipped: delete the line to redo it); the report goes to
``accuracy_vs_speed.md`` and ``accuracy_vs_speed.png`` beside it.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import subprocess
import sys
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
RUNS = os.path.join(RESULTS, "accuracy_vs_speed.jsonl")
CHUNK = 1000

# ---- the scene and the knobs ----------------------------------------------------------

SCALE = dict(  # what was scaled from the scene, and why: see the module docstring
    aspect_ratio=5.0, n_grains=100, box_width_factor=6.0, gamma_t=1e3,
    insertion="surface", drop_height=3.0, feed_rate=3000.0, relax_threshold=1e-4,
    max_relax_time=0.2, chunk_steps=CHUNK,
)
# reference stiffness [N/m^1.5] per Bond number: the paper's 1e3 softened 100x without
# cohesion, 10x at Bo_g = 1e4 (softer lets cohesion pull overlaps past the 0.1 w blow-up limit)
STIFFNESS = {0.0: 10.0, 1e4: 100.0}
DEFAULT = dict(integrator="verlet", dtype="float32", dt_fraction=20.0)
REFERENCE = dict(integrator="gear", dtype="float64", dt_fraction=100.0)
REFERENCE_SEEDS = (0, 1, 2)
DEFAULT_SEEDS = (0, 1, 2)
BONDS = {"bo0": 0.0, "bo1e4": 1e4}


def settings(quick: bool = False) -> list:
    """``[{name, group, label, bond, scene: {...}}]``: reference seeds, then one knob at a time."""
    out = []
    for tag, bond in BONDS.items():
        def add(group, label, **change):
            scene = {**SCALE, **DEFAULT, "k_n": STIFFNESS[bond], "bond_number": bond, "seed": 0,
                     **change}
            out.append(dict(name=f"{tag}/{group}/{label}", group=group, label=label,
                            bond=bond, scene=scene))

        for seed in REFERENCE_SEEDS:
            add("reference", f"seed{seed}", **REFERENCE, seed=seed)
        for frac in (1.5, 2, 3, 5, 10, 20, 50, 100):
            add("dt", f"verlet-f32-1/{frac:g}", dt_fraction=float(frac))
        for frac in (10, 20):
            add("integrator", f"gear-f32-1/{frac}", integrator="gear", dt_fraction=float(frac))
        add("dtype", "verlet-f64-1/20", dtype="float64")
        if bond == 0:  # (left out at Bo_g = 1e4 for time: 2.5x dearer steps there)
            add("dtype", "gear-f64-1/20", integrator="gear", dtype="float64")
        for factor in (10, 100):
            add("stiffness", f"k/{factor}", k_n=STIFFNESS[bond] / factor)
        add("feed", "150/s", feed_rate=150.0)
        for n in (50, 200):
            add("grains", f"N={n}", n_grains=n)
        for seed in DEFAULT_SEEDS[1:]:  # seed 0 of the default is dt/verlet-f32-1/20
            add("seeds", f"default-seed{seed}", seed=seed)
    if quick:
        for s in out:
            s["scene"].update(n_grains=max(12, s["scene"]["n_grains"] // 8), max_relax_time=0.02)
        keep = ("reference/seed0", "reference/seed1", "dt/verlet-f32-1/20", "dt/verlet-f32-1/3",
                "stiffness/k/10")
        out = [s for s in out if s["name"].split("/", 1)[1] in keep]
    return out


# bulk region of the volume fraction, in grain lengths L = 5 w: one length off the bottom,
# one below the lowest of 6 column tops (columns one length wide), one width off each side
PHI_REGION = dict(bottom=1.0, top=1.0, side=0.2, columns=6)


def engine_fingerprint() -> str:
    """Short hash of the jaxdem sources the run imported (runs must share one engine)."""
    import hashlib

    import jaxdem

    root = os.path.dirname(jaxdem.__file__)
    digest = hashlib.sha1()
    for dirpath, dirnames, filenames in sorted(os.walk(root)):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for name in sorted(filenames):
            if name.endswith(".py"):
                with open(os.path.join(dirpath, name), "rb") as fh:
                    digest.update(name.encode() + fh.read())
    return digest.hexdigest()[:10]


# ---- one deposition (runs in its own process) --------------------------------------------

def run_deposition(spec: dict) -> dict:
    import jax
    import numpy as np

    import jaxdem as jd
    from jaxdem.engine.errors import SimulationError
    from jaxdem.analysis.measure import measure
    from jaxdem.analysis.packing import packing, samples_along
    from jaxdem.run.runner import Runner, index

    scene = jd.Scene(**spec["scene"])
    ts = jd.time_step(scene)
    row = dict(name=spec["name"], group=spec["group"], label=spec["label"], bond=spec["bond"],
               scene=spec["scene"], dt=ts.dt, contact_time=ts.contact_time,
               stable_dt=ts.stable_dt, expected_overlap=ts.max_overlap)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            sim = jd.prepare_deposition(scene)
        except jd.ConfigError as exc:
            return {**row, "failed": f"ConfigError: {exc}"}
    row["warnings"] = [str(w.message) for w in caught]
    runner = Runner.from_simulation(sim, chunk_steps=CHUNK)
    warm = Runner(runner.model, runner.params, runner.state, chunk_steps=CHUNK)
    try:
        warm.advance(CHUNK)  # compiles the chunk (and grows lists if they must)
    except SimulationError:
        pass
    row["compile_s"] = time.perf_counter() - t0
    runner.model = warm.model
    t0 = time.perf_counter()
    try:
        runner.run_deposition()
    except (SimulationError, jd.CapacityError) as exc:
        return {**row, "failed": f"{type(exc).__name__}: {exc}",
                "wall_s": time.perf_counter() - t0, "steps": int(runner.steps[0])}
    wall = time.perf_counter() - t0
    state = runner.state
    steps = int(runner.steps[0])
    n = scene.n_grains
    feed_end = int(np.asarray(state.feed.feed_end_step)[0])

    m = measure(runner.model, runner.params, state)
    one = index(state, 0)
    params = index(runner.params, 0)
    grains = one.grains
    n_along = samples_along(grains.half_length, grains.active)
    # measure's bulk keeps 2 grain lengths off the bottom and the surface: a 100-grain
    # pile is 4-8 lengths tall, so the volume fraction here uses PHI_REGION
    pk = jax.jit(lambda g, w: packing(g, w, 20, n_along, n_columns=PHI_REGION["columns"],
                                      bottom_layers=PHI_REGION["bottom"],
                                      top_layers=PHI_REGION["top"],
                                      side_layers=PHI_REGION["side"]))(grains, params.box_width)
    overlap = float(_largest_overlap(runner.model, params, grains, one.contacts))
    mass = float(np.asarray(grains.mass)[0])
    weight_si = n * mass * scene.gravity  # N
    box_m = scene.box_width * scene.width
    bottom_pressure = float(m["bottom_load_fraction"][0]) * weight_si / box_m
    fitted = int(np.sum(np.asarray(m["pressure_fitted"][0])))
    pos = np.asarray(grains.position)
    finite = bool(np.all(np.isfinite(pos)))
    return {**row, "wall_s": wall, "steps": steps, "sim_time": steps * ts.dt,
            "particle_steps_per_s": n * steps / wall, "relaxed": bool(state.feed.relaxed[0]),
            "feed_rate_effective": n / max(feed_end * ts.dt, 1e-30), "finite": finite,
            "phi": float(pk.bulk), "phi_measure": float(m["packing_fraction"][0]),
            "order": float(m["order"][0]), "hs_over_w": float(m["janssen_hs_over_w"][0]),
            "janssen_points": fitted, "janssen_residual": float(m["janssen_residual"][0]),
            "sigma_m": float(m["janssen_sigma_m"][0]), "bottom_pressure": bottom_pressure,
            "surface": float(m["surface_height"][0]), "max_overlap": overlap,
            "load_balance": float(m["load_balance"][0]),
            "reallocations": runner.reallocations}


def _largest_overlap_fn(model, params, grains, contacts):
    """Largest overlap [w] over grain pairs and walls, on a list rebuilt at the final positions."""
    import jax.numpy as jnp

    from jaxdem.engine.neighbors import build
    from jaxdem.analysis.stress import forces_now

    fresh = build(model, params, grains, contacts.replace(overflow=jnp.array(False)))
    pair, wall = forces_now(model, params, grains, fresh)
    return jnp.maximum(jnp.max(pair.overlap), jnp.max(wall.overlap))


def _largest_overlap(*args):
    import jax

    return jax.jit(_largest_overlap_fn, static_argnums=0)(*args)


def _use_compilation_cache():
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ.get(
        "JAXDEM_BENCH_CACHE", os.path.expanduser("~/.cache/jaxdem-bench")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


# ---- the elastic gas (energy drift) -------------------------------------------------------

GAS = dict(n=16, box=40.0, speed=1000.0, duration=0.05)  # speed [w/s], duration [s]
GAS_FRACTIONS = (1.5, 2, 3, 5, 10, 20, 50, 100)


def gas_contact_time(scene, speed_w: float) -> float:
    """Hertz duration of a head-on tip collision at relative speed ``2 speed`` [s]."""
    from jaxdem.protocol.model import grain_constants

    k = scene.k_n * math.sqrt(scene.width)
    _, _, reduced = grain_constants(scene)
    return 2.94 * (1.25 * 0.5 * reduced / k) ** 0.4 * (2.0 * speed_w) ** -0.2


def run_gas(spec: dict) -> dict:
    """Energy drift of ``GAS['n']`` rods in a closed box: Hertz only (no damping, friction,
    gravity)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxdem as jd
    from jaxdem.engine.errors import SimulationError
    from jaxdem.engine.forces import list_forces
    from jaxdem.run.runner import Runner, index

    n, box, speed = GAS["n"], GAS["box"], GAS["speed"]
    scene = jd.Scene(aspect_ratio=5.0, k_n=STIFFNESS[0.0], gamma_t=0.0, mu=0.0, dtype=spec["dtype"],
                     integrator=spec["integrator"])
    t_c = gas_contact_time(scene, speed)
    dt = t_c / spec["fraction"]
    rng = np.random.default_rng(1)
    cols = 4
    pos = np.array([((i % cols + 0.5) * box / cols, (i // cols + 0.5) * box / cols)
                    for i in range(n)]) + rng.uniform(-1, 1, (n, 2))
    angle = rng.uniform(0, np.pi, n)
    direction = rng.uniform(0, 2 * np.pi, n)
    vel = speed * scene.width * np.stack([np.cos(direction), np.sin(direction)], 1)  # m/s
    omega = rng.uniform(-1, 1, n) * speed / 2.0  # rad/s
    r = 0.5
    walls = [jd.Wall((-box, -r), (2 * box, -r)), jd.Wall((-box, box + r), (2 * box, box + r)),
             jd.Wall((-r, -box), (-r, 2 * box)), jd.Wall((box + r, -box), (box + r, 2 * box))]
    sim = jd.prepare_configuration(scene, pos, angle, vel, omega, walls=walls, gravity=False,
                                   dt=dt, extent=box + 4)
    model = sim.model
    steps = int(round(GAS["duration"] / dt))
    chunk = max(1, min(2000, steps // 20))
    steps = chunk * int(math.ceil(steps / chunk))

    @jax.jit
    def energy(params, state):
        g = state.grains
        kin = 0.5 * jnp.sum(g.mass * jnp.sum(g.velocity**2, 1) + g.inertia * g.angular_velocity**2)
        c = list_forces(model, params, g, state.contacts)
        d = jnp.where(c.overlap > 0, c.overlap, 0.0)
        e = 0.4 * params.k_n * d**2.5
        # a grain pair is listed in both rows, a wall only in the grain's
        grain_pair = (state.contacts.neighbors < model.n_slots)[..., None]
        return kin + jnp.sum(jnp.where(grain_pair, 0.5 * e, e))

    runner = Runner.from_simulation(sim, chunk_steps=chunk)
    p0 = index(runner.params, 0)
    e0 = float(energy(p0, index(runner.state, 0)))
    energies = [e0]
    t0 = time.perf_counter()
    failed = None
    try:
        for _ in range(steps // chunk):
            runner.advance(chunk)
            e = float(energy(p0, index(runner.state, 0)))
            energies.append(e)
            if not math.isfinite(e) or e > 1e3 * e0:
                failed = "energy diverged"
                break
    except SimulationError as exc:
        failed = f"SimulationError: {exc}"
    wall = time.perf_counter() - t0
    e = np.asarray(energies)
    return dict(spec, dt=dt, contact_time=t_c, steps=int(runner.steps[0]), wall_s=wall,
                drift=float((e[-1] - e0) / e0), max_excursion=float(np.max(np.abs(e - e0)) / e0),
                failed=failed)


# ---- driver --------------------------------------------------------------------------------

def gas_specs():
    return [dict(name=f"gas/{integ}-{dt[-2:]}-1/{f:g}", group="gas", integrator=integ, dtype=dt,
                 fraction=float(f))
            for integ in ("verlet", "gear") for dt in ("float32", "float64") for f in GAS_FRACTIONS]


def load_runs(path=RUNS) -> dict:
    runs = {}
    if os.path.exists(path):
        with open(path) as fh:
            for line in fh:
                if line.strip():
                    row = json.loads(line)
                    runs[row["name"]] = row
    return runs


def _cost(spec) -> float:
    """Rough relative cost, to run cheap settings first (failures show early)."""
    if spec["group"] == "gas":
        return 0.0
    import jaxdem as jd

    scene = jd.Scene(**spec["scene"])
    return scene.n_grains ** 1.5 / jd.time_step(scene).dt


def run_all(specs, path=RUNS, workers: int = 1):
    """Run the specs not yet in ``path`` (cheapest first), ``workers`` processes at a time."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    os.makedirs(os.path.dirname(path), exist_ok=True)
    done = load_runs(path)
    todo = [s for s in sorted(specs, key=_cost) if s["name"] not in done]
    lock = threading.Lock()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(lambda spec: _run_one(spec, path, lock), todo))


def _run_one(spec, path, lock):
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, __file__, "--one", json.dumps(spec)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        row = dict(spec, failed="process: " + tail)
    else:
        row = json.loads(proc.stdout.strip().splitlines()[-1])
    with lock, open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")
    print(f"{spec['name']}: {time.perf_counter() - t0:.0f} s {row.get('failed') or ''}",
          file=sys.stderr, flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny scenes, a few settings (smoke test)")
    ap.add_argument("--only", default="*", help="glob on setting names, e.g. 'bo0/dt/*'")
    ap.add_argument("--report", action="store_true", help="only write the table and plot")
    ap.add_argument("--runs", default=None, help="JSONL file of runs (default results/...)")
    ap.add_argument("--workers", type=int, default=1,
                    help="settings run at once (each in its own process; timings get noisier)")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        spec = json.loads(args.one)
        _use_compilation_cache()
        fn = run_gas if spec["group"] == "gas" else run_deposition
        row = fn(spec)
        row.update(engine=engine_fingerprint(), finished=time.strftime("%Y-%m-%d %H:%M:%S"))
        print(json.dumps(row))
        return
    path = args.runs or (RUNS.replace(".jsonl", "_quick.jsonl") if args.quick else RUNS)
    if not args.report:
        specs = settings(args.quick) + ([] if args.quick else gas_specs())
        specs = [s for s in specs if fnmatch.fnmatch(s["name"], args.only)]
        run_all(specs, path, args.workers)
    from accuracy_report import write_report

    write_report(load_runs(path), path.replace(".jsonl", ""))


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    main()

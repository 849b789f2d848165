"""Calibration of contact parameters by gradients through the simulation (SPEC 5).

An :class:`Experiment` is a small scene, a horizon and an observable of the
final state. :func:`calibrate` fits one :class:`~jaxdem.state.Params` field on
a log scale with ``optax.adam``, the loss being the squared relative error of
the observable, differentiated by ``jax.value_and_grad`` through
:func:`jaxdem.differentiable.rollout`:

1. ``restitution``: normal damping ``gamma_n`` [1/s] such that two rods
   colliding end to end (head on, no rotation) rebound with a target
   restitution coefficient ``e = v_sep / v_app`` (normal relative velocities
   before the contact and after it has opened).
2. ``friction``: ``mu`` such that a rod resting on the bottom wall, pushed
   along it, slides a target distance [w] before it stops.
3. ``packing``: ``mu`` such that a loose configuration settling under gravity
   (random sequential placement, random orientations; *not* the fed
   deposition, which is too long to differentiate on a CPU) reaches a target
   volume fraction, averaged over a batch of seeds with ``vmap``. The
   differentiable proxy is the centre-of-mass volume fraction
   ``phi_cm = sum A / (W 2 <y>)`` (a uniform column of height ``H`` has its
   mean centre height at ``H / 2``); the sampled bulk fraction of
   :mod:`jaxdem.packing` is reported beside it. Settling is chaotic: see
   :func:`packing_study` and the README for how far gradients can be trusted.

Each experiment runs from the command line (``jaxdem calibrate restitution
--target 0.6 --out DIR``) and writes ``loss_curve.png`` and ``summary.json``.
Units: positions [w], time [s]; ``gamma_n`` [1/s] and ``mu`` are the same
numbers internally and in the :class:`~jaxdem.scene.Scene`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from typing import Callable, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .differentiable import check, rollout
from .geometry import Body, segment_distance
from .model import Simulation, Wall, box_walls, grain_constants, prepare_configuration
from .scene import ConfigError, Scene

RESTITUTION_SCENE = Scene(aspect_ratio=2.0, k_n=1e2, dtype="float64")
# d = 5: the friction torque cannot lift the rod's rear end below mu = 2 a / R = 8;
# gamma_t = 1e3 damps the tangential spring's ringing after the stop (gamma_t =
# 100 leaves a few per cent of elastic oscillation in the rest position)
# without yet making the stop viscous (larger gamma_t: the distance stops being
# monotone in mu)
FRICTION_SCENE = Scene(aspect_ratio=5.0, k_n=1e2, gamma_t=1e3, mu=0.5, dtype="float64")
# k_n softened to 1 N/m^1.5 (largest overlaps about 2 % of w) so that the
# settling fits a few thousand steps
# Bo_g = 10: cohesion is traced (static); its value is the calibrated leaf
PACKING_SCENE = Scene(aspect_ratio=2.0, k_n=1.0, box_width_factor=8.0, mu=0.5, skin=0.4,
                      bond_number=10.0, dtype="float32")


@dataclasses.dataclass(frozen=True, eq=False)
class Experiment:
    """One calibration problem.

    ``observe(params, initial, final) -> (observable, valid)`` acts on one
    scene; with ``batched`` the state has a leading seed axis and the
    observable is averaged over it.
    """

    name: str
    parameter: str  # Params field, fitted on a log scale
    scene: Scene
    sim: Simulation
    n_steps: int
    observe: Callable
    batched: bool = False
    checkpoint_every: Union[int, str, None] = None
    rebuild_every: Optional[int] = None
    info: dict = dataclasses.field(default_factory=dict)  # set-up numbers, for the summary
    scale: float = 1.0  # Params leaf = scale * value (Bo_g: the leaf is Bo_g g / w)
    label: str = ""  # name of the value, default the leaf's

    @property
    def value_name(self) -> str:
        return self.label or self.parameter

    def value(self) -> float:
        """The parameter's current value in ``sim.params`` (in units of ``value_name``)."""
        leaf = np.asarray(getattr(self.sim.params, self.parameter)).reshape(-1)[0]
        return float(leaf) / self.scale

    def with_steps(self, n_steps: int) -> "Experiment":
        return dataclasses.replace(self, n_steps=int(n_steps))


class Evaluation(NamedTuple):
    value: float  # parameter
    observable: float  # seed mean for a batch
    per_seed: np.ndarray  # observable per scene
    valid: bool  # every scene passed its check (contact opened, rod at rest, ...)
    loss: float = math.nan
    gradient: float = math.nan  # d loss / d log(parameter)
    final: object = None  # final SimState


# ---- compiled programs, shared by every experiment with the same static set-up ------

_PROGRAMS: dict = {}


def _programs(exp: Experiment):
    """``(measure, value_and_grad)`` jitted for the experiment's static set-up."""
    model, n, observe, name = exp.sim.model, exp.n_steps, exp.observe, exp.parameter
    ckpt, rebuild, batched, scale = exp.checkpoint_every, exp.rebuild_every, exp.batched, exp.scale
    key = (model, n, observe, name, ckpt, rebuild, batched, scale)
    if key not in _PROGRAMS:
        def measure(log_value, params, state):
            p = params.replace(**{name: scale * jnp.exp(log_value)})

            def one(s):
                r = rollout(model, p, s, n, checkpoint_every=ckpt, rebuild_every=rebuild)
                y, ok = observe(p, s, r.state)
                return y, ok, r

            y, ok, r = jax.vmap(one)(state) if batched else one(state)
            return jnp.mean(y), (y, ok, r)

        def loss(log_value, target, params, state):
            y, aux = measure(log_value, params, state)
            return jnp.square((y - target) / target), (y, aux)

        _PROGRAMS[key] = (jax.jit(measure), jax.jit(jax.value_and_grad(loss, has_aux=True)))
    return _PROGRAMS[key]


def _log(exp: Experiment, value: float):
    return jnp.asarray(math.log(value), getattr(exp.sim.params, exp.parameter).dtype)


def evaluate(exp: Experiment, value: float, target: Optional[float] = None,
             raise_errors: bool = True) -> Evaluation:
    """Observable at ``parameter = value``; with ``target`` also loss and gradient.

    Raises (:func:`jaxdem.differentiable.check`) on a blow-up, a stale list or an
    overflow unless ``raise_errors`` is False.
    """
    measure, value_and_grad = _programs(exp)
    x = _log(exp, value)
    if target is None:
        y, (per, ok, r) = measure(x, exp.sim.params, exp.sim.state)
        loss = grad = math.nan
    else:
        (loss, (y, (per, ok, r))), grad = value_and_grad(
            x, jnp.asarray(target, x.dtype), exp.sim.params, exp.sim.state)
        loss, grad = float(loss), float(grad)
    if raise_errors:
        check(r, exp.name)
    return Evaluation(value, float(y), np.asarray(per).reshape(-1), bool(np.all(np.asarray(ok))),
                      loss, grad, r.state)


def finite_difference(exp: Experiment, value: float, target: float, step: float = 1e-4) -> float:
    """Central difference of the loss in ``log(parameter)`` with step ``step``."""
    up = evaluate(exp, value * math.exp(step))
    down = evaluate(exp, value * math.exp(-step))
    loss = lambda y: ((y - target) / target) ** 2  # noqa: E731
    return (loss(up.observable) - loss(down.observable)) / (2.0 * step)


# ---- the optimiser ------------------------------------------------------------------


class Calibration(NamedTuple):
    experiment: str
    parameter: str
    target: float
    initial: float
    value: float  # calibrated parameter
    observable: float  # observable at ``value``
    relative_error: float
    tolerance: float
    converged: bool
    method: str  # "adam", "adam (fd fallback k times)", "adam + bisection"
    iterations: int
    history: dict  # per iteration: value, loss, observable, gradient, fd_gradient
    seconds: float

    def to_dict(self) -> dict:
        d = self._asdict()
        d["history"] = {k: [float(x) for x in v] for k, v in self.history.items()}
        return d


def calibrate(exp: Experiment, target: float, initial: float, tolerance: float,
              learning_rate: float = 0.1, max_iter: int = 200, fd_step: Optional[float] = None,
              bracket: Optional[tuple] = None, bisect_iter: int = 12) -> Calibration:
    """Adam on ``log(parameter)`` until the observable is within ``tolerance`` (relative).

    Args:
        fd_step: if set, each step also takes a central finite difference of the
            loss (step ``fd_step`` in the log) and uses it instead of the
            gradient when the two disagree in sign (chaotic experiments).
        bracket: ``(low, high)`` parameter values; if Adam has not converged,
            bisection on the observable inside the bracket finishes the job.
    """
    t0 = time.perf_counter()
    x = jnp.asarray(math.log(initial))
    opt = optax.adam(learning_rate)
    opt_state = opt.init(x)
    hist = {k: [] for k in ("value", "loss", "observable", "gradient", "fd_gradient")}
    fallbacks, ev, converged = 0, None, False
    for _ in range(max_iter):
        value = float(math.exp(float(x)))
        ev = evaluate(exp, value, target)
        grad = ev.gradient
        fd = finite_difference(exp, value, target, fd_step) if fd_step else math.nan
        for k, v in zip(hist, (value, ev.loss, ev.observable, grad, fd)):
            hist[k].append(v)
        if abs(ev.observable - target) <= 0.25 * tolerance * abs(target) and ev.valid:
            converged = True
            break
        if not math.isfinite(grad) or (fd_step and np.sign(fd) != np.sign(grad)):
            grad, fallbacks = fd, fallbacks + 1
        updates, opt_state = opt.update(jnp.asarray(grad), opt_state)
        x = optax.apply_updates(x, updates)
    method = "adam" + (f" (finite-difference fallback {fallbacks}x)" if fallbacks else "")
    rel = abs(ev.observable - target) / abs(target)
    if rel > tolerance and bracket is not None:
        ev = _bisect(exp, target, bracket, tolerance, bisect_iter)
        method += " + bisection"
        rel = abs(ev.observable - target) / abs(target)
        hist["value"].append(ev.value)
        hist["loss"].append(rel**2)
        hist["observable"].append(ev.observable)
        hist["gradient"].append(math.nan)
        hist["fd_gradient"].append(math.nan)
    return Calibration(exp.name, exp.value_name, float(target), float(initial), ev.value,
                       ev.observable, rel, tolerance, bool(rel <= tolerance and ev.valid), method,
                       len(hist["value"]), hist, time.perf_counter() - t0)


def _bisect(exp: Experiment, target: float, bracket: tuple, tolerance: float,
            n_iter: int) -> Evaluation:
    """Bisection in ``log(parameter)`` on ``observable - target`` (forward runs only)."""
    lo, hi = (evaluate(exp, v) for v in bracket)
    if np.sign(lo.observable - target) == np.sign(hi.observable - target):
        return min((lo, hi), key=lambda e: abs(e.observable - target))
    best = min((lo, hi), key=lambda e: abs(e.observable - target))
    for _ in range(n_iter):
        mid = evaluate(exp, math.sqrt(lo.value * hi.value))
        best = min((best, mid), key=lambda e: abs(e.observable - target))
        if abs(mid.observable - target) <= tolerance * abs(target):
            break
        if np.sign(mid.observable - target) == np.sign(lo.observable - target):
            lo = mid
        else:
            hi = mid
    return best


def bisection(exp: Experiment, target: float, bracket: tuple, tolerance: float,
              n_iter: int = 40) -> Evaluation:
    """Gradient-free reference solution (tests, grid-search comparisons)."""
    return _bisect(exp, target, bracket, tolerance, n_iter)


# ---- experiment 1: restitution of a head-on collision --------------------------------


def _restitution_observable(params, initial, final):
    """``e`` from the normal relative velocity before and after; valid once the contact opened."""
    g0, g1 = initial.grains, final.grains
    d = g0.position[1] - g0.position[0]
    n = d / jnp.sqrt(jnp.sum(d * d))
    approach = -jnp.dot(g0.velocity[1] - g0.velocity[0], n)
    separation = jnp.dot(g1.velocity[1] - g1.velocity[0], n)
    body = lambda i: Body(g1.position[i, 0], g1.position[i, 1], jnp.cos(g1.angle[i]),  # noqa: E731
                          jnp.sin(g1.angle[i]), g1.half_length[i], g1.radius[i])
    gap = segment_distance(body(0), body(1)) - g1.radius[0] - g1.radius[1]
    return separation / approach, (gap > 0) & (separation > 0)


def restitution_experiment(scene: Scene = RESTITUTION_SCENE, impact_speed: float = 0.05,
                           steps_per_contact: int = 50, horizon: float = 2.0,
                           checkpoint_every=None) -> Experiment:
    """Two equal rods on one axis, tips exactly touching, approaching head on.

    Args:
        impact_speed: relative approach speed [m/s] (each rod moves at half of it).
        steps_per_contact: ``dt`` = undamped Hertz contact time / this.
        horizon: integrated time in contact times (the contact must have opened).
    """
    mass, _, _ = grain_constants(scene)
    k = scene.k_n * math.sqrt(scene.width)
    v = impact_speed / scene.width  # [w/s]
    m_eff = 0.5 * mass  # central impact along the axes: no rotation
    t_c = 2.94 * (1.25 * m_eff / k) ** 0.4 * v**-0.2
    dt = t_c / steps_per_contact
    reach = scene.half_length + scene.radius
    half = 0.5 * impact_speed
    sim = prepare_configuration(scene, [[-reach, 1.0], [reach, 1.0]], [0.0, 0.0],
                                velocity=[[half, 0.0], [-half, 0.0]], gravity=False, dt=dt)
    n = int(math.ceil(horizon * steps_per_contact))
    info = dict(impact_speed_m_s=impact_speed, contact_time_s=t_c, dt_s=dt, n_steps=n,
                setup="two rods on one axis, tips touching at t = 0, no gravity, no walls")
    return Experiment("restitution", "gamma_n", scene, sim, n, _restitution_observable,
                      checkpoint_every=checkpoint_every, info=info)


# ---- experiment 2: sliding distance of a pushed rod ----------------------------------


def _sliding_observable(params, initial, final):
    """Distance slid along x [w]; valid once the rod is at rest (speed < 1 % of the push)."""
    distance = final.grains.position[0, 0] - initial.grains.position[0, 0]
    v0 = jnp.sqrt(jnp.sum(initial.grains.velocity[0] ** 2))
    at_rest = jnp.sqrt(jnp.sum(final.grains.velocity[0] ** 2)) < 1e-2 * v0
    return distance, at_rest


def friction_experiment(scene: Scene = FRICTION_SCENE, push_speed: float = 0.02,
                        mu_min: float = 0.15, steps_per_period: int = 20,
                        horizon: float = 1.6, checkpoint_every=None) -> Experiment:
    """A rod lying on the bottom wall at its equilibrium overlap, pushed along it.

    The Coulomb estimate of the distance is ``v0^2 / (2 mu g)``.

    Args:
        push_speed: initial speed along the wall [m/s].
        mu_min: smallest friction coefficient for which the rod must have
            stopped within the horizon.
        steps_per_period: ``dt`` = normal oscillation period on the wall / this.
        horizon: integrated time in stopping times at ``mu_min``.
    """
    mass, _, _ = grain_constants(scene)
    k = scene.k_n * math.sqrt(scene.width)
    g = scene.gravity / scene.width
    supports = 2 if scene.half_length > 0 else 1
    overlap = (mass * g / (supports * k)) ** (2.0 / 3.0)
    period = 2.0 * math.pi * math.sqrt((mass / supports) / (1.5 * k * math.sqrt(overlap)))
    dt = period / steps_per_period
    v0 = push_speed / scene.width
    n = int(math.ceil(horizon * v0 / (mu_min * g) / dt))
    # the list must outlast the longest slide: endpoints move less than skin / 2
    scene = scene.replace(skin=max(scene.skin, 3.0 * v0**2 / (2.0 * mu_min * g)))
    reach = 50.0 + scene.half_length
    wall = Wall((-reach, -0.5), (reach, -0.5), 0.5, scene.wall_cohesion)
    sim = prepare_configuration(scene, [[0.0, scene.radius - overlap]], [0.0],
                                velocity=[[push_speed, 0.0]], walls=[wall], gravity=True, dt=dt)
    info = dict(push_speed_m_s=push_speed, rest_overlap_w=overlap, dt_s=dt, n_steps=n,
                coulomb_distance_at_mu_0_5_w=v0**2 / (2 * 0.5 * g), skin_w=scene.skin,
                setup="one rod at its equilibrium overlap on the bottom wall, pushed along it")
    return Experiment("friction", "mu", scene, sim, n, _sliding_observable,
                      checkpoint_every=checkpoint_every, info=info)


# ---- experiment 3: volume fraction of a settled loose configuration -------------------


def _segment_gaps(x, y, c, s, a, others):
    """Core-to-core distance from one segment to many (numpy; host-side placement)."""
    ox, oy, oc, os_, oa = others

    def point_segment(px, py, qx, qy, uc, us, ua):
        t = np.clip((px - qx) * uc + (py - qy) * us, -ua, ua)
        return np.hypot(px - qx - t * uc, py - qy - t * us)

    d = np.minimum.reduce([
        point_segment(x - a * c, y - a * s, ox, oy, oc, os_, oa),
        point_segment(x + a * c, y + a * s, ox, oy, oc, os_, oa),
        point_segment(ox - oa * oc, oy - oa * os_, x, y, c, s, a),
        point_segment(ox + oa * oc, oy + oa * os_, x, y, c, s, a)])
    # properly crossing cores
    side = lambda qx, qy, uc, us, px, py: uc * (py - qy) - us * (px - qx)  # noqa: E731
    s1 = side(x, y, c, s, ox - oa * oc, oy - oa * os_) * side(x, y, c, s, ox + oa * oc, oy + oa * os_)
    s2 = side(ox, oy, oc, os_, x - a * c, y - a * s) * side(ox, oy, oc, os_, x + a * c, y + a * s)
    return np.where((s1 < 0) & (s2 < 0), 0.0, d)


def loose_configuration(scene: Scene, n_grains: int, volume_fraction: float, seed: int,
                        clearance: float = 0.05, max_tries: int = 200000):
    """Random sequential placement of ``n_grains`` rods with uniform orientations in
    [0, pi) in the box, filling a height that gives ``volume_fraction``.

    Returns ``(position (N, 2) [w], angle (N,), height [w])``.
    """
    rng = np.random.default_rng(seed)
    a, r, width = scene.half_length, scene.radius, scene.box_width
    height = n_grains * scene.grain_area / (width * volume_fraction)
    pos, ang = np.zeros((n_grains, 2)), np.zeros(n_grains)
    placed, tries = 0, 0
    while placed < n_grains:
        tries += 1
        if tries > max_tries:
            raise ConfigError(f"volume_fraction: cannot place {n_grains} grains loosely at "
                              f"{volume_fraction} (placed {placed})")
        th = rng.uniform(0.0, math.pi)
        c, s = math.cos(th), math.sin(th)
        rx, ry = a * abs(c) + r + clearance, a * abs(s) + r + clearance
        x, y = rng.uniform(rx, width - rx), rng.uniform(ry, height - ry + 2 * clearance)
        if placed:
            o = (pos[:placed, 0], pos[:placed, 1], np.cos(ang[:placed]), np.sin(ang[:placed]),
                 np.full(placed, a))
            if np.any(_segment_gaps(x, y, c, s, a, o) < 2 * r + clearance):
                continue
        pos[placed], ang[placed] = (x, y), th
        placed += 1
    return pos, ang, height


def _packing_observable(params, initial, final):
    """Centre-of-mass volume fraction ``sum A / (W 2 <y>)`` (differentiable proxy)."""
    g = final.grains
    active = g.active
    area = jnp.sum(jnp.where(active, 4.0 * g.half_length * g.radius + jnp.pi * g.radius**2, 0.0))
    mean_y = jnp.sum(jnp.where(active, g.position[:, 1], 0.0)) / jnp.sum(active)
    return area / (params.box_width * 2.0 * mean_y), jnp.asarray(True)


def packing_experiment(scene: Scene = PACKING_SCENE, parameter: str = "bond_number",
                       n_grains: int = 48, seeds=(0, 1, 2, 3),
                       initial_fraction: float = 0.4, horizon: float = 1.5,
                       steps_per_contact: float = 15.0, rebuild_every: int = 20,
                       checkpoint_every="sqrt") -> Experiment:
    """Loose random configurations (one per seed) settling under gravity in the box.

    Args:
        parameter: ``"bond_number"`` (``Bo_g``; the scene must have ``Bo_g > 0``
            so that cohesion is traced) or ``"mu"``.
        n_grains: grains per configuration.
        seeds: one configuration per seed, run as a batch with ``vmap``.
        initial_fraction: volume fraction of the loose start.
        horizon: integrated time in free-fall times of the initial height.
        steps_per_contact: ``dt`` = Hertz contact time at the largest impact speed / this.
        rebuild_every: neighbour rebuild period [steps] (out of the gradient).
    """
    mass, _, reduced = grain_constants(scene)
    k = scene.k_n * math.sqrt(scene.width)
    g = scene.gravity / scene.width
    sims, heights = [], []
    for seed in seeds:
        pos, ang, height = loose_configuration(scene, n_grains, initial_fraction, seed)
        heights.append(height)
        v = math.sqrt(2.0 * g * height)
        t_c = 2.94 * (1.25 * 0.5 * reduced / k) ** 0.4 * v**-0.2
        dt = t_c / steps_per_contact
        top = height + scene.aspect_ratio + 2.0
        sims.append(prepare_configuration(scene.replace(seed=seed), pos, ang,
                                          walls=box_walls(scene, top), gravity=True, dt=dt,
                                          extent=top))
    stack = lambda *x: jnp.stack(x)  # noqa: E731
    state = jax.tree_util.tree_map(stack, *[s.state for s in sims])
    fall = math.sqrt(2.0 * max(heights) / g)
    n = int(math.ceil(horizon * fall / dt))
    n = 20 * rebuild_every * int(math.ceil(n / (20 * rebuild_every)))  # 20 study segments
    info = dict(n_grains=n_grains, seeds=list(seeds), initial_fraction=initial_fraction,
                initial_height_w=max(heights), dt_s=dt, n_steps=n, rebuild_every=rebuild_every,
                proxy="phi_cm = sum A / (W * 2 <y>), centre-of-mass height proxy",
                setup="random sequential placement, uniform orientations, settling under "
                      "gravity in the box (bottom and side walls)")
    if parameter == "bond_number":
        if scene.bond_number <= 0:
            raise ConfigError("bond_number: the packing scene needs Bo_g > 0 to fit Bo_g")
        leaf, scale, label = "cohesion_acceleration", g, "Bo_g"
    elif parameter == "mu":
        leaf, scale, label = "mu", 1.0, "mu"
    else:
        raise ConfigError(f"parameter: must be 'bond_number' or 'mu', got {parameter!r}")
    return Experiment("packing", leaf, scene, Simulation(sims[0].model, sims[0].params, state),
                      n, _packing_observable, batched=True, checkpoint_every=checkpoint_every,
                      rebuild_every=rebuild_every, info=info, scale=scale, label=label)



# ---- how far can gradients be trusted: horizons, finite differences, grid ----------

_SEGMENTS: dict = {}


def _floating(x) -> bool:
    return jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)


def _segment_programs(exp: Experiment, length: int):
    """Jitted ``forward`` and forward-mode ``tangent`` advance of ``length`` steps."""
    model, observe, name, scale = exp.sim.model, exp.observe, exp.parameter, exp.scale
    key = (model, length, observe, name, exp.rebuild_every, exp.batched, scale)
    if key not in _SEGMENTS:
        def forward(log_value, params, initial, state):
            p = params.replace(**{name: scale * jnp.exp(log_value)})

            def one(s0, s):
                r = rollout(model, p, s, length, rebuild_every=exp.rebuild_every)
                return r.state, observe(p, s0, r.state)[0], r

            out = jax.vmap(one)(initial, state) if exp.batched else one(initial, state)
            return out

        def tangent(log_value, params, initial, state, t_state):
            # integer leaves carry float0 tangents; they travel as dummies between calls
            t_in = jax.tree_util.tree_map(
                lambda x, t: t if _floating(x) else np.zeros(np.shape(x), jax.dtypes.float0),
                state, t_state)
            f = lambda lv, s: forward(lv, params, initial, s)[:2]  # noqa: E731
            (s, y), (ts, ty) = jax.jvp(f, (log_value, state), (jnp.ones_like(log_value), t_in))
            ts = jax.tree_util.tree_map(lambda x, t: t if _floating(x) else x, s, ts)
            return s, y, ts, ty

        _SEGMENTS[key] = (jax.jit(forward), jax.jit(tangent))
    return _SEGMENTS[key]


def _trajectory(exp: Experiment, value: float, length: int, n_segments: int, tangents: bool):
    """Observable (per scene) at every segment end, and its derivative in log(value)."""
    forward, tangent = _segment_programs(exp, length)
    x = _log(exp, value)
    params, initial = exp.sim.params, exp.sim.state
    state = initial
    t_state = jax.tree_util.tree_map(jnp.zeros_like, state)
    ys, dys, growth = [], [], []
    for _ in range(n_segments):
        if tangents:
            state, y, t_state, dy = tangent(x, params, initial, state, t_state)
            dys.append(np.asarray(dy))
            growth.append(float(jnp.sqrt(jnp.mean(t_state.grains.position ** 2))))
        else:
            state, y, r = forward(x, params, initial, state)
            check(r, exp.name)
        ys.append(np.asarray(y))
    return np.array(ys), (np.array(dys) if tangents else None), np.array(growth)


def horizon_study(exp: Experiment, value: float, n_segments: int = 20,
                  fd_steps=(0.3, 0.1, 0.03), grid=None, out: Optional[str] = None) -> dict:
    """Compare the exact derivative of the observable with finite differences and a grid.

    The derivative ``d observable / d log(value)`` at every horizon ``k
    n_steps / n_segments`` comes from one forward-mode pass (tangents chained
    over segments; the same linearisation that ``jax.grad`` transposes, checked
    against the reverse-mode gradient at the full horizon). Central finite
    differences of the seed mean use steps ``fd_steps`` in ``log(value)``; the
    grid (forward runs only) gives the large-scale slope. ``position_tangent``
    is the rms of ``d position / d log(value)`` [w]: its growth with the
    horizon measures the chaos.
    """
    length = exp.n_steps // n_segments
    if length * n_segments != exp.n_steps:
        raise ValueError(f"n_segments: {n_segments} does not divide the horizon {exp.n_steps}")
    if exp.rebuild_every and length % exp.rebuild_every:
        raise ValueError("n_segments: segments must hold whole rebuild periods")
    t0 = time.perf_counter()
    y, dy, growth = _trajectory(exp, value, length, n_segments, tangents=True)
    mean_axes = tuple(range(1, y.ndim))
    exact = dy.mean(axis=mean_axes) if dy.ndim > 1 else dy
    fd = {}
    for h in fd_steps:
        up = _trajectory(exp, value * math.exp(h), length, n_segments, False)[0]
        down = _trajectory(exp, value * math.exp(-h), length, n_segments, False)[0]
        slope = (up - down) / (2.0 * h)
        fd[h] = slope.mean(axis=mean_axes) if slope.ndim > 1 else slope
    grid = np.geomspace(value / 10.0, value * 10.0, 9) if grid is None else np.asarray(grid)
    curves = np.array([_trajectory(exp, v, length, n_segments, False)[0] for v in grid])
    curves = curves.mean(axis=tuple(range(2, curves.ndim))) if curves.ndim > 2 else curves
    grid_slope = np.array([np.polyfit(np.log(grid[2:7]), curves[2:7, k], 1)[0]
                           for k in range(n_segments)])
    # reverse mode at the full horizon, for the record: d loss / d log = 2 (y - T) / T^2 dy
    target = 1.1 * float(y[-1].mean())
    ev = evaluate(exp, value, target)
    reverse = ev.gradient * target**2 / (2.0 * (ev.observable - target))
    horizons = [length * (k + 1) for k in range(n_segments)]
    result = dict(
        value=value, value_name=exp.value_name, horizons=horizons,
        time_s=[h * float(np.asarray(exp.sim.params.dt).reshape(-1)[0]) for h in horizons],
        observable=y.mean(axis=mean_axes).tolist() if y.ndim > 1 else y.tolist(),
        exact_derivative=exact.tolist(), reverse_mode_at_full_horizon=reverse,
        finite_difference={str(h): v.tolist() for h, v in fd.items()},
        grid=grid.tolist(), grid_observable=curves.tolist(), grid_slope=grid_slope.tolist(),
        position_tangent=growth.tolist(),
        sign_agreement={str(h): float(np.mean(np.sign(v) == np.sign(exact))) for h, v in fd.items()},
        seconds=time.perf_counter() - t0)
    if out is not None:
        os.makedirs(out, exist_ok=True)
        _plot_study(result, os.path.join(out, "gradient_study.png"))
    return result


def _plot_study(study: dict, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = np.asarray(study["horizons"])
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    ax[0].plot(h, study["exact_derivative"], "k.-", label="exact (AD)")
    for step, v in study["finite_difference"].items():
        ax[0].plot(h, v, "--", label=f"central FD, step {step}")
    ax[0].plot(h, study["grid_slope"], ":", lw=2, label="grid slope")
    ax[0].set(xlabel="horizon [steps]", ylabel=f"d obs / d log {study['value_name']}")
    ax[0].set_yscale("symlog", linthresh=1e-3)
    ax[0].legend(fontsize=7)
    ax[1].semilogy(h, study["position_tangent"], "k.-")
    ax[1].set(xlabel="horizon [steps]", ylabel="rms d position / d log value [w]")
    grid = np.asarray(study["grid"])
    curves = np.asarray(study["grid_observable"])
    for k in sorted({len(h) // 4, len(h) // 2, len(h) - 1}):
        ax[2].semilogx(grid, curves[:, k], "o-", ms=3, label=f"{h[k]} steps")
    ax[2].set(xlabel=study["value_name"], ylabel="observable (seed mean)")
    ax[2].legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)

# ---- output and command line ---------------------------------------------------------

UNITS = {"gamma_n": "1/s", "mu": "1", "Bo_g": "1"}
OBSERVABLES = {"restitution": "restitution coefficient e", "friction": "sliding distance [w]",
               "packing": "volume fraction proxy phi_cm"}


def plot_loss_curve(result: Calibration, path: str):
    """Loss, observable and parameter against iteration (PNG, matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.history
    it = np.arange(len(h["loss"]))
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    ax[0].semilogy(it, np.maximum(np.asarray(h["loss"], float), 1e-300), "o-", ms=3)
    ax[0].set(xlabel="iteration", ylabel="loss (relative error)$^2$", title=result.experiment)
    ax[1].plot(it, h["observable"], "o-", ms=3)
    ax[1].axhline(result.target, color="k", lw=0.8)
    ax[1].axhspan(result.target * (1 - result.tolerance), result.target * (1 + result.tolerance),
                  color="0.85")
    ax[1].set(xlabel="iteration", ylabel=OBSERVABLES.get(result.experiment, "observable"))
    ax[2].semilogy(it, h["value"], "o-", ms=3)
    ax[2].set(xlabel="iteration", ylabel=f"{result.parameter} [{UNITS.get(result.parameter, '-')}]",
              title=result.method)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(result: Calibration, exp: Experiment, out: str, extra: Optional[dict] = None):
    """``summary.json`` and ``loss_curve.png`` in directory ``out``."""
    os.makedirs(out, exist_ok=True)
    summary = dict(result.to_dict(), observable_name=OBSERVABLES.get(exp.name),
                   parameter_unit=UNITS.get(exp.value_name), setup=exp.info,
                   scene=dataclasses.asdict(exp.scene),
                   units="lengths in grain widths w, time in s, mass in kg; gamma_n [1/s]")
    if extra:
        summary.update(extra)
    tmp = os.path.join(out, ".summary.json.tmp")
    with open(tmp, "w") as fh:
        json.dump(summary, fh, indent=2, default=_json_default)
    os.replace(tmp, os.path.join(out, "summary.json"))
    plot_loss_curve(result, os.path.join(out, "loss_curve.png"))


def _json_default(x):
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ConfigError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxdem calibrate", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="experiment", required=True, parser_class=_Parser)
    common = dict(lr=("--lr", float, 0.15, "Adam learning rate on log(parameter)"),
                  iters=("--max-iter", int, 200, "optimiser iterations at most"))

    def add(name, help_, target, initial, tol):
        q = sub.add_parser(name, help=help_)
        q.add_argument("--target", type=float, default=target[0], help=target[1])
        q.add_argument("--initial", type=float, default=initial[0], help=initial[1])
        q.add_argument("--tolerance", type=float, default=tol, help="relative tolerance")
        q.add_argument("--out", required=True, help="output directory")
        for flag, typ, default, text in common.values():
            q.add_argument(flag, type=typ, default=default, help=f"{text} (default {default})")
        return q

    add("restitution", "gamma_n giving a target restitution coefficient (head-on rods)",
        (0.6, "restitution coefficient in (0, 1)"),
        (None, "initial gamma_n [1/s] (default: the scene's, 300)"), 0.01)
    q = add("friction", "mu giving a target sliding distance of a pushed rod",
            (None, "sliding distance [w] (default: the distance at --reference-mu)"),
            (1.5, "initial mu"), 0.02)
    q.add_argument("--reference-mu", type=float, default=0.5,
                   help="mu whose distance is the target when --target is not given")
    q = add("packing", "mu (or Bo_g) giving a target volume fraction of a settled loose packing",
            (None, "volume fraction proxy phi_cm (default: the one at --reference)"),
            (None, "initial parameter value (default: reference x 3)"), 0.005)
    q.add_argument("--parameter", choices=("mu", "bond"), default="mu")
    q.add_argument("--reference", type=float, default=None,
                   help="parameter value whose phi_cm is the target (default mu 0.5 / Bo_g 10)")
    q.add_argument("--grains", type=int, default=48, help="grains per configuration")
    q.add_argument("--seeds", type=int, default=4, help="configurations averaged (vmap)")
    q.add_argument("--horizon", type=float, default=1.5, help="free-fall times integrated")
    q.add_argument("--study", action="store_true",
                   help="also compare gradients with finite differences over horizons and "
                        "with a grid search (slow)")
    return p


def _validate(args):
    def positive(name, value):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{name}: must be > 0, got {value}")

    positive("initial", args.initial)
    positive("tolerance", args.tolerance)
    positive("lr", args.lr)
    if args.max_iter < 1:
        raise ConfigError(f"max-iter: must be >= 1, got {args.max_iter}")
    if args.experiment in ("restitution", "packing") and args.target is not None:
        if not 0.0 < args.target < 1.0:
            raise ConfigError(f"target: must lie in (0, 1), got {args.target}")
    if args.experiment == "friction":
        positive("target", args.target)
        positive("reference-mu", args.reference_mu)
    if args.experiment == "packing":
        positive("reference", args.reference)
        positive("horizon", args.horizon)
        if args.grains < 2 or args.seeds < 1:
            raise ConfigError(f"grains/seeds: need >= 2 grains and >= 1 seed, got "
                              f"{args.grains}/{args.seeds}")
    from .cli import check_output_dir

    check_output_dir(args.out, "out")


def run(args) -> Calibration:
    """Run one experiment from parsed arguments and write its report."""
    extra = {"command": "jaxdem calibrate " + " ".join(args.argv)}
    bracket = fd_step = None
    if args.experiment == "restitution":
        exp = restitution_experiment()
        target, initial = args.target, args.initial or exp.value()
    elif args.experiment == "friction":
        exp = friction_experiment()
        target = args.target or evaluate(exp, args.reference_mu).observable
        initial = args.initial
        extra["reference_mu"] = None if args.target else args.reference_mu
    else:
        bond = args.parameter == "bond"
        exp = packing_experiment(PACKING_SCENE if bond else PACKING_SCENE.replace(bond_number=0.0),
                                 "bond_number" if bond else "mu", n_grains=args.grains,
                                 seeds=tuple(range(args.seeds)), horizon=args.horizon)
        reference = args.reference or (20.0 if bond else 0.5)
        target = args.target or evaluate(exp, reference).observable
        initial = args.initial or 3.0 * reference
        bracket, fd_step = (reference / 10.0, reference * 10.0), 0.1
        extra["reference"] = reference
        if args.study:
            extra["study"] = horizon_study(exp, reference, out=args.out)
    result = calibrate(exp, target, initial, args.tolerance, args.lr, args.max_iter,
                       fd_step=fd_step, bracket=bracket)
    write_report(result, exp, args.out, extra)
    return result


def main(argv=None) -> int:
    """``jaxdem calibrate {restitution,friction,packing} ... --out DIR``; exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = _parser().parse_args(argv)
        _validate(args)
    except ConfigError as exc:
        print(f"jaxdem calibrate: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    args.argv = argv
    result = run(args)
    print(f"{result.experiment}: {result.parameter} = {result.value:.6g} "
          f"{UNITS.get(result.parameter, '')} gives {result.observable:.6g} "
          f"(target {result.target:.6g}, relative error {result.relative_error:.2%}, "
          f"{result.iterations} iterations, {result.method}, "
          f"{'converged' if result.converged else 'NOT converged'}); wrote {args.out}")
    return 0 if result.converged else 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

"""How far can gradients be trusted: exact derivatives against finite
differences and a grid search, at every horizon of one trajectory.

The exact derivative of the observable at every horizon comes from one
forward-mode pass (``jax.jvp`` of a compiled segment, tangents chained on the
host): the same linearisation that ``jax.grad`` transposes, at the cost of
about two forward runs for all horizons at once. It is checked against the
reverse-mode gradient at the full horizon.
"""

from __future__ import annotations

import math
import os
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .rollout import check, rollout
from .fit import Experiment, _log, evaluate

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
        sign_agreement={str(h): float(np.mean(np.sign(v) == np.sign(exact)))
                        for h, v in fd.items()},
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
    series = [("exact (AD)", study["exact_derivative"], "k")]
    series += [(f"central FD, step {k}", v, None) for k, v in study["finite_difference"].items()]
    series += [("grid slope", study["grid_slope"], "r")]
    for label, values, color in series:
        v = np.asarray(values, float)
        line, = ax[0].semilogy(h, np.abs(v), "-", color=color, label=label)
        neg = v < 0
        ax[0].plot(h[neg], np.abs(v[neg]), "o", mfc="none", color=line.get_color(), ms=4)
        ax[0].plot(h[~neg], np.abs(v[~neg]), "o", color=line.get_color(), ms=3)
    ax[0].set(xlabel="horizon [steps]",
              ylabel=f"|d obs / d log {study['value_name']}| (open: negative)")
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

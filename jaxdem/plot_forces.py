"""Force chains and the Janssen profile per aspect ratio, from a result file.

- ``fig6_force_chains.png`` (needs frames, :mod:`jaxdem.io.frames`: the last frame of
  each point carries its contacts): every contact drawn as segments from its
  contact point to the centres of the grains it joins (one segment for a wall
  contact), line width proportional to the normal force (one scale per panel,
  :data:`MAX_WIDTH` points for its largest force, stated in its title), compression in
  black, cohesive tension in red; grains in light grey beneath. One row per
  ``d``, the smallest and the largest ``Bo_g`` of that ``d`` side by side
  (``Bo_g = 0`` and ``10^4`` in the paper's grid).
- ``fig7_janssen.png``: the paper's Fig. 5 one panel per ``d``: pressure
  ``tr sigma_bar`` [N/m] against depth ``x = h / W`` for each ``Bo_g``, with the
  fitted ``sigma_m (1 - exp(-x / h_s))`` (open markers: points left out of the fit).

Host-only (numpy, matplotlib through the Agg canvas).
"""

from __future__ import annotations

import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

MAX_WIDTH = 4.0  # [pt] line width of the largest normal force in a figure


def chain_segments(frame: dict):
    """Segments of a frame's contacts and the normal force each stands for.

    Returns ``(segments (S, 2, 2) [w], forces (S,) [N])``: for contact ``c``
    between grains ``i < j``, ``point -> centre_i`` and ``point -> centre_j``;
    against a wall (``j >= N``), ``point -> centre_i`` alone.
    """
    pos = np.asarray(frame["position"], float)
    n = pos.shape[0]
    pairs = np.asarray(frame["contact_pair"], int).reshape(-1, 2)
    point = np.asarray(frame["contact_point"], float).reshape(-1, 2)
    force = np.asarray(frame["contact_force"], float).reshape(-1)
    segs = [np.stack([point, pos[pairs[:, 0]]], 1)]
    forces = [force]
    grain = pairs[:, 1] < n
    segs.append(np.stack([point[grain], pos[pairs[grain, 1]]], 1))
    forces.append(force[grain])
    return np.concatenate(segs), np.concatenate(forces)


def draw_chains(ax, frame: dict, half_length: float, box_width: float, force_scale: float):
    """Grains in grey and the force chains of ``frame`` on ``ax``; returns the
    :class:`LineCollection` (widths ``MAX_WIDTH |F| / force_scale`` points)."""
    from .plot import stadium_polygons

    act = np.asarray(frame["active"], bool)
    polys = stadium_polygons(np.asarray(frame["position"])[act], np.asarray(frame["angle"])[act],
                             np.full(int(act.sum()), half_length))
    ax.add_collection(PolyCollection(polys, facecolors="0.88", edgecolors="0.6", linewidths=0.2))
    segs, forces = chain_segments(frame)
    widths = MAX_WIDTH * np.abs(forces) / force_scale if force_scale > 0 else np.zeros_like(forces)
    colours = np.where(forces[:, None] >= 0, np.array([[0.0, 0.0, 0.0, 1.0]]),
                       np.array([[0.85, 0.1, 0.1, 1.0]]))
    lines = LineCollection(segs, linewidths=widths, colors=colours, capstyle="round")
    ax.add_collection(lines)
    top = float(np.max(polys[..., 1])) if polys.size else 1.0
    ax.plot([0, 0, box_width, box_width], [1.05 * top, 0, 0, 1.05 * top], color="0.3", lw=1.5)
    ax.set_xlim(-0.03 * box_width, 1.03 * box_width)
    ax.set_ylim(-0.03 * box_width, 1.08 * top)
    ax.set_aspect("equal")
    return lines


def _last_frames(path_h5: str) -> tuple:
    from .io.frames import scene_frames
    from .io.results import open_result

    data = open_result(path_h5)
    rows = range(np.asarray(data["aspect"]).reshape(-1).shape[0])
    return data, [scene_frames(data, b)[-1] for b in rows]


def force_chain_figure(data: dict, frames: list) -> Figure:
    """Rows of ``d``, columns: the smallest and the largest ``Bo_g`` of each ``d``."""
    from .plot import _bond_text, _box_width

    aspect = np.asarray(data["aspect"], float).reshape(-1)
    bond = np.asarray(data["bond"], float).reshape(-1)
    box = _box_width({"measure": {k[8:]: v for k, v in data.items() if k.startswith("measure/")},
                      "config": data.get("config", ""), "aspect": aspect})
    ds = sorted(set(aspect.tolist()))
    columns = []
    for d in ds:
        rows = np.flatnonzero(aspect == d)
        pick = [rows[np.argmin(bond[rows])], rows[np.argmax(bond[rows])]]
        columns.append(sorted(set(pick), key=lambda b: bond[b]))
    n_col = max(len(c) for c in columns)
    fig = Figure(figsize=(4.2 * n_col + 0.4, 3.0 * len(ds) + 0.8), layout="constrained")
    axes = fig.subplots(len(ds), n_col, squeeze=False)
    for r, (d, picks) in enumerate(zip(ds, columns)):
        for c in range(n_col):
            ax = axes[r][c]
            if c >= len(picks):
                ax.set_visible(False)
                continue
            b = picks[c]
            force = np.abs(np.asarray(frames[b]["contact_force"], float))
            scale = float(force.max()) if force.size else 0.0
            draw_chains(ax, frames[b], 0.5 * (d - 1.0), float(box[b]), scale)
            ax.set_title(rf"$d = {d:g}$, $Bo_g = {_bond_text(bond[b])}$: {force.size} contacts, "
                         f"{MAX_WIDTH:g} pt = {scale:.2g} N", fontsize=8)
            ax.set_xlabel(r"$x$ [$w$]")
        axes[r][0].set_ylabel(r"$y$ [$w$]")
    fig.suptitle("Normal contact forces: line width, from each contact point to the grain "
                 "centres (black: compression, red: cohesive tension)", fontsize=9)
    return fig


def fig_force_chains(path_h5: str, out_dir: str):
    """``fig6_force_chains.png`` of a result with frames; None when it has none."""
    from .plot import _save

    data, frames = _last_frames(path_h5)
    if "frames/count" not in data:
        return None
    return _save(force_chain_figure(data, frames), out_dir, "fig6_force_chains.png")


def fig_janssen(data: dict, out_dir: str) -> str:
    """``fig7_janssen.png``: pressure against depth with the Janssen fit, one panel per d."""
    from .plot import _bond_text, _order, _panels_by_aspect, _save, depth_axes, profile_with_fit

    m, aspect, bond = data["measure"], data["aspect"], data["bond"]
    x = np.asarray(m["pressure_depth"])
    fitted = np.asarray(m.get("pressure_fitted", np.isfinite(m["pressure_profile"])), bool)
    xs = np.linspace(0.0, float(np.nanmax(x)) if x.size else 1.0, 200)
    n_d = len(set(aspect.tolist()))
    fig = Figure(figsize=(4.0 * n_d + 0.6, 3.9), layout="constrained")
    ds, axes = _panels_by_aspect(fig, aspect)
    for d, ax in zip(ds, axes):
        for i, b in enumerate(b for b in _order(aspect, bond) if aspect[b] == d):
            profile_with_fit(ax, m, b, x, xs, fitted, f"C{i % 10}",
                             rf"$Bo_g = {_bond_text(bond[b])}$", ms=4)
        ax.set_title(rf"$d = {d:g}$")
        depth_axes(ax)
    axes[0].set_ylabel(r"pressure tr$\,\bar\sigma$ [N/m]")
    fig.suptitle(r"Janssen: $\sigma = \sigma_m (1 - e^{-x/h_s})$ fitted (lines); "
                 "open markers not fitted", fontsize=9)
    return _save(fig, out_dir, "fig7_janssen.png")

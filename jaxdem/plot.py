"""The paper's figures 1-5 from a result file (SPEC 5 HDF5 layout), as PNG.

``plot_file(path, out_dir)`` reads ``aspect (B)``, ``bond (B)``,
``state/position (B, N, 2)``, ``state/angle (B, N)``, ``state/active (B, N)``
(and ``state/half_length (B, N)`` [w] if present; else every grain has the
scene's ``d``), the ``measure/`` group and the root attribute ``width`` (``w`` [m]) and writes

- ``fig1_packing.png``: final packings, grains drawn as stadia coloured by
  orientation (up to four scenes);
- ``fig2a_density_profiles.png``: volume fraction against ``y / y_max``;
- ``fig2b_volume_fraction.png``: bulk volume fraction against ``d`` per
  ``Bo_g`` (only when the file holds several ``d``);
- ``fig3_orientation.png``: ``f(theta)``, one panel per ``d``;
- ``fig4_principal_polar.png``: polar ``P(phi)`` of the major principal
  stress direction, one panel per ``d``;
- ``fig5_pressure.png``: ``tr(sigma_bar)`` against ``x = h / W`` with the
  Janssen fits;
- with ``forces=True`` (``jaxdem plot --forces``), ``fig6_force_chains.png``
  (results with frames) and ``fig7_janssen.png`` (one panel per ``d``):
  :mod:`jaxdem.plot_forces`.

``jaxdem plot FILE --movie OUT.mp4`` draws the frames instead: :mod:`jaxdem.movie`.

Host-only (numpy, h5py, matplotlib through the Agg canvas; the global pyplot
backend is left alone). Never imported by jitted code.
"""

from __future__ import annotations

import math
import os
import sys

import h5py
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MAX_SNAPSHOTS = 4
_MARKERS = ("o", "s", "^", "D", "v", "P", "X")
_PI_TICKS = ([0, math.pi / 4, math.pi / 2, 3 * math.pi / 4, math.pi],
             ["0", r"$\pi/4$", r"$\pi/2$", r"$3\pi/4$", r"$\pi$"])


def read_for_plot(path: str) -> dict:
    """The datasets the figures need, as numpy arrays (``box_width`` per scene [w])."""
    with h5py.File(path, "r") as f:
        data = {
            "aspect": np.atleast_1d(f["aspect"][()]).astype(float),
            "bond": np.atleast_1d(f["bond"][()]).astype(float),
            "position": f["state/position"][()],
            "angle": f["state/angle"][()],
            "active": f["state/active"][()].astype(bool),
            "half_length": f["state/half_length"][()] if "state/half_length" in f else None,
            "width": np.asarray(f.attrs.get("width", np.nan), float),
            "config": f.attrs.get("config", ""),
        }
        data["measure"] = {k: f["measure"][k][()] for k in f["measure"]} if "measure" in f else {}
    data["box_width"] = _box_width(data)
    return data


def _box_width(data: dict) -> np.ndarray:
    m = data["measure"]
    if "box_width" in m:
        return np.asarray(m["box_width"], float).reshape(-1)
    factor = 20.0
    config = data["config"]
    if isinstance(config, bytes):
        config = config.decode()
    try:
        table = tomllib.loads(config) if config else {}
        factor = float(table.get("box_width_factor", table.get("scene", {}).get(
            "box_width_factor", factor)))
    except (tomllib.TOMLDecodeError, TypeError, ValueError, AttributeError):
        pass
    return factor * data["aspect"]


def _label(d, bo) -> str:
    return rf"$d = {d:g}$, $Bo_g = {_bond_text(bo)}$"


def _bond_text(bo) -> str:
    if bo == 0:
        return "0"
    e = math.log10(bo)
    return rf"10^{{{e:.0f}}}" if abs(e - round(e)) < 1e-9 else f"{bo:g}"


def _styles(aspect, bond):
    """Colour per d, marker per d, marker size growing with Bo_g (as the paper's Fig. 2a)."""
    ds = sorted(set(aspect.tolist()))
    bos = sorted(set(bond.tolist()))
    colours = {d: f"C{i % 10}" for i, d in enumerate(ds)}
    markers = {d: _MARKERS[i % len(_MARKERS)] for i, d in enumerate(ds)}
    sizes = {bo: 4.0 + 3.0 * i for i, bo in enumerate(bos)}
    return ds, bos, colours, markers, sizes


def _order(aspect, bond):
    return sorted(range(len(aspect)), key=lambda b: (aspect[b], bond[b]))


def stadium_polygons(position, angle, half_length, radius=0.5, n_arc=10):
    """(N, 2 n_arc + 2, 2) outlines of stadia [w]: two half circles joined by straight sides."""
    t = np.linspace(-0.5 * np.pi, 0.5 * np.pi, n_arc + 1)
    arc = np.stack([np.cos(t), np.sin(t)], -1) * radius  # right cap, body frame
    a = np.asarray(half_length, float).reshape(-1, 1, 1)
    right = arc[None] + np.concatenate([a, np.zeros_like(a)], -1)
    left = -arc[None] - np.concatenate([a, np.zeros_like(a)], -1)
    outline = np.concatenate([right, left], axis=1)  # (N, P, 2)
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x = position[:, None, 0] + outline[..., 0] * c - outline[..., 1] * s
    y = position[:, None, 1] + outline[..., 0] * s + outline[..., 1] * c
    return np.stack([x, y], -1)


def _save(fig: Figure, out_dir: str, name: str) -> str:
    path = os.path.join(out_dir, name)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120)
    return path


def fig_packing(data: dict, out_dir: str) -> str:
    """Fig. 1: final packings coloured by orientation (up to ``MAX_SNAPSHOTS`` scenes)."""
    return _save(packing_figure(data), out_dir, "fig1_packing.png")


def snapshot(result_path: str, png_path: str) -> str:
    """Fig. 1 of a result file written to ``png_path`` (the CLI's progress snapshots)."""
    fig = packing_figure(read_for_plot(result_path))
    FigureCanvasAgg(fig)
    os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
    fig.savefig(png_path, dpi=120)
    return png_path


def packing_figure(data: dict) -> Figure:
    """The figure of :func:`fig_packing` (stadia coloured by orientation, walls in grey)."""
    aspect, bond = data["aspect"], data["bond"]
    members = _order(aspect, bond)
    if len(members) > MAX_SNAPSHOTS:  # spread the choice over the sweep
        members = [members[i] for i in np.linspace(0, len(members) - 1, MAX_SNAPSHOTS).astype(int)]
    n = len(members)
    polygons, tops = {}, []
    for b in members:
        act = data["active"][b]
        pos, ang = data["position"][b][act], np.mod(data["angle"][b][act], np.pi)
        if data["half_length"] is not None:  # optional per-grain shapes
            half = data["half_length"][b][act]
        else:  # SPEC 5 layout: every grain of a scene has the scene's aspect ratio
            half = np.full(pos.shape[0], 0.5 * (aspect[b] - 1.0))
        polygons[b] = (stadium_polygons(pos, ang, half), ang)
        top = float(np.max(polygons[b][0][..., 1])) if pos.size else 1.0
        tops.append(top / data["box_width"][b])
    # panel shape follows the tallest pile (height / box width), within readable limits
    panel_w = 3.4 if n > 1 else 4.5
    panel_h = float(np.clip(1.1 * max(tops) * panel_w, 1.6, 8.0))
    fig = Figure(figsize=(panel_w * n + 1.2, panel_h + 1.3), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    collection = None
    for ax, b in zip(axes, members):
        polys, ang = polygons[b]
        edge = 0.15 * min(1.0, math.sqrt(1000.0 / max(len(polys), 1)))  # thin for big piles
        collection = PolyCollection(polys, array=ang, cmap="twilight", clim=(0.0, np.pi),
                                    edgecolors="k", linewidths=edge)
        ax.add_collection(collection)
        width = data["box_width"][b]
        top = float(np.max(polys[..., 1])) if polys.size else 1.0
        ax.plot([0, 0, width, width], [1.05 * top, 0, 0, 1.05 * top], color="0.3", lw=2.0)
        ax.set_xlim(-0.03 * width, 1.03 * width)
        ax.set_ylim(-0.03 * width, 1.08 * top)
        ax.set_aspect("equal")
        ax.set_xlabel(r"$x$ [$w$]")
        ax.set_title(_label(aspect[b], bond[b]), fontsize=10)
    axes[0].set_ylabel(r"$y$ [$w$]")
    w = float(np.ravel(data["width"])[0]) if np.size(data["width"]) else np.nan
    if np.isfinite(w):
        fig.suptitle(f"Final packings (grain width w = {w * 1e3:g} mm)")
    if collection is not None:
        bar = fig.colorbar(collection, ax=list(axes), shrink=0.8)
        bar.set_ticks(_PI_TICKS[0][::2], labels=_PI_TICKS[1][::2])
        bar.set_label(r"orientation $\theta$ [rad]")
    return fig


def fig_density_profiles(data: dict, out_dir: str) -> str:
    """Fig. 2a: volume fraction against normalised height."""
    m, aspect, bond = data["measure"], data["aspect"], data["bond"]
    _, _, colours, markers, sizes = _styles(aspect, bond)
    height = np.asarray(m["density_depth"])
    fig = Figure(figsize=(5.5, 5.0), layout="constrained")
    ax = fig.add_subplot()
    for b in _order(aspect, bond):
        d, bo = aspect[b], bond[b]
        ax.plot(m["density_profile"][b], height, marker=markers[d], ms=sizes[bo], ls="-",
                lw=0.8, color=colours[d], mfc="none", label=_label(d, bo))
    ax.set_xlabel(r"volume fraction $\phi$")
    ax.set_ylabel(r"height $y / y_{max}$")
    ax.set_ylim(0, 1)
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("Density profiles")
    return _save(fig, out_dir, "fig2a_density_profiles.png")


def fig_volume_fraction(data: dict, out_dir: str) -> str:
    """Fig. 2b: bulk volume fraction against aspect ratio, one line per Bond number."""
    m, aspect, bond = data["measure"], data["aspect"], data["bond"]
    _, bos, _, _, _ = _styles(aspect, bond)
    fig = Figure(figsize=(5.5, 4.2), layout="constrained")
    ax = fig.add_subplot()
    for i, bo in enumerate(bos):
        sel = np.flatnonzero(bond == bo)
        sel = sel[np.argsort(aspect[sel])]
        ax.plot(aspect[sel], m["packing_fraction"][sel], marker=_MARKERS[i % len(_MARKERS)],
                ms=7, label=rf"$Bo_g = {_bond_text(bo)}$")
    ax.set_xlabel(r"aspect ratio $d$")
    ax.set_ylabel(r"bulk volume fraction $\phi$")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Volume fraction against elongation")
    return _save(fig, out_dir, "fig2b_volume_fraction.png")


def _panels_by_aspect(fig: Figure, aspect, polar=False):
    ds = sorted(set(aspect.tolist()))
    kw = {"projection": "polar"} if polar else {}
    axes = [fig.add_subplot(1, len(ds), i + 1, **kw) for i in range(len(ds))]
    return ds, axes


def fig_orientation(data: dict, out_dir: str) -> str:
    """Fig. 3: orientation distributions, one panel per aspect ratio."""
    m, aspect, bond = data["measure"], data["aspect"], data["bond"]
    edges = np.asarray(m["orientation_bins"])
    centres = 0.5 * (edges[1:] + edges[:-1])
    n_d = len(set(aspect.tolist()))
    fig = Figure(figsize=(4.2 * n_d + 0.5, 3.8), layout="constrained")
    ds, axes = _panels_by_aspect(fig, aspect)
    for d, ax in zip(ds, axes):
        for b in _order(aspect, bond):
            if aspect[b] != d:
                continue
            ax.plot(centres, m["orientation_hist"][b], marker="o", ms=4,
                    label=rf"$Bo_g = {_bond_text(bond[b])}$")
        ax.axhline(1.0 / np.pi, color="0.5", ls=":", lw=1, label="uniform")
        ax.set_xticks(*_PI_TICKS)
        ax.set_xlim(0, np.pi)
        ax.set_ylim(bottom=0)
        ax.set_xlabel(r"orientation $\theta$ [rad]")
        ax.set_title(rf"$d = {d:g}$")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel(r"$f(\theta)$ [1/rad]")
    return _save(fig, out_dir, "fig3_orientation.png")


def fig_principal(data: dict, out_dir: str) -> str:
    """Fig. 4: polar distribution of the major principal stress direction."""
    m, aspect, bond = data["measure"], data["aspect"], data["bond"]
    n_bins = np.asarray(m["principal_hist"]).shape[-1]
    edges = np.asarray(m.get("principal_bins", np.linspace(0, np.pi, n_bins + 1)))
    centres = 0.5 * (edges[1:] + edges[:-1])
    phi = np.concatenate([centres, centres + np.pi, centres[:1] + 2 * np.pi])
    n_d = len(set(aspect.tolist()))
    fig = Figure(figsize=(4.2 * n_d + 0.5, 4.4), layout="constrained")
    ds, axes = _panels_by_aspect(fig, aspect, polar=True)
    for d, ax in zip(ds, axes):
        for b in _order(aspect, bond):
            if aspect[b] != d:
                continue
            p = np.asarray(m["principal_hist"][b])
            ax.plot(phi, np.concatenate([p, p, p[:1]]), lw=1.5,
                    label=rf"$Bo_g = {_bond_text(bond[b])}$")
        ax.set_title(rf"$d = {d:g}$: $P(\phi)$ [1/rad]", fontsize=10)
        ax.set_xticks(np.arange(0, 2 * np.pi, np.pi / 4))
        ax.set_xticklabels(["0", "", r"$\pi/2$ (vertical)", "", r"$\pi$", "", r"$3\pi/2$", ""])
        ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(-0.1, -0.12))
    fig.suptitle(r"Direction $\phi$ of the larger principal stress (against the horizontal)")
    return _save(fig, out_dir, "fig4_principal_polar.png")


def profile_with_fit(ax, m: dict, b: int, x, xs, fitted, colour: str, label: str, ms=5):
    """Scene ``b``'s pressure profile (filled: fitted points) and its Janssen curve on
    ``ax``; returns ``(sigma_m [N/m], h_s / W)``."""
    p = np.asarray(m["pressure_profile"][b], float)
    use = fitted[b] & np.isfinite(p)
    ax.plot(x[use], p[use], "o", color=colour, ms=ms, label=label)
    rest = ~use & np.isfinite(p)
    ax.plot(x[rest], p[rest], "o", color=colour, ms=ms, mfc="none")
    sm, hs = float(m["janssen_sigma_m"][b]), float(m["janssen_hs_over_w"][b])
    if np.isfinite(sm) and np.isfinite(hs) and hs > 0:
        ax.plot(xs, sm * -np.expm1(-xs / hs), "-", color=colour, lw=1.2)
    return sm, hs


def depth_axes(ax):
    """Axes of a pressure profile: depth from 0, pressure from 0, grid, legend."""
    ax.set_xlabel(r"depth $x = h / W$")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def fig_pressure(data: dict, out_dir: str) -> str:
    """Fig. 5: pressure against depth with the Janssen fits."""
    m, aspect, bond = data["measure"], data["aspect"], data["bond"]
    x = np.asarray(m["pressure_depth"])
    fitted = np.asarray(m.get("pressure_fitted", np.isfinite(m["pressure_profile"])), bool)
    fig = Figure(figsize=(6.0, 4.6), layout="constrained")
    ax = fig.add_subplot()
    xs = np.linspace(0.0, float(np.nanmax(x)) if x.size else 1.0, 200)
    for i, b in enumerate(_order(aspect, bond)):
        sm, hs = profile_with_fit(ax, m, b, x, xs, fitted, f"C{i % 10}",
                                  _label(aspect[b], bond[b]))
        if np.isfinite(sm) and np.isfinite(hs) and hs > 0:
            ax.plot([], [], "-", color=f"C{i % 10}", lw=1.2,
                    label=rf"fit: $\sigma_m$ = {sm:.3g} N/m, $h_s/W$ = {hs:.2f}")
    depth_axes(ax)
    ax.set_ylabel(r"pressure tr$\,\bar\sigma$ [N/m]")
    ax.set_title(r"Pressure profiles and $\sigma = \sigma_m (1 - e^{-x/h_s})$ (open: not fitted)",
                 fontsize=9)
    return _save(fig, out_dir, "fig5_pressure.png")


def plot_file(path_h5: str, out_dir: str, forces: bool = False) -> list:
    """Write the paper's figures for a result file; returns the PNG paths.
    ``forces``: also the force chains and the Janssen figure per ``d``."""
    os.makedirs(out_dir, exist_ok=True)
    data = read_for_plot(path_h5)
    paths = [fig_packing(data, out_dir)]
    m = data["measure"]
    if "density_profile" in m:
        paths.append(fig_density_profiles(data, out_dir))
    if "packing_fraction" in m and len(set(data["aspect"].tolist())) > 1:
        paths.append(fig_volume_fraction(data, out_dir))
    if "orientation_hist" in m:
        paths.append(fig_orientation(data, out_dir))
    if "principal_hist" in m:
        paths.append(fig_principal(data, out_dir))
    if "pressure_profile" in m:
        paths.append(fig_pressure(data, out_dir))
    if forces:
        from .plot_forces import fig_force_chains, fig_janssen

        chains = fig_force_chains(path_h5, out_dir)
        paths += [chains] if chains else []
        if "pressure_profile" in m:
            paths.append(fig_janssen(data, out_dir))
    return paths

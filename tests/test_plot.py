"""plot_file draws every figure of the paper from a small SPEC 5 result file."""

import h5py
import numpy as np
import pytest

from jaxdem.plot import plot_file, read_for_plot, stadium_polygons

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _scene_grains(d, n, rng, n_slots):
    """Rods on a loose grid in a box of width 20 d, random orientations [w, rad]."""
    width = 20.0 * d
    per_row = int(width // (d + 0.5))
    pos = np.full((n_slots, 2), -10.0)
    ang = np.zeros(n_slots)
    act = np.zeros(n_slots, bool)
    for k in range(n):
        row, col = divmod(k, per_row)
        pos[k] = ((col + 0.5) * width / per_row, 0.5 * d + row * d)
        ang[k] = rng.uniform(0, np.pi)
        act[k] = True
    return pos, ang, act


def write_small_result(path, aspects=(2.0, 2.0, 5.0, 5.0), bonds=(0.0, 1e4, 0.0, 1e4),
                       n_slots=60):
    """A result file in the SPEC 5 layout with synthetic measurements (no simulation)."""
    rng = np.random.default_rng(0)
    b = len(aspects)
    nz, nt, n_p, nh = 10, 18, 18, 12
    position = np.zeros((b, n_slots, 2))
    angle = np.zeros((b, n_slots))
    active = np.zeros((b, n_slots), bool)
    for i, d in enumerate(aspects):
        position[i], angle[i], active[i] = _scene_grains(d, n_slots - 5 * i, rng, n_slots)
    theta = (np.arange(nt) + 0.5) * np.pi / nt
    depth = (np.arange(nh) + 0.5) * 0.25
    with h5py.File(path, "w") as f:
        f["aspect"] = np.asarray(aspects)
        f["bond"] = np.asarray(bonds)
        f["state/position"] = position
        f["state/angle"] = angle
        f["state/active"] = active
        f["relaxed"] = np.ones(b, bool)
        f["steps"] = np.full(b, 1000)
        m = f.create_group("measure")
        m["packing_fraction"] = 0.8 - 0.03 * np.asarray(aspects) - 0.05 * (np.asarray(bonds) > 0)
        m["density_profile"] = 0.7 + 0.05 * rng.standard_normal((b, nz))
        m["density_depth"] = (np.arange(nz) + 0.5) / nz
        hist = np.array([1 + (0.8 if bo == 0 else 0.1) * np.cos(2 * theta) for bo in bonds]) / np.pi
        m["orientation_hist"] = hist
        m["orientation_bins"] = np.linspace(0, np.pi, nt + 1)
        m["order"] = np.where(np.asarray(bonds) > 0, 0.05, 0.4)
        phi = (np.arange(n_p) + 0.5) * np.pi / n_p
        m["principal_hist"] = np.array([1 - (0.9 if bo == 0 else 0.2) * np.cos(2 * phi)
                                        for bo in bonds]) / np.pi
        m["principal_bins"] = np.linspace(0, np.pi, n_p + 1)
        sigma_m = np.where(np.asarray(bonds) > 0, 2500.0, 4800.0)
        hs = np.where(np.asarray(bonds) > 0, 1.2, 2.2)
        prof = sigma_m[:, None] * -np.expm1(-depth[None] / hs[:, None])
        prof = prof * (1 + 0.02 * rng.standard_normal(prof.shape))
        prof[:, -2:] = np.nan  # RVE below the bottom
        m["pressure_profile"] = prof
        m["pressure_depth"] = depth
        m["pressure_fitted"] = np.isfinite(prof) & (depth[None] > 0.2)
        m["janssen_sigma_m"] = sigma_m
        m["janssen_hs_over_w"] = hs
        m["box_width"] = 20.0 * np.asarray(aspects)
        f.attrs["width"] = 5e-3
        f.attrs["config"] = "box_width_factor = 20.0\n"
    return path


def test_plot_file_writes_every_figure(tmp_path):
    path = write_small_result(str(tmp_path / "result.h5"))
    paths = plot_file(path, str(tmp_path / "figs"))
    names = sorted(p.rsplit("/", 1)[-1] for p in paths)
    assert names == ["fig1_packing.png", "fig2a_density_profiles.png",
                     "fig2b_volume_fraction.png", "fig3_orientation.png",
                     "fig4_principal_polar.png", "fig5_pressure.png"]
    for p in paths:
        with open(p, "rb") as f:
            head = f.read(8)
        assert head == PNG_MAGIC
        assert len(open(p, "rb").read()) > 10_000


def test_single_aspect_skips_fig2b_and_box_width_fallback(tmp_path):
    path = write_small_result(str(tmp_path / "one.h5"), aspects=(3.0,), bonds=(0.0,))
    with h5py.File(path, "a") as f:
        del f["measure/box_width"]
        f.attrs["config"] = "box_width_factor = 10.0\n"
    assert read_for_plot(path)["box_width"] == pytest.approx([30.0])
    paths = plot_file(path, str(tmp_path / "figs"))
    assert not any(p.endswith("fig2b_volume_fraction.png") for p in paths)
    assert len(paths) == 5


def test_stadium_outline_is_the_grain():
    # the outline of a horizontal d = 3 rod spans its length and width exactly
    poly = stadium_polygons(np.array([[5.0, 2.0]]), np.array([0.0]), np.array([1.0]))[0]
    assert poly[:, 0].min() == pytest.approx(3.5) and poly[:, 0].max() == pytest.approx(6.5)
    assert poly[:, 1].min() == pytest.approx(1.5) and poly[:, 1].max() == pytest.approx(2.5)
    # area of the polygon (shoelace) approaches 4 a R + pi R^2
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area == pytest.approx(2.0 + np.pi / 4, rel=2e-2)


def test_snapshot_writes_one_png(tmp_path):
    from jaxdem.plot import snapshot

    path = write_small_result(str(tmp_path / "r.h5"), aspects=(2.0,), bonds=(0.0,))
    out = snapshot(path, str(tmp_path / "snap.png"))
    assert open(out, "rb").read(8) == PNG_MAGIC

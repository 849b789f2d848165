"""The README's quick-grid table from a sweep result.

    python benchmarks/quick_table.py results/quick.h5

One markdown row per point: d, Bo_g, grains, pile height (mean free surface in
grain lengths), bulk volume fraction, S = <cos 2 theta>, the share of stressed
grains whose larger principal stress lies within 30 degrees of the vertical,
the Janssen fit (or "not resolved"), the kinetic energy ratio and the largest
net force [m g] at the end, relaxed, steps.
"""

from __future__ import annotations

import sys

import h5py
import numpy as np


def rows(path: str) -> list:
    out = []
    with h5py.File(path, "r") as f:
        m = f["measure"]
        bins = m["principal_bins"][:]
        width = np.pi / m["principal_hist"].shape[1]
        centres = bins if len(bins) == m["principal_hist"].shape[1] else 0.5 * (bins[:-1] + bins[1:])
        near = np.abs(centres - np.pi / 2) < np.pi / 6
        nan = np.full(len(f["aspect"]), np.nan)
        ke = m["kinetic_energy_ratio"][:] if "kinetic_energy_ratio" in m else nan
        force = m["force_residual"][:] if "force_residual" in m else nan
        for i in range(len(f["aspect"])):
            d, bo = float(f["aspect"][i]), float(f["bond"][i])
            sm, hs = m["janssen_sigma_m"][i], m["janssen_hs_over_w"][i]
            fit = (f"{sm:.3g} N/m, {hs:.2f}" if np.isfinite(sm) and np.isfinite(hs)
                   else "not resolved")
            vertical = float(np.sum(m["principal_hist"][i][near]) * width)
            bond = "0" if bo == 0 else f"1e{int(round(np.log10(bo)))}"
            out.append(
                f"| {d:g} | {bond} | {int(m['n_grains'][i])} | {m['surface_height'][i] / d:.1f} | "
                f"{m['packing_fraction'][i]:.3f} | {m['order'][i]:+.3f} | {vertical:.2f} | {fit} | "
                f"{ke[i]:.1e}, {force[i]:.2g} | {'yes' if f['relaxed'][i] else 'no'} | "
                f"{int(f['steps'][i]):,} |")
    return out


if __name__ == "__main__":
    print("| d | Bo_g | grains | pile height [grain lengths] | phi | S | vertical | sigma_m, h_s/W "
          "| KE/KE_max, F_res [m g] | relaxed | steps |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows(sys.argv[1])))

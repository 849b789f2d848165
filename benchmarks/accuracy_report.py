"""The report of ``benchmarks/accuracy_vs_speed.py``: the deposition tables (each
setting's error against the reference, with the seed scatter), the elastic gas's
energy drift, the computed recommendations and the figure.

    python benchmarks/accuracy_vs_speed.py --report  # writes accuracy_vs_speed.md, .png
"""

from __future__ import annotations

import json
import math

from accuracy_vs_speed import BONDS, GAS, GAS_FRACTIONS, PHI_REGION, SCALE, STIFFNESS

QUANTITIES = (  # key, column title, relative error?
    ("phi", "phi", True), ("order", "S", False), ("bottom_pressure", "p_bottom [N/m]", True),
)


def _fmt(x, spec=".3g"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec)


def _reference(runs, tag, which="reference"):
    """Mean and sample standard deviation over the seeds of the reference (or the default)."""
    import numpy as np

    if which == "reference":
        refs = [r for n, r in runs.items() if n.startswith(f"{tag}/reference/")]
    else:
        refs = [r for n, r in runs.items()
                if n.startswith(f"{tag}/seeds/") or n == f"{tag}/dt/verlet-f32-1/20"]
    refs = [r for r in refs if not r.get("failed")]
    out = {"n": len(refs)}
    for key in ("phi", "order", "bottom_pressure", "max_overlap", "hs_over_w", "wall_s",
                "particle_steps_per_s", "steps", "load_balance"):
        vals = np.array([r[key] for r in refs if r.get(key) is not None], float)
        vals = vals[np.isfinite(vals)]
        out[key] = (float(vals.mean()) if vals.size else float("nan"),
                    float(vals.std(ddof=1)) if vals.size > 1 else float("nan"))
    return out


def _errors(row, ref):
    err = {}
    for key, _, relative in QUANTITIES:
        v, (m, _) = row.get(key), ref[key]
        if v is None or not math.isfinite(v) or not math.isfinite(m):
            err[key] = float("nan")
        else:
            err[key] = (v - m) / abs(m) * 100.0 if relative else v - m
    return err


def deposition_table(runs, tag) -> list:
    """Markdown lines: one row per setting of Bond number ``tag``, reference seeds first."""
    ref = _reference(runs, tag)
    head = ("| setting | dt [t_c] | wall [s] | steps | particle-steps/s | relaxed | phi | "
            "err phi [%] | S | err S | p_bottom [N/m] | err p [%] | load balance | "
            "largest overlap [w] |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    order = ["reference", "dt", "integrator", "dtype", "stiffness", "feed", "grains", "seeds"]
    rows = sorted((r for n, r in runs.items() if n.startswith(tag + "/")),
                  key=lambda r: (order.index(r["group"]), r["scene"]["integrator"],
                                 r["scene"]["dtype"], r["scene"]["dt_fraction"],
                                 -r["scene"]["k_n"], r["scene"]["n_grains"], r["name"]))
    for r in rows:
        frac = r["scene"].get("dt_fraction", 20.0)
        name = f"{r['group']}: {r['label']}"
        if r.get("failed"):
            what = r["failed"].split(": ", 1)[-1]
            lines.append(f"| {name} | 1/{frac:g} | {_fmt(r.get('wall_s'), '.1f')} | "
                         f"{r.get('steps', '')} | | **failed** | {what} |||||||")
            continue
        e = _errors(r, ref)
        lines.append(
            f"| {name} | 1/{frac:g} | {r['wall_s']:.1f} | {r['steps']} | "
            f"{r['particle_steps_per_s']:,.0f} | {'yes' if r['relaxed'] else 'no'} | "
            f"{_fmt(r['phi'], '.4f')} | {_fmt(e['phi'], '+.1f')} | {_fmt(r['order'], '.3f')} | "
            f"{_fmt(e['order'], '+.3f')} | {_fmt(r['bottom_pressure'], '.3g')} | "
            f"{_fmt(e['bottom_pressure'], '+.0f')} | {_fmt(r['load_balance'], '.2f')} | "
            f"{_fmt(r['max_overlap'], '.2g')} |")
    for which, label, frac in (("reference", "reference", 100), ("default", "default", 20)):
        st = _reference(runs, tag, which)
        if st["n"] < 2:
            continue
        m = lambda key, spec: f"{_fmt(st[key][0], spec)} +- {_fmt(st[key][1], spec)}"  # noqa: E731
        e = _errors({k: st[k][0] for k, _, _ in QUANTITIES}, ref)
        lines.append(
            f"| **{label}: mean +- seed std ({st['n']} seeds)** | 1/{frac} | "
            f"{m('wall_s', '.0f')} | "
            f"| | | {m('phi', '.4f')} | {_fmt(e['phi'], '+.1f')} "
            f"(std {_fmt(100 * st['phi'][1] / st['phi'][0], '.1f')}) | {m('order', '.3f')} | "
            f"{_fmt(e['order'], '+.3f')} | {m('bottom_pressure', '.3g')} | "
            f"{_fmt(e['bottom_pressure'], '+.0f')} "
            f"(std {_fmt(100 * st['bottom_pressure'][1] / abs(st['bottom_pressure'][0]), '.0f')})"
            " | "
            f"{m('load_balance', '.2f')} | {m('max_overlap', '.2g')} |")
    return lines


def gas_table(runs) -> list:
    fracs = GAS_FRACTIONS
    lines = ["| integrator, dtype | " + " | ".join(f"1/{f:g}" for f in fracs) + " |",
             "|---|" + "---|" * len(fracs)]
    for integ in ("verlet", "gear"):
        for dt in ("float32", "float64"):
            cells = []
            for f in fracs:
                r = runs.get(f"gas/{integ}-{dt[-2:]}-1/{f:g}")
                if r is None:
                    cells.append("")
                elif r.get("failed"):
                    cells.append("blow-up")
                else:
                    cells.append(f"{r['drift']:+.1e}")
            lines.append(f"| {integ}, {dt} | " + " | ".join(cells) + " |")
    return lines


def recommendations(runs, tag) -> list:
    ref = _reference(runs, tag)
    ok = [r for n, r in runs.items() if n.startswith(tag + "/")
          and r["group"] not in ("reference", "grains", "seeds")
          and not r.get("failed") and math.isfinite(r.get("phi", math.nan))]
    out = []
    phi, sd = ref["phi"]
    for label, limit in (("1 % of", 1.0), ("the seed scatter (1 std) of", 100 * sd / phi),
                         ("2 seed std of", 200 * sd / phi)):
        good = [r for r in ok if abs(_errors(r, ref)["phi"]) <= limit]
        if limit < 100 * sd / phi:
            out.append(f"- {limit:.1f} % is below the seed scatter ({100 * sd / phi:.1f} %): "
                       "one run per setting cannot resolve it")
        elif good:
            best = min(good, key=lambda r: r["wall_s"])
            out.append(f"- fastest within {label} the reference volume fraction "
                       f"({limit:.1f} %): **{best['group']}: {best['label']}** "
                       f"({best['wall_s']:.0f} s, error {_errors(best, ref)['phi']:+.1f} %)")
        else:
            out.append(f"- no setting is within {label} the reference volume fraction "
                       f"({limit:.1f} %)")
    failed = sorted(r["scene"]["dt_fraction"] for n, r in runs.items()
                    if n.startswith(tag + "/dt/") and r.get("failed"))
    stable = sorted(r["scene"]["dt_fraction"] for n, r in runs.items()
                    if n.startswith(tag + "/dt/") and not r.get("failed"))
    if stable:
        out.append(f"- largest stable step (Verlet, float32): t_c / {stable[0]:g}"
                   + (f"; t_c / {failed[-1]:g} blew up" if failed else ""))
    return out


def plot(runs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), squeeze=False)
    colors = dict(reference="k", dt="C0", integrator="C1", dtype="C2", stiffness="C3",
                  feed="C4", grains="C5", seeds="C6")
    for col, (tag, bond) in enumerate(BONDS.items()):
        ref = _reference(runs, tag)
        for row, (key, title, relative) in enumerate(QUANTITIES[:2]):
            ax = axes[row][col]
            sd = ref[key][1] / abs(ref[key][0]) * 100.0 if relative else ref[key][1]
            if math.isfinite(sd):
                ax.axhspan(0, sd, color="0.85", label="seed std of the reference")
            dflt = _reference(runs, tag, "default")
            if dflt["n"] > 1:
                sd = dflt[key][1] / abs(dflt[key][0]) * 100.0 if relative else dflt[key][1]
                ax.axhline(sd, color="C6", ls="--", lw=1, label="seed std of the default")
            for n, r in runs.items():
                if not n.startswith(tag + "/"):
                    continue
                if r.get("failed"):
                    if r.get("wall_s"):
                        ax.plot(r["wall_s"], 0, "x", color=colors[r["group"]], ms=9)
                    continue
                err = abs(_errors(r, ref)[key])
                if math.isfinite(err):
                    ax.plot(r["wall_s"], err, "o", color=colors[r["group"]])
                    ax.annotate(r["label"], (r["wall_s"], err), fontsize=6,
                                xytext=(3, 2), textcoords="offset points")
            ax.set_xscale("log")
            ax.set_xlabel("wall time [s] (x on the axis: blew up)")
            ax.set_ylabel(f"|error of {title}|" + (" [%]" if relative else ""))
            ax.set_title(f"Bo_g = {bond:g}: {title}")
        for g, c in colors.items():
            axes[0][col].plot([], [], "o", color=c, label=g)
        axes[0][col].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(runs, stem):
    lines = ["# Accuracy against speed (generated by benchmarks/accuracy_vs_speed.py)", ""]
    engines = sorted({r.get("engine", "?") for r in runs.values()})
    lines.append(f"Engine fingerprint(s): {', '.join(engines)}; scene: {json.dumps(SCALE)}, "
                 f"stiffness per Bo_g {STIFFNESS}, volume-fraction region {PHI_REGION}.")
    for tag, bond in BONDS.items():
        lines += ["", f"## Bo_g = {bond:g} (k_n = {STIFFNESS[bond]:g} N/m^1.5)", ""]
        lines += deposition_table(runs, tag)
        lines += ["", "Recommendations (computed):", ""] + recommendations(runs, tag)
    lines += ["", "## Energy drift of an elastic gas", "",
              f"{GAS['n']} rods (d = 5, k_n = {STIFFNESS[0.0]:g}) in a closed {GAS['box']:g} w "
              "box, "
              f"speed {GAS['speed']:g} w/s, no damping, friction or gravity, "
              f"{GAS['duration']:g} s; relative change of kinetic + Hertz energy, by dt / t_c "
              "(t_c: Hertz duration of a head-on tip collision at twice the speed).", ""]
    lines += gas_table(runs)
    with open(stem + ".md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    plot(runs, stem + ".png")
    print("\n".join(lines))



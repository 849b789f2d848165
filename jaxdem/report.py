"""The paper's six findings judged on a sweep result: ``jaxdem report RESULT.h5``.

One :class:`Finding` per finding of the paper (:data:`STATEMENTS`): the numbers
that decide it, from the ``measure/`` datasets (one row per grid point; rows
sharing ``(d, Bo_g)``, e.g. seeds, pooled by grain count), and PASS, FAIL or
UNDECIDED with the reason. A sequence "falls" when its first-to-last change is
a resolved fall and no step between neighbours a resolved rise (a FAIL).

Noise rule: a difference decides only beyond :data:`Z` standard errors, else
UNDECIDED. Standard errors treat grains as independent draws: ``phi``
``sqrt(phi (1 - phi) / N_bulk)`` (grains with their centre in the bulk
region); ``S = <cos 2 theta>`` ``sqrt((<cos^2 2 theta> - S^2) / N)``, ``<.>``
over ``f(theta)``; ``f`` at an angle from the ``n`` grains in the bins touching
it, ``sqrt(n + 1) / (N width)``; a share ``p`` of principal stress directions
``sqrt(max(p (1 - p), 1/N) / N)``. Janssen changes decide beyond
:data:`JANSSEN_MARGIN` (the fit's parameter errors are not stored). A point
that did not relax, or a NaN, makes what needs it UNDECIDED. Host-only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import NamedTuple

import numpy as np

Z = 2.0  # standard errors a difference must exceed to decide a comparison
LONG_RODS = 10.0  # d of the paper's long rods (findings 3-6)
COHESIVE_BOND = 1e4  # the paper's cohesive point in Figs. 4 and 5 (findings 5, 6)
FLAT_ORDER = 0.25  # finding 3: S of flat-lying rods at least this
FLAT_RATIO = 2.0  # finding 3: f(0) at least this times f(pi/2)
VERTICAL_WINDOW = math.pi / 6  # finding 5: directions within 30 degrees of the vertical
JANSSEN_MARGIN = 0.10  # finding 6: relative change of h_s/W and sigma_m that decides
VERDICTS = ("PASS", "FAIL", "UNDECIDED")
NEEDED = ("packing_fraction", "order", "orientation_hist", "principal_hist", "janssen_sigma_m",
          "janssen_hs_over_w")


class Finding(NamedTuple):
    """One row of the report: ``verdict`` is one of :data:`VERDICTS`, ``reason`` one line."""
    number: int
    statement: str
    numbers: str
    verdict: str
    reason: str


class Point(NamedTuple):
    """One grid point ``(d, Bo_g)``, pooled over the rows that share it."""
    d: float
    bond: float
    n: int  # active grains
    n_bulk: int  # active grains with their centre in the bulk region
    phi: float  # bulk volume fraction
    order: float  # S = <cos 2 theta>
    orientation: np.ndarray  # f(theta), (nt,) on [0, pi) [1/rad]
    principal: np.ndarray  # P(phi) of the major principal stress, (np,) on [0, pi) [1/rad]
    sigma_m: float  # Janssen saturation stress [N/m]
    hs: float  # Janssen saturation depth h_s / W [1]
    relaxed: bool


def read(path: str) -> dict:
    """The datasets the findings need, keyed as :func:`jaxdem.io.results.open_result` keys them
    (frames are not read); a :class:`jaxdem.io.results.ResultFileError` line naming ``path`` when
    the file is not a readable result or has no measurements."""
    import h5py

    from .io.results import ResultFileError, check_result_file

    check_result_file(path)
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in NEEDED if "measure/" + k not in f]
            keys = ["aspect", "bond", "relaxed", "state/active", "state/position"]
            if not missing:
                return {k: f[k][()] for k in keys + ["measure/" + k for k in f["measure"]]}
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise ResultFileError(f"{path}: damaged result file ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    raise ResultFileError(f"{path}: no measurements to judge (missing measure/"
                          f"{', measure/'.join(missing)})")


def _bulk_counts(data: dict, n: np.ndarray) -> np.ndarray:
    """(B,) active grains whose centre lies in ``measure/bulk_region``; ``n`` without one."""
    region = data.get("measure/bulk_region")
    if region is None or "state/position" not in data:
        return n
    x, y = np.moveaxis(np.asarray(data["state/position"], float), -1, 0)
    active, r = np.asarray(data["state/active"], bool), np.asarray(region, float)[:, :, None]
    inside = active & (x >= r[:, 0]) & (x <= r[:, 1]) & (y >= r[:, 2]) & (y <= r[:, 3])
    return np.where(inside.any(axis=1), inside.sum(axis=1), n)


def grid_points(data: dict) -> dict:
    """``{(d, Bo_g): Point}`` from a result dict; repeated points pooled by grain count."""
    m = {k[len("measure/"):]: np.asarray(v) for k, v in data.items() if k.startswith("measure/")}
    aspect, bond = (np.atleast_1d(np.asarray(data[k], float)) for k in ("aspect", "bond"))
    n = (m["n_grains"].astype(int).reshape(-1) if "n_grains" in m
         else np.asarray(data["state/active"], bool).sum(axis=1))
    n_bulk, relaxed = _bulk_counts(data, n), np.atleast_1d(np.asarray(data["relaxed"], bool))
    out = {}
    for key in sorted({(float(d), float(b)) for d, b in zip(aspect, bond)}):
        rows = np.flatnonzero((aspect == key[0]) & (bond == key[1]))
        w, wb = n[rows].astype(float), n_bulk[rows].astype(float)

        def pooled(name, weight=w, rows=rows):
            return np.tensordot(weight, m[name][rows].astype(float), 1) / max(weight.sum(), 1.0)

        out[key] = Point(d=key[0], bond=key[1], n=int(w.sum()), n_bulk=int(wb.sum()),
                         phi=float(pooled("packing_fraction", wb)), order=float(pooled("order")),
                         orientation=pooled("orientation_hist"), principal=pooled("principal_hist"),
                         sigma_m=float(pooled("janssen_sigma_m")),
                         hs=float(pooled("janssen_hs_over_w")), relaxed=bool(relaxed[rows].all()))
    return out


def _centres(n_bins: int) -> np.ndarray:
    return (np.arange(n_bins) + 0.5) * math.pi / n_bins


def phi_se(p: Point) -> float:
    """Standard error of the bulk volume fraction: ``sqrt(phi (1 - phi) / N_bulk)``."""
    return math.sqrt(max(p.phi * (1 - p.phi), 0.0) / max(p.n_bulk, 1))


def order_se(p: Point) -> float:
    """Standard error of ``S``: ``sqrt((<cos^2 2 theta> - S^2) / N)``, ``<.>`` over ``f``."""
    f = p.orientation
    c2 = float(np.sum(f * np.cos(2 * _centres(len(f))) ** 2) * math.pi / len(f))
    c2 = c2 if np.isfinite(c2) and c2 > 0 else 1.0  # no histogram: the bound 1
    return math.sqrt(max(c2 - p.order ** 2, 0.0) / max(p.n, 1))


def f_at(p: Point, theta: float) -> tuple:
    """``(f(theta), se)`` [1/rad]: the mean of ``f`` over the bins touching ``theta``."""
    f = p.orientation
    width = math.pi / len(f)
    wrapped = (_centres(len(f)) - theta + math.pi / 2) % math.pi - math.pi / 2  # axes: period pi
    near = np.abs(wrapped) <= 0.5 * width * (1 + 1e-6)
    value, span = float(np.mean(f[near])), width * int(near.sum())
    return value, math.sqrt(max(value * span * p.n, 0.0) + 1.0) / (max(p.n, 1) * span)


def vertical_share(p: Point) -> tuple:
    """``(share, se)``: major principal directions within 30 degrees of the vertical."""
    f = p.principal
    near = np.abs(_centres(len(f)) - math.pi / 2) < VERTICAL_WINDOW
    share, n = float(np.sum(f[near]) * math.pi / len(f)), max(p.n, 1)
    return share, math.sqrt(max(share * (1 - share), 1.0 / n) / n)


def resolved(diff: float, se: float) -> int:
    """+1 (resolved rise), -1 (resolved fall) or 0 (within :data:`Z` standard errors)."""
    return 1 if diff > Z * se else -1 if diff < -Z * se else 0


def _decide(diff: float, se: float, want: int = 1) -> str:
    """PASS when ``diff`` has the sign ``want`` beyond :data:`Z` se, FAIL when the opposite."""
    return {want: "PASS", -want: "FAIL", 0: "UNDECIDED"}[resolved(diff, se)]


def _bo(bond: float) -> str:
    e = math.log10(bond) if bond > 0 else 0.5
    return "0" if bond == 0 else f"1e{e:.0f}" if abs(e - round(e)) < 1e-9 else f"{bond:g}"


def _where(p: Point) -> str:
    return f"d={p.d:g}, Bo_g={_bo(p.bond)}"


def _unusable(points, values=()) -> str | None:
    """Why these points cannot decide (unrelaxed, no grains, NaN), or None."""
    bad = [f"{_where(p)} did not relax" for p in points if not p.relaxed]
    bad += [f"{_where(p)} has no grains" for p in points if p.n < 1]
    bad += [f"NaN at {_where(p)}" for p, v in zip(points, values) if not np.isfinite(v)]
    return bad[0] if bad else None


def falls(points, values, errors) -> tuple:
    """``(verdict, reason)`` for ``values`` (with standard ``errors``) falling along ``points``."""
    why = _unusable(points, values)
    if why:
        return "UNDECIDED", why
    for k in range(len(values) - 1):
        diff = values[k + 1] - values[k]
        if resolved(diff, math.hypot(errors[k], errors[k + 1])) > 0:
            return "FAIL", f"rises by {diff:.3g} to {_where(points[k + 1])}"
    diff, se = values[-1] - values[0], math.hypot(errors[0], errors[-1])
    if resolved(diff, se) < 0:
        return "PASS", f"falls by {-diff:.3g} > {Z:g} se = {Z * se:.2g}"
    return "UNDECIDED", (f"change {diff:+.3g} within {Z:g} se = {Z * se:.2g} "
                         f"(N = {min(p.n for p in points)} grains)")


def _combine(parts) -> tuple:
    """Verdict of several conditions: any FAIL fails, any UNDECIDED leaves it undecided."""
    for verdict in ("FAIL", "UNDECIDED"):
        why = [w for v, w in parts if v == verdict]
        if why:
            return verdict, why[0]
    return "PASS", "; ".join(w for _, w in parts)


def _series(text: str, points, values, errors) -> str:
    """``phi at Bo_g=0 for d = 2, 5: 0.830, 0.800 (se <= 0.006)``: the axis that varies."""
    if len({p.d for p in points}) > 1:
        fixed, axis = f"Bo_g={_bo(points[0].bond)}", "d = " + ", ".join(f"{p.d:g}" for p in points)
    else:
        fixed, axis = f"d={points[0].d:g}", "Bo_g = " + ", ".join(_bo(p.bond) for p in points)
    body = ", ".join(f"{v:.3f}" for v in values)
    return f"{text} at {fixed} for {axis}: {body} (se <= {max(errors):.2g})"


def _at(points: dict, d: float, bond: float):
    return next((p for (pd, pb), p in points.items()
                 if math.isclose(pd, d) and math.isclose(pb, bond, abs_tol=1e-12)), None)


def _rows(points: dict, by_d: bool) -> list:
    """Points along ``d`` (one list per Bo_g) or along Bo_g (one per d), lists of >= 2."""
    keys = sorted({(b if by_d else d) for d, b in points})
    rows = [[p for (d, b), p in sorted(points.items()) if (b if by_d else d) == k] for k in keys]
    return [r for r in rows if len(r) >= 2]


def _long_row(points: dict) -> list:  # d = 10 along Bo_g, [] when fewer than two
    return next((r for r in _rows(points, False) if math.isclose(r[0].d, LONG_RODS)), [])


LONG, COHESIVE = f"d={LONG_RODS:g}", f"Bo_g={_bo(COHESIVE_BOND)}"
STATEMENTS = (
    "phi falls with d at Bo_g=0",
    "phi falls with Bo_g at every d",
    (f"long non-cohesive rods lie flat: S >= {FLAT_ORDER:g}, f(0) >= {FLAT_RATIO:g} f(pi/2) at "
     f"{LONG}, Bo_g=0; f(theta) flatter (abs S falls) with Bo_g"),
    f"standing rods appear with cohesion: f(pi/2) at {LONG} larger at the largest Bo_g than at 0",
    (f"principal stress more vertical at Bo_g=0 than at {COHESIVE} ({LONG}): share within "
     f"{math.degrees(VERTICAL_WINDOW):.0f} deg of vertical"),
    (f"Janssen fits resolved at {LONG}, Bo_g=0 and {COHESIVE}; h_s/W and sigma_m smaller under "
     f"cohesion (by > {JANSSEN_MARGIN:.0%})"),
)


def finding_phi(points: dict, by_d: bool) -> tuple:
    """Findings 1 (``by_d``: phi along d at Bo_g = 0) and 2 (along Bo_g at every d)."""
    rows = [r for r in _rows(points, by_d) if r[0].bond == 0 or not by_d]
    if not rows:
        return "-", "UNDECIDED", f"the grid needs two {'d at Bo_g=0' if by_d else 'Bo_g at a d'}"
    series = [(r, [p.phi for p in r], [phi_se(p) for p in r]) for r in rows]
    return ("; ".join(_series("phi", *s) for s in series), *_combine([falls(*s) for s in series]))


def finding_flat(points: dict) -> tuple:
    p = _at(points, LONG_RODS, 0.0)
    why = f"the grid has no {LONG}, Bo_g=0" if p is None else _unusable([p], [p.order])
    if why:
        return "-", "UNDECIDED", why
    (f0, s0), (fv, sv) = f_at(p, 0.0), f_at(p, math.pi / 2)
    margin, se, se_s = f0 - FLAT_RATIO * fv, math.hypot(s0, FLAT_RATIO * sv), order_se(p)
    parts = [(_decide(p.order - FLAT_ORDER, se_s),
              f"S - {FLAT_ORDER:g} = {p.order - FLAT_ORDER:+.3g}, {Z:g} se = {Z * se_s:.2g}"),
             (_decide(margin, se),
              f"f(0) - {FLAT_RATIO:g} f(pi/2) = {margin:+.3g}, {Z:g} se = {Z * se:.2g}")]
    text = f"S = {p.order:.3f}, f(0) = {f0:.3f}, f(pi/2) = {fv:.3f} 1/rad"
    row = _long_row(points)
    if not row:
        return text, *_combine(parts + [("UNDECIDED", f"the grid needs two Bo_g at {LONG}")])
    vals, errs = [abs(q.order) for q in row], [order_se(q) for q in row]
    parts.append(falls(row, vals, errs))
    return f"{text}; {_series('abs S', row, vals, errs)}", *_combine(parts)


def _pair(p: Point, q: Point, a: tuple, b: tuple, name: str, want: int) -> tuple:
    """Compare ``a = (value, se)`` at ``p`` with ``b`` at ``q``: ``want`` the sign of b - a."""
    se = math.hypot(a[1], b[1])
    text = f"{name} = {a[0]:.3f} ({_where(p)}), {b[0]:.3f} ({_where(q)}); {Z:g} se = {Z * se:.2g}"
    why = _unusable([p, q], [a[0], b[0]])
    if why:
        return text, "UNDECIDED", why
    return text, _decide(b[0] - a[0], se, want), f"change {b[0] - a[0]:+.3g}"


def finding_standing(points: dict) -> tuple:
    row = _long_row(points)
    if not row or row[0].bond != 0:
        return "-", "UNDECIDED", f"the grid needs {LONG} at Bo_g=0 and at a Bo_g > 0"
    return _pair(row[0], row[-1], f_at(row[0], math.pi / 2), f_at(row[-1], math.pi / 2),
                 "f(pi/2) [1/rad]", +1)


def _paper_pair(points: dict):
    """The ``d = 10`` points at Bo_g = 0 and 1e4, or the reason the grid lacks them."""
    p, q = _at(points, LONG_RODS, 0.0), _at(points, LONG_RODS, COHESIVE_BOND)
    return (p, q, None) if p and q else (p, q, f"the grid needs {LONG} at Bo_g=0 and {COHESIVE}")


def finding_principal(points: dict) -> tuple:
    p, q, why = _paper_pair(points)
    return ("-", "UNDECIDED", why) if why else _pair(p, q, vertical_share(p), vertical_share(q),
                                                     "vertical share", -1)


def finding_janssen(points: dict) -> tuple:
    p, q, why = _paper_pair(points)
    if why:
        return "-", "UNDECIDED", why
    text = (f"h_s/W = {p.hs:.3g}, {q.hs:.3g}; sigma_m = {p.sigma_m:.3g}, {q.sigma_m:.3g} N/m "
            f"(Bo_g=0, {_bo(COHESIVE_BOND)})")
    why = _unusable([p, q]) or next((f"Janssen fit not resolved at {_where(r)}" for r in (p, q)
                                     if not (np.isfinite([r.hs, r.sigma_m]).all()
                                             and min(r.hs, r.sigma_m) > 0)), None)
    if why:
        return text, "UNDECIDED", why
    changes = {"h_s/W": q.hs / p.hs - 1, "sigma_m": q.sigma_m / p.sigma_m - 1}
    reason = ", ".join(f"{k} {c:+.0%}" for k, c in changes.items())
    if any(c > JANSSEN_MARGIN for c in changes.values()):
        return text, "FAIL", f"larger under cohesion: {reason}"
    if all(c < -JANSSEN_MARGIN for c in changes.values()):
        return text, "PASS", reason
    return text, "UNDECIDED", f"{reason}: not all beyond {JANSSEN_MARGIN:.0%}"


FINDINGS = (lambda p: finding_phi(p, True), lambda p: finding_phi(p, False), finding_flat,
            finding_standing, finding_principal, finding_janssen)


def findings(data: dict) -> list:
    """The six :class:`Finding` of a result dict (:func:`read`, :func:`jaxdem.io.results.open_result`)."""
    points = grid_points(data)
    return [Finding(k + 1, STATEMENTS[k], *judge(points)) for k, judge in enumerate(FINDINGS)]


def summary(rows) -> str:
    counts = {v: sum(r.verdict == v for r in rows) for v in VERDICTS}
    return f"findings: {', '.join(f'{counts[v]} {v}' for v in VERDICTS)} of {len(rows)}"


def table(rows) -> str:
    """The findings as a markdown table, then the summary line."""
    lines = ["| # | finding | deciding numbers | verdict |", "|---|---|---|---|"]
    for r in rows:
        cells = (str(r.number), r.statement, r.numbers, f"{r.verdict}: {r.reason}")
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines + ["", summary(rows)])


def print_report(path: str, stream=None) -> list:
    """Print the findings of the result ``path`` to ``stream`` (sys.stdout); returns them."""
    rows = findings(read(path))
    print(table(rows), file=stream or sys.stdout)
    return rows


def build_parser() -> argparse.ArgumentParser:
    from .cli import _Parser

    p = _Parser(prog="jaxdem report", description="Judge the paper's six findings on a result.")
    p.add_argument("file", help="result file (HDF5) with measurements")
    p.add_argument("--json", metavar="PATH", help="also write the findings as JSON")
    return p


def main(argv: list | None = None) -> int:
    """``jaxdem report``; 0 when it ran (any verdicts), 1 the JSON write failed, 2 bad input."""
    from .cli import UsageError
    from .io.results import atomic_path
    from .io.outputs import check_output_file, reason
    from .protocol.scene import ConfigError

    try:
        args = build_parser().parse_args(argv)  # None: sys.argv[1:]
        if args.json:
            check_output_file(args.json, "json (--json)")
        data = read(args.file)
    except (UsageError, ConfigError) as exc:
        print(f"jaxdem report: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    rows = findings(data)
    print(table(rows))
    if args.json:
        try:
            with atomic_path(args.json) as tmp, open(tmp, "w") as f:
                json.dump({"file": args.file, "summary": summary(rows),
                           "findings": [r._asdict() for r in rows]}, f, indent=2)
        except OSError as exc:
            print(f"jaxdem report: cannot write {args.json} ({reason(exc)})", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

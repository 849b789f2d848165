"""Loss-curve plot, JSON summary and the ``jaxdem calibrate`` command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import textwrap
from typing import Optional

import numpy as np

from .rollout import StaleNeighborListError
from ..engine.errors import CapacityError, SimulationError
from ..protocol.scene import ConfigError
from .experiments import (PACKING_SCENE, friction_experiment, packing_experiment,
                          restitution_experiment)
from .fit import Calibration, Experiment, calibrate, evaluate
from .study import horizon_study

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
    ax[0].semilogy(it, np.maximum(np.asarray(h["loss"], float), 1e-16), "o-", ms=3)
    ax[0].set(xlabel="iteration", ylabel="loss (relative error)$^2$", title=result.experiment)
    ax[1].plot(it, h["observable"], "o-", ms=3)
    ax[1].axhline(result.target, color="k", lw=0.8)
    ax[1].axhspan(result.target * (1 - result.tolerance), result.target * (1 + result.tolerance),
                  color="0.85")
    ax[1].set(xlabel="iteration", ylabel=OBSERVABLES.get(result.experiment, "observable"))
    ax[2].semilogy(it, h["value"], "o-", ms=3)
    ax[2].set(xlabel="iteration", ylabel=f"{result.parameter} [{UNITS.get(result.parameter, '-')}]")
    fig.suptitle(textwrap.fill(result.method, 140), fontsize=8)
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
    p = _Parser(prog="jaxdem calibrate",
                description="Fit a contact parameter by gradients through the simulation.")
    sub = p.add_subparsers(dest="experiment", required=True, parser_class=_Parser)
    def add(name, help_, target, initial, tol, max_iter=200):
        q = sub.add_parser(name, help=help_)
        q.add_argument("--target", type=float, default=target[0], help=target[1])
        q.add_argument("--initial", type=float, default=initial[0], help=initial[1])
        q.add_argument("--tolerance", type=float, default=tol, help="relative tolerance")
        q.add_argument("--out", required=True, help="output directory")
        q.add_argument("--lr", type=float, default=0.15,
                       help="Adam learning rate on log(parameter) (default 0.15)")
        q.add_argument("--max-iter", type=int, default=max_iter,
                       help=f"optimiser iterations at most (default {max_iter})")
        return q

    add("restitution", "gamma_n giving a target restitution coefficient (head-on rods)",
        (0.6, "restitution coefficient in (0, 1)"),
        (None, "initial gamma_n [1/s] (default: the scene's, 300)"), 0.01)
    q = add("friction", "mu giving a target sliding distance of a pushed rod",
            (None, "sliding distance [w] (default: the distance at --reference-mu)"),
            (1.5, "initial mu"), 0.02)
    q.add_argument("--reference-mu", type=float, default=0.5,
                   help="mu whose distance is the target when --target is not given")
    q = add("packing", "Bo_g (or mu) giving a target volume fraction of a settled loose packing",
            (None, "volume fraction proxy phi_cm (default: the one at --reference)"),
            (None, "initial parameter value (default: reference x 3)"), 0.005, max_iter=30)
    q.add_argument("--parameter", choices=("bond", "mu"), default="bond",
                   help="fit Bo_g (default) or mu")
    q.add_argument("--reference", type=float, default=None,
                   help="parameter value whose phi_cm is the target (default Bo_g 20 / mu 0.5)")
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
    from ..cli import check_output_dir

    check_output_dir(args.out, "out")


def run(args) -> Calibration:
    """Run one experiment from parsed arguments and write its report."""
    extra = {"command": "jaxdem calibrate " + " ".join(args.argv)}
    bracket = fd_step = None
    stop = 0.25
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
        # chaotic: smoothed finite-difference fallback, bisection inside a fixed
        # physical range (not centred on the answer), stop at the tolerance
        bracket = (1.0, 300.0) if bond else (0.05, 2.0)
        fd_step, stop = 0.1, 1.0
        extra["reference"] = reference
        if args.study:
            extra["study"] = horizon_study(exp, reference, out=args.out)
    def progress(it, value, observable, loss):
        sys.stderr.write(f"\r{exp.name}: iteration {it}  {exp.value_name} = {value:.6g}  "
                         f"observable = {observable:.6g} (target {target:.6g})  "
                         f"loss = {loss:.3g}   ")
        sys.stderr.flush()

    result = calibrate(exp, target, initial, args.tolerance, args.lr, args.max_iter,
                       fd_step=fd_step, bracket=bracket, stop=stop, progress=progress)
    sys.stderr.write("\n")
    try:
        write_report(result, exp, args.out, extra)
    except OSError as exc:  # keep the fit: it is printed on the error line
        fit = {k: v for k, v in result.to_dict().items() if k != "history"}
        raise ReportError(f"cannot write the report in {args.out} ({exc.strerror or exc}); the "
                          f"fit: {json.dumps(fit, default=_json_default)}") from exc
    return result


class ReportError(RuntimeError):
    """The report could not be written; the message (one line) holds the fit."""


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
    try:
        result = run(args)
    except (SimulationError, CapacityError, StaleNeighborListError) as exc:
        print(f"jaxdem calibrate {args.experiment}: failed: {exc}", file=sys.stderr)
        return 1
    except ReportError as exc:
        print(f"jaxdem calibrate {args.experiment}: {exc}", file=sys.stderr)
        return 1
    print(f"{result.experiment}: {result.parameter} = {result.value:.6g} "
          f"{UNITS.get(result.parameter, '')} gives {result.observable:.6g} "
          f"(target {result.target:.6g}, relative error {result.relative_error:.2%}, "
          f"{result.iterations} iterations, {result.method}, "
          f"{'converged' if result.converged else 'NOT converged'}); wrote {args.out}")
    return 0 if result.converged else 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

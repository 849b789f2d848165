"""Calibration of contact parameters by gradients through the simulation (SPEC 5).

Data flow: ``experiment set-up -> evaluate (rollout, observable, loss, grad) ->
optax.adam on log(parameter) -> report``.

- :mod:`.fit`: :class:`Experiment`, :func:`evaluate`, :func:`calibrate`
  (Adam, optional finite-difference fallback and bisection), :func:`bisection`.
- :mod:`.experiments`: the three set-ups, restitution (``gamma_n``), friction
  (``mu``) and packing (``Bo_g`` or ``mu``, seeds batched with ``vmap``).
- :mod:`.study`: exact derivatives against finite differences and a grid
  search over a range of horizons (how far gradients of a chaotic settling
  can be trusted).
- :mod:`.report`: loss-curve PNG, ``summary.json`` and the command line
  ``jaxdem calibrate {restitution,friction,packing} --target T --out DIR``.

Units: positions [w], time [s]; ``gamma_n`` [1/s], ``mu`` and ``Bo_g`` are the
same numbers as in the :class:`~jaxdem.protocol.scene.Scene`.
"""

from .experiments import (FRICTION_SCENE, PACKING_SCENE, RESTITUTION_SCENE,
                          friction_experiment, loose_configuration, packing_experiment,
                          proxy_volume_fraction, restitution_experiment)
from .fit import (Calibration, Evaluation, Experiment, bisection, calibrate, evaluate,
                  finite_difference)
from .report import main, plot_loss_curve, run, write_report
from .study import horizon_study

__all__ = [
    "Calibration", "Evaluation", "Experiment", "FRICTION_SCENE", "PACKING_SCENE",
    "RESTITUTION_SCENE", "bisection", "calibrate", "evaluate", "finite_difference",
    "friction_experiment", "horizon_study", "loose_configuration", "main",
    "packing_experiment", "plot_loss_curve", "proxy_volume_fraction", "restitution_experiment",
    "run", "write_report",
]

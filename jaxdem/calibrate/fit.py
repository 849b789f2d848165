"""Fitting one parameter of an :class:`Experiment` on a log scale.

An :class:`Experiment` is a small scene, a horizon and an observable of the
final state. :func:`evaluate` runs it (compiled once per static set-up and
shared by every experiment with the same :class:`~jaxdem.engine.state.Model`),
:func:`calibrate` runs ``optax.adam`` on ``log(parameter)`` with the squared
relative error of the observable as the loss, differentiated by
``jax.value_and_grad`` through :func:`jaxdem.calibrate.rollout.rollout`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .rollout import check, rollout
from ..protocol.model import Simulation
from ..protocol.scene import Scene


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

    Raises (:func:`jaxdem.calibrate.rollout.check`) on a blow-up, a stale list or an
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
              learning_rate: float = 0.15, max_iter: int = 200, fd_step: Optional[float] = None,
              ad_patience: int = 2, bracket: Optional[tuple] = None,
              bisect_iter: int = 12, stop: float = 0.25,
              progress: Optional[Callable] = None) -> Calibration:
    """Adam on ``log(parameter)`` until the observable is within ``tolerance`` (relative).

    Stops once the relative error is below ``stop * tolerance`` (use ``stop =
    1`` for noisy observables); ``converged`` says whether the final error is
    below ``tolerance``.

    Args:
        fd_step: for chaotic experiments: each step also takes a central finite
            difference of the loss (step ``fd_step`` in the log: a smoothed
            slope) and uses it instead of the gradient when the gradient is not
            finite, disagrees in sign or differs in size by more than 10x;
            after ``ad_patience`` such steps in a row the gradient is no longer
            computed.
        bracket: ``(low, high)`` parameter values; if Adam has not converged,
            bisection on the observable inside the bracket finishes the job.
        progress: ``callable(iteration, value, observable, loss)`` after each step.
    """
    t0 = time.perf_counter()
    x = jnp.asarray(math.log(initial))
    opt = optax.adam(learning_rate)
    opt_state = opt.init(x)
    hist = {k: [] for k in ("value", "loss", "observable", "gradient", "fd_gradient")}
    fallbacks, strikes, use_ad, ev, notes = 0, 0, True, None, []
    for it in range(max_iter):
        value = float(math.exp(float(x)))
        ev = evaluate(exp, value, target if use_ad else None)
        loss = ev.loss if use_ad else ((ev.observable - target) / target) ** 2
        grad = ev.gradient
        fd = finite_difference(exp, value, target, fd_step) if fd_step else math.nan
        for k, v in zip(hist, (value, loss, ev.observable, grad, fd)):
            hist[k].append(v)
        if progress is not None:
            progress(it, value, ev.observable, loss)
        if abs(ev.observable - target) <= stop * tolerance * abs(target) and ev.valid:
            break
        if fd_step:
            # a chaotic rollout gives gradients of the right sign but absurd size,
            # which would swamp Adam's moments: demand sign and size within 10x
            ratio = grad / fd if fd != 0 else math.inf
            if not (math.isfinite(ratio) and 0.1 <= ratio <= 10.0):
                grad, fallbacks, strikes = fd, fallbacks + 1, strikes + 1
                if use_ad and strikes >= ad_patience:
                    use_ad = False
                    notes.append(f"gradient abandoned at iteration {it}")
            else:
                strikes = 0
        elif not math.isfinite(grad):
            notes.append(f"stopped: gradient not finite at {exp.value_name} = {value:.6g}")
            break
        updates, opt_state = opt.update(jnp.asarray(grad), opt_state)
        x = optax.apply_updates(x, updates)
    if fallbacks:
        steps = len(hist["value"])
        notes.insert(0, f"finite-difference slope used in {fallbacks} of {steps} steps")
    method = "adam" + (f" ({'; '.join(notes)})" if notes else "")
    rel = abs(ev.observable - target) / abs(target)
    if rel > tolerance and bracket is not None:
        ev = _bisect(exp, target, bracket, tolerance, bisect_iter)
        method += " + bisection"
        rel = abs(ev.observable - target) / abs(target)
        for k, v in zip(hist, (ev.value, rel**2, ev.observable, math.nan, math.nan)):
            hist[k].append(v)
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

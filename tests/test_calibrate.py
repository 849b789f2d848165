"""Differentiable calibration (jaxdem.calibrate, jaxdem.calibrate.rollout).

Gradients of the restitution and sliding losses match central finite
differences; both fits converge from a factor 3 away; gradients stay finite
where contacts open and close and at the zero-distance branches of the
geometry; checkpointing and scheduled rebuilds change memory, not numbers; a
seed batch (vmap) matches scene-by-scene runs; a stale neighbour list is
refused; the command line refuses bad input and writes its report.

Everything runs in float64 on short horizons with softened contacts, and the
experiments share their compiled programs (same static model), so each
program is compiled once per session.
"""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem import calibrate as C
from jaxdem.calibrate.rollout import StaleNeighborListError, required_skin, rollout, segment_length
from jaxdem.protocol.model import Wall, prepare_configuration

FD_STEP = 1e-4  # in log(parameter); float64
FD_TOLERANCE = 0.01


@pytest.fixture(scope="module")
def restitution():
    return C.restitution_experiment()


@pytest.fixture(scope="module")
def friction():
    return C.friction_experiment()


@pytest.fixture(scope="module")
def restitution_reference(restitution):
    """gamma_n giving e = 0.6, by bisection (forward runs only)."""
    ev = C.bisection(restitution, 0.6, (1e3, 1e5), 1e-7)
    assert abs(ev.observable - 0.6) < 1e-6
    return ev.value


@pytest.fixture(scope="module")
def friction_target(friction):
    """Sliding distance at mu = 0.5 [w]."""
    ev = C.evaluate(friction, 0.5)
    assert ev.valid  # at rest at the end of the horizon
    coulomb = friction.info["coulomb_distance_at_mu_0_5_w"]
    assert abs(ev.observable / coulomb - 1.0) < 0.02
    return ev.observable


def _relative_gap(ad, fd):
    return abs(ad - fd) / abs(fd)


# ---- 1. gradients against central finite differences ------------------------------


@pytest.mark.parametrize("factor", [3.0, 1.0 / 3.0])
def test_restitution_gradient_matches_finite_differences(restitution, restitution_reference,
                                                         factor):
    value = factor * restitution_reference
    ev = C.evaluate(restitution, value, 0.6)
    assert ev.valid  # the contact has opened: e is defined
    fd = C.finite_difference(restitution, value, 0.6, FD_STEP)
    assert abs(fd) > 1e-3
    assert _relative_gap(ev.gradient, fd) < FD_TOLERANCE, (ev.gradient, fd)


@pytest.mark.parametrize("mu", [1.5, 0.5 / 3.0])
def test_sliding_gradient_matches_finite_differences(friction, friction_target, mu):
    ev = C.evaluate(friction, mu, friction_target)
    assert ev.valid
    fd = C.finite_difference(friction, mu, friction_target, FD_STEP)
    assert abs(fd) > 1e-3
    assert _relative_gap(ev.gradient, fd) < FD_TOLERANCE, (ev.gradient, fd)


# ---- 2. convergence from a factor 3 away ------------------------------------------


@pytest.mark.parametrize("factor", [3.0, 1.0 / 3.0])
def test_restitution_converges(restitution, restitution_reference, factor):
    result = C.calibrate(restitution, 0.6, factor * restitution_reference, tolerance=0.01)
    assert result.converged, result.method
    assert abs(result.observable - 0.6) <= 0.01 * 0.6
    # e(gamma_n) is monotone: the fit recovers the reference damping
    assert abs(result.value / restitution_reference - 1.0) < 0.05
    assert result.history["loss"][-1] < result.history["loss"][0]


@pytest.mark.parametrize("factor", [3.0, 1.0 / 3.0])
def test_friction_converges(friction, friction_target, factor):
    result = C.calibrate(friction, friction_target, factor * 0.5, tolerance=0.02)
    assert result.converged, result.method
    assert abs(result.observable / friction_target - 1.0) <= 0.02
    assert abs(result.value / 0.5 - 1.0) <= 0.02


# ---- 3. finite gradients where contacts open and close, and at zero distance ------


def _restitution_like(exp, position, angle, velocity):
    """A two-rod state for the restitution program (same static model, so no compile)."""
    sim = prepare_configuration(exp.scene, position, angle, velocity=velocity, gravity=False,
                                dt=exp.info["dt_s"], extent=3.5)
    assert sim.model == exp.sim.model
    return dataclasses.replace(exp, sim=sim)


@pytest.mark.parametrize("case", ["tips_touching", "vertex_touching_side", "vertex_on_core",
                                  "parallel_touching", "crossing_cores"])
def test_gradients_finite_at_contact_edge_cases(restitution, case):
    v = 0.025  # m/s each
    layouts = {
        # tips exactly touching (a vertex-vertex slot at overlap 0, coincident slot points)
        "tips_touching": ([[-1.0, 1.0], [1.0, 1.0]], [0.0, 0.0], [[v, 0], [-v, 0]]),
        # a vertex exactly touching the other's side (T), surface gap 0
        "vertex_touching_side": ([[0.0, -0.75], [0.0, 0.75]], [0.0, math.pi / 2],
                                 [[0, v], [0, -v]]),
        # a vertex exactly on the other core: zero distance, the sqrt(0) branch
        "vertex_on_core": ([[0.0, -0.25], [0.0, 0.25]], [0.0, math.pi / 2], [[0, v], [0, -v]]),
        # side by side, exactly touching, ends aligned (vertices project onto the ends)
        "parallel_touching": ([[0.0, -0.5], [0.0, 0.5]], [0.0, 0.0], [[0, v], [0, -v]]),
        # cores crossing at their centres (deep overlap, flagged, forces finite)
        "crossing_cores": ([[0.0, 0.0], [0.0, 0.3]], [0.0, math.pi / 2], [[0, v], [0, -v]]),
    }
    exp = _restitution_like(restitution, *layouts[case])
    ev = C.evaluate(exp, 3e3, 0.6, raise_errors=False)
    assert np.isfinite(ev.loss) and np.isfinite(ev.gradient), (ev.loss, ev.gradient)
    g = ev.final.grains
    assert np.all(np.isfinite(np.asarray(g.position)))
    assert np.all(np.isfinite(np.asarray(g.velocity)))


def test_gradients_finite_at_rest_exactly_touching(restitution):
    """Overlap exactly 0 for the whole horizon: the untaken sqrt branches everywhere."""
    base = restitution.sim
    grains = base.state.grains

    def loss(log_gamma, mu, position, angle):
        p = base.params.replace(gamma_n=jnp.exp(log_gamma), mu=mu)
        state = base.state.replace(grains=grains.replace(
            position=position, angle=angle, velocity=jnp.zeros_like(grains.velocity)))
        g = rollout(base.model, p, state, 20).state.grains
        return jnp.sum(g.position**2) + jnp.sum(g.velocity**2) + jnp.sum(g.angular_velocity**2)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(
        jnp.log(3e3), base.params.mu, grains.position, grains.angle)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in grads), grads


def test_gradients_finite_while_wall_contacts_open_and_close(friction):
    """A tilted rod dropped with one tip exactly on the wall surface rocks and bounces."""
    scene, angle = friction.scene, 0.02
    y = scene.radius + scene.half_length * math.sin(angle)
    reach = 50.0 + scene.half_length
    sim = prepare_configuration(scene, [[0.0, y]], [angle], velocity=[[0.01, -0.005]],
                                walls=[Wall((-reach, -0.5), (reach, -0.5), 0.5,
                                            scene.wall_cohesion)],
                                gravity=True, dt=friction.info["dt_s"])
    assert sim.model == friction.sim.model
    exp = dataclasses.replace(friction, sim=sim)
    ev = C.evaluate(exp, 0.5, 0.01)
    assert np.isfinite(ev.loss) and np.isfinite(ev.gradient)


# ---- the rollout itself -------------------------------------------------------------


def test_checkpointing_changes_nothing_but_memory(restitution):
    base = C.evaluate(restitution, 3e3, 0.6)
    # 10 segments of 10 steps, each rematerialised in the backward pass
    ev = C.evaluate(dataclasses.replace(restitution, checkpoint_every=10), 3e3, 0.6)
    assert ev.observable == pytest.approx(base.observable, rel=1e-12)
    assert ev.gradient == pytest.approx(base.gradient, rel=1e-9)


def test_scheduled_rebuilds_change_nothing(restitution):
    """Rebuilds every 3 steps inside checkpoint segments of 9 (7 rounded up) plus a rest."""
    base = C.evaluate(restitution, 3e3)
    ev = C.evaluate(dataclasses.replace(restitution, rebuild_every=3, checkpoint_every=7), 3e3)
    assert ev.observable == pytest.approx(base.observable, rel=1e-12)
    assert int(ev.final.contacts.rebuilds) == int(base.final.contacts.rebuilds) + 34


def test_batched_experiment_matches_one_by_one(restitution):
    """A seed batch (vmap) gives each scene's own observable; the mean is reported."""
    slow = _restitution_like(restitution, [[-1.0, 1.0], [1.0, 1.0]], [0.0, 0.0],
                             [[0.01, 0], [-0.01, 0]])
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), restitution.sim.state,
                                     slow.sim.state)
    batch = dataclasses.replace(restitution, batched=True,
                                sim=restitution.sim._replace(state=stacked))
    ev = C.evaluate(batch, 3e3)
    one = [C.evaluate(e, 3e3).observable for e in (restitution, slow)]
    np.testing.assert_allclose(ev.per_seed, one, rtol=1e-12)
    assert ev.observable == pytest.approx(np.mean(one), rel=1e-12)
    assert one[0] != pytest.approx(one[1], rel=1e-3)  # Hertz + dashpot: e depends on speed


def test_segment_length():
    assert segment_length(10000, "sqrt") == 100
    assert segment_length(100, None) is None
    assert segment_length(100, 7, rebuild_every=3) == 9
    with pytest.raises(ValueError, match="checkpoint_every"):
        segment_length(100, 0)


def test_stale_list_is_refused(friction):
    """The slide outruns a tiny skin: the rollout flags it and check() raises."""
    params = friction.sim.params.replace(skin=jnp.asarray(1e-4, friction.sim.params.skin.dtype))
    exp = dataclasses.replace(friction, sim=friction.sim._replace(params=params))
    with pytest.raises(StaleNeighborListError, match="skin"):
        C.evaluate(exp, 0.5)
    skin = required_skin(friction.sim.params, friction.sim.state, friction.n_steps)
    assert skin > friction.info["coulomb_distance_at_mu_0_5_w"]


def test_rollout_refuses_depositions(restitution):
    model = dataclasses.replace(restitution.sim.model, deposition=True)
    with pytest.raises(ValueError, match="deposition"):
        rollout(model, restitution.sim.params, restitution.sim.state, 3)


# ---- command line -------------------------------------------------------------------


@pytest.mark.parametrize("argv, field", [
    (["restitution", "--target", "1.5", "--out", "x"], "target"),
    (["friction", "--initial", "-1", "--out", "x"], "initial"),
    (["packing", "--grains", "1", "--out", "x"], "grains"),
    (["restitution", "--out", "/proc/forbidden/x"], "out"),
    (["bounce", "--out", "x"], "invalid choice"),
])
def test_cli_refuses_bad_input(argv, field, capsys):
    assert C.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err


def test_cli_restitution_writes_report(tmp_path, restitution, restitution_reference):
    out = tmp_path / "rest"
    status = C.main(["restitution", "--target", "0.6", "--initial",
                     str(3 * restitution_reference), "--out", str(out)])
    assert status == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] and abs(summary["observable"] - 0.6) <= 0.006
    assert summary["parameter"] == "gamma_n" and summary["scene"]["dtype"] == "float64"
    assert (out / "loss_curve.png").stat().st_size > 1000

"""measure(): the SPEC 5 names and shapes, and vmap over a batch equals one at a time."""

import jax
import numpy as np
import pytest

from jaxdem.analysis.measure import BINS, measure
from jaxdem.protocol.model import box_walls, prepare_configuration
from jaxdem.run.runner import batched, index, stack
from jaxdem.protocol.scene import Scene

SPEC_KEYS = ("packing_fraction", "density_profile", "density_depth", "orientation_hist",
             "orientation_bins", "order", "principal_hist", "pressure_profile",
             "pressure_depth", "janssen_sigma_m", "janssen_hs_over_w")


def _pile(seed, rows=14):
    """Rows of d = 2 rods pressed slightly into each other and into the walls (not relaxed)."""
    rng = np.random.default_rng(seed)
    scene = Scene(aspect_ratio=2.0, box_width_factor=5.0, k_n=1e2)
    width = scene.box_width
    pos, ang = [], []
    for j in range(rows):
        for i in range(4):
            x = 1.25 + 2.5 * i + (1.0 if j % 2 else 0.0) * (i < 3) + rng.uniform(-0.05, 0.05)
            pos.append((x, 0.498 + 0.997 * j))
            ang.append(rng.uniform(-0.02, 0.02))
    return prepare_configuration(scene, np.array(pos), np.array(ang),
                                 walls=box_walls(scene, 16.0), extent=18.0), width


@pytest.fixture(scope="module")
def piles():
    sims = [_pile(0)[0], _pile(1)[0]]
    assert sims[0].model == sims[1].model  # batchable
    return sims


def test_keys_and_shapes(piles):
    both = stack(piles)
    out = jax.device_get(measure(both.model, both.params, both.state))
    b = 2
    for key in SPEC_KEYS + ("janssen_residual", "coordination", "load_balance"):
        assert key in out, key
    nz, nt, n_p, nh = (BINS[k] for k in ("n_density", "n_orientation", "n_principal",
                                         "n_pressure"))
    shapes = {"packing_fraction": (b,), "density_profile": (b, nz), "density_depth": (nz,),
              "orientation_hist": (b, nt), "orientation_bins": (nt + 1,), "order": (b,),
              "principal_hist": (b, n_p), "pressure_profile": (b, nh), "pressure_depth": (nh,),
              "janssen_sigma_m": (b,), "janssen_hs_over_w": (b,), "janssen_residual": (b,),
              "coordination": (b,), "bulk_region": (b, 4), "load_balance": (b,)}
    for key, shape in shapes.items():
        assert np.shape(out[key]) == shape, key
    # only the shared axes lack the batch axis (the io writer relies on the suffixes)
    for key, value in out.items():
        if key.endswith(("_depth", "_bins")):
            assert np.ndim(value) == 1
        else:
            assert np.shape(value)[0] == b, key
    # sanity of the values on a pressed stack of nearly horizontal rods
    assert np.all(out["order"] > 0.99)
    assert np.all(out["coordination"] > 1)
    assert np.all(out["box_width"] == 10.0)
    assert np.all(np.isfinite(out["packing_fraction"]))
    assert np.all((out["packing_fraction"] > 0.6) & (out["packing_fraction"] < 0.95))
    assert not np.any(out["neighbor_overflow"])
    edges = out["orientation_bins"]
    np.testing.assert_allclose(np.sum(out["orientation_hist"] * np.diff(edges), axis=1), 1.0,
                               rtol=1e-5)


def test_vmap_over_batch_equals_one_at_a_time(piles):
    both = stack(piles)
    together = jax.device_get(measure(both.model, both.params, both.state))
    for k, sim in enumerate(piles):
        one = batched(sim)
        alone = jax.device_get(measure(one.model, one.params, one.state))
        for key, value in together.items():
            if key.endswith(("_depth", "_bins")):
                np.testing.assert_array_equal(value, alone[key])
                continue
            a, b = np.asarray(value[k]), np.asarray(alone[key][0])
            if a.dtype == bool or np.issubdtype(a.dtype, np.integer):
                np.testing.assert_array_equal(a, b, err_msg=key)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True,
                                           err_msg=key)
    # the batch members really differ (the check above is not vacuous)
    assert together["order"][0] != together["order"][1]


def test_refuses_an_unbatched_state(piles):
    with pytest.raises(ValueError, match="batch axis"):
        measure(piles[0].model, piles[0].params, piles[0].state)
    assert index(stack(piles).state, 1).step.shape == ()

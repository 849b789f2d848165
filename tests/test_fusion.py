"""The contact pass's materialisation point (jaxdem.engine.fusion.stored) is the
identity, in values and in gradients, under jit and vmap, and stays in the compiled
program as a buffer its consumers read."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem.engine.fusion import stored


def _chain(x):
    a = jnp.sin(x) * 1.5 + x * x
    a = stored(a)
    return jnp.sum(a * x, axis=-1), jnp.sum(a - x, axis=-1)


def test_stored_is_the_identity_in_values_and_gradients():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(5, 4)))
    a, b = stored(x, 2.0 * x)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(b), 2.0 * np.asarray(x))
    flags = stored(x > 0)
    assert flags.dtype == jnp.bool_ and bool(jnp.all(flags == (x > 0)))
    plain = lambda x: jnp.sum((jnp.sin(x) * 1.5 + x * x) * x)  # noqa: E731
    through = lambda x: jnp.sum(stored(jnp.sin(x) * 1.5 + x * x) * x)  # noqa: E731
    tol = 10 * float(jnp.finfo(x.dtype).eps)
    np.testing.assert_allclose(np.asarray(jax.grad(through)(x)), np.asarray(jax.grad(plain)(x)),
                               rtol=tol, atol=0)
    batched = jax.jit(jax.vmap(_chain))(jnp.stack([x, -x]))
    np.testing.assert_allclose(np.asarray(batched[0][1]), np.asarray(jax.jit(_chain)(-x)[0]),
                               rtol=tol)


def test_stored_array_is_a_buffer_in_the_compiled_program():
    """XLA keeps the one-element update (the materialisation point); if a later XLA
    simplified it away, the contact chain would be recomputed in every consumer again."""
    x = jnp.zeros((64, 4))
    text = jax.jit(_chain).lower(x).compile().as_text()
    assert "dynamic-update-slice" in text or "scatter" in text

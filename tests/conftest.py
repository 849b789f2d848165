"""Shared test set-up: a persistent compilation cache so that scenes with the same
static model compile once per test run (and once across pytest-xdist workers)."""

import os

import jax

_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                      ".pytest_cache", "jax")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

"""The XLA options jaxdem sets for its CPU programs, before JAX starts a backend.

Both measured on jaxdem's step by ``python benchmarks/xla_option.py`` (one process
per side, alternated; tables in ``benchmarks/README.md``):

- ``--xla_cpu_use_fusion_emitters=false``: XLA's classic loop emitters instead of
  its MLIR fusion emitters compile the step about 30 % faster (chunk compile 3.5
  -> 2.6 s on a settled 1,000-rod pile, 6.7 -> 4.6 s on a cohesive deposition), and
  the compiled step runs as fast or faster (5-12 %). A test suite or a sweep of
  many small scenes is mostly compilation.
- ``--xla_cpu_experimental_ynn_fusion_type=`` (no YNNPACK fusions): XLA hands the
  step's small reductions (sums over a pair's four contact slots) to YNNPACK,
  which runs each on one thread; XLA's own loop fusions split them over the
  cores. On two cores the step is 1.16-1.55x faster (best of 5-6 alternated
  rounds: settled 1,000-rod pile 1.27 -> 1.09 ms, cohesive deposition 1.28 ->
  0.83 ms); on one core it changes nothing. Measured on jaxlib 0.10.2, so set
  from 0.10.2 to the last 0.10 release.

Each changes results at round-off only: the loop emitters move the cohesive
reference scene by 3e-13 w over 1,000 steps, the YNNPACK option leaves the three
reference scenes of ``tests/test_trajectories.py`` bit for bit. On a settled
1,000-rod pile positions then differ by up to 1.7e-5 w after 1,200 steps, which is
that pile's own sensitivity (one grain moved by 1e-15 w spreads to 1e-4 w in 1,000
steps: frictional contacts switching between sticking and sliding). They are set:

- only while no JAX backend has started (options are read when one starts);
- only on the jaxlib versions they were measured on (an option XLA does not know
  aborts the process, so a newer jaxlib is left at its defaults);
- never over an option ``XLA_FLAGS`` already names (each option on its own), and
  not at all when the environment sets ``JAXDEM_XLA_DEFAULTS=0``.
"""

from __future__ import annotations

import os

# (option, value, jaxlib versions [from, to) it was measured on)
OPTIONS = (("xla_cpu_use_fusion_emitters", "false", (0, 10, 0), (0, 11, 0)),
           ("xla_cpu_experimental_ynn_fusion_type", "", (0, 10, 2), (0, 11, 0)))
FLAGS = tuple(f"--{name}={value}" for name, value, _, _ in OPTIONS)


def flags_for(version: tuple) -> tuple:
    """The flags of :data:`OPTIONS` measured on jaxlib ``version`` (major, minor, patch)."""
    return tuple(flag for (_, _, lo, hi), flag in zip(OPTIONS, FLAGS) if lo <= version < hi)


def _jaxlib_version() -> tuple:
    try:
        import jaxlib

        parts = [int("".join(c for c in p if c.isdigit()) or 0)
                 for p in jaxlib.__version__.split(".")[:3]]
        return tuple(parts + [0] * (3 - len(parts)))
    except (ImportError, ValueError, AttributeError):
        return (0, 0, 0)


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)
    except Exception:  # a JAX without this internal: do not guess
        return True


def apply() -> bool:
    """Add each of :data:`FLAGS` to ``XLA_FLAGS`` where it is safe and wanted; True if
    any was added."""
    if os.environ.get("JAXDEM_XLA_DEFAULTS", "1") == "0":
        return False
    measured = flags_for(_jaxlib_version())
    if not measured or _backend_started():
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    new = [flag for flag in measured if flag.split("=")[0] + "=" not in flags]
    if not new:
        return False
    os.environ["XLA_FLAGS"] = " ".join([flags] + new).strip()
    return True

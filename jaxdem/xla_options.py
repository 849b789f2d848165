"""The XLA option jaxdem sets for its CPU programs, before JAX starts a backend.

XLA's CPU backend compiles jaxdem's step about 30 % faster with its classic
loop emitters than with the MLIR fusion emitters it uses by default, and the
compiled step runs as fast or faster (``python benchmarks/xla_option.py``, table
in ``benchmarks/README.md``: chunk compile 3.5 -> 2.6 s on a settled 1,000-rod
pile and 6.7 -> 4.6 s on a cohesive deposition; the step 5-12 % faster;
trajectories equal to 3e-13 w over 1,000 steps). A test
suite or a sweep of many small scenes is mostly compilation, so this is set by
default:

- only while no JAX backend has started (the option is read when one starts);
- only on the jaxlib versions it was measured on (an option XLA does not know
  aborts the process, so a newer jaxlib is left at its defaults);
- never when ``XLA_FLAGS`` already names the option, or when the environment
  sets ``JAXDEM_XLA_DEFAULTS=0``.
"""

from __future__ import annotations

import os

OPTION = "xla_cpu_use_fusion_emitters"
FLAG = f"--{OPTION}=false"
MEASURED_ON = ((0, 10), (0, 11))  # jaxlib versions [from, to) with the option, measured


def _jaxlib_version() -> tuple:
    try:
        import jaxlib

        return tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    except (ImportError, ValueError, AttributeError):
        return (0, 0)


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)
    except Exception:  # a JAX without this internal: do not guess
        return True


def apply() -> bool:
    """Add :data:`FLAG` to ``XLA_FLAGS`` where it is safe and wanted; True if it did."""
    if os.environ.get("JAXDEM_XLA_DEFAULTS", "1") == "0":
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    if OPTION in flags:
        return False
    if not MEASURED_ON[0] <= _jaxlib_version() < MEASURED_ON[1]:
        return False
    if _backend_started():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True

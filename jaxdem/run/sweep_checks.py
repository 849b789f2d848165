"""What ``jaxdem sweep`` checks before it compiles, and says when a write fails.

Kept apart from :mod:`jaxdem.run.sweep` (the runner): the outputs of a sweep
(``OUT``, ``OUT.parts.npz``, ``OUT.ckpt``) are probed with
:func:`jaxdem.io.outputs.check_output_file`; ``--resume`` reads the parts file and
every batch checkpoint in full, so a damaged one is one line (exit status 2)
before any batch runs.
"""

from __future__ import annotations

import glob
import os

from ..io.outputs import check_output_file, reason, target_of


def check_outputs(out: str):
    """The result file and the progress files next to it can be written."""
    from .checkpoint import checkpoint_path
    from .sweep import parts_path

    check_output_file(out, "out")
    check_output_file(parts_path(out), "out (its parts file)")
    check_output_file(checkpoint_path(out), "out (its checkpoint)")


def batch_checkpoints(out: str) -> list:
    """The batch checkpoints of the sweep writing ``out`` that exist now."""
    from .checkpoint import checkpoint_path

    cpath = checkpoint_path(out)
    found = [cpath] if os.path.exists(cpath) else []
    return found + sorted(glob.glob(glob.escape(cpath) + ".b[0-9]*"))


def check_resume(out: str, sweep):
    """The parts file of ``out`` was made for ``sweep`` and every checkpoint reads
    back whole; else one ConfigError line naming the file."""
    from .checkpoint import verify
    from .sweep import parts_path, read_parts

    read_parts(parts_path(out), sweep)
    for path in batch_checkpoints(out):
        verify(path)


def write_failed_midway(out: str, exc: OSError) -> str:
    """The line for a parts file or checkpoint that could not be written during the run."""
    from .sweep import parts_path

    target = target_of(getattr(exc, "filename", None)) or out
    kept = (f"the finished batches are kept in {parts_path(out)}: continue with --resume"
            if os.path.exists(parts_path(out)) else "nothing was kept")
    return f"jaxdem sweep: cannot write {target} ({reason(exc)}); {kept}"

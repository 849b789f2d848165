"""Outputs of a command: checked before anything compiles, kept when writing fails.

Before a run (no jax work): every output (result file, checkpoint, snapshot,
figures directory, reports) must have a directory that exists, or that can be
created in an existing one, where a file can be created. The check makes and
removes a probe file (and the directory, when it had to make it), so a refused
command leaves nothing behind; a refusal is one :class:`ConfigError` line
naming the option (exit status 2).

After a run: when the result cannot be written anyway (disk full, permissions
changed meanwhile), the final state is kept in the checkpoint and the message
says where it is and how to write the result from it: rerunning the command
with ``--resume`` writes the result from a finished checkpoint without stepping.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from typing import Callable, Optional

from ..protocol.scene import ConfigError

PROBE_PREFIX = ".jaxdem-probe-"


class OutputError(RuntimeError):
    """Writing an output failed after the work was done; the message (one line)
    says where the work is kept and how to write the output from it (exit status 1)."""


def reason(exc: BaseException) -> str:
    """The short cause of an exception: ``strerror`` of an OSError, else its text."""
    text = getattr(exc, "strerror", None)
    if not text and str(exc):
        text = str(exc).splitlines()[0]
    return text or type(exc).__name__


def target_of(filename: Optional[str]) -> Optional[str]:
    """The file an atomic write was making, from the name of its temporary file
    (``.NAME.XXXXXXXX.tmp``, :func:`jaxdem.io.results.atomic_path`); other names unchanged."""
    if not filename:
        return filename
    directory, base = os.path.split(os.fspath(filename))
    if base.startswith(".") and base.endswith(".tmp") and base.count(".") >= 3:
        return os.path.join(directory, base[1:].rsplit(".", 2)[0])
    return os.fspath(filename)


def _probe(directory: str, option: str):
    """Create and remove a file in ``directory`` (made, and removed again, if missing)."""
    made = False
    try:
        if not os.path.isdir(directory):
            os.mkdir(directory)
            made = True
        fd, probe = tempfile.mkstemp(dir=directory, prefix=PROBE_PREFIX)
        os.close(fd)
        os.remove(probe)
    except OSError as exc:
        what = "create a file in" if made or os.path.isdir(directory) else "create directory"
        raise ConfigError(f"{option}: cannot {what} {directory}: {reason(exc)}") from None
    finally:
        if made:
            with contextlib.suppress(OSError):
                os.rmdir(directory)


def _creatable(directory: str, option: str):
    """``directory`` exists, or its parent is an existing directory (a deeper
    missing path is refused as a likely typo); a file in the way is named."""
    ancestor = directory
    while not os.path.exists(ancestor):
        parent = os.path.dirname(ancestor) or os.curdir
        if parent == ancestor:
            break
        ancestor = parent
    if os.path.exists(ancestor) and not os.path.isdir(ancestor):
        raise ConfigError(f"{option}: {ancestor} is not a directory")
    if ancestor != directory and ancestor != (os.path.dirname(directory) or os.curdir):
        raise ConfigError(f"{option}: directory {directory} does not exist")


def check_output_file(path: str, option: str):
    """Refuse (one ConfigError line naming ``option``) a file that cannot be written.

    Its directory may be missing if its parent exists (``results/run.h5`` in a
    fresh checkout): the writer creates it (:func:`jaxdem.io.results.atomic_path`). A
    file can be created there (probed, then removed); nothing is left behind.
    """
    path = os.path.normpath(os.fspath(path))
    if os.path.isdir(path):
        raise ConfigError(f"{option}: {path} is a directory")
    directory = os.path.dirname(path) or os.curdir
    _creatable(directory, option)
    _probe(directory, option)


def check_output_dir(path: str, option: str):
    """A directory where files can be created: it exists, or can be made in an
    existing parent (probed with a file, then removed); else one ConfigError line."""
    path = os.path.normpath(os.fspath(path))
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{option}: {path} exists and is not a directory")
    parent = os.path.dirname(path) or os.curdir
    if not os.path.isdir(path):
        _creatable(parent, option)
        if not os.path.isdir(parent):
            raise ConfigError(f"{option}: directory {parent} does not exist")
    _probe(path, option)


def tolerant(save: Callable, path: str, command: str) -> Callable:
    """``save(runner)`` for the periodic checkpoints: a failed write is reported
    once on stderr and the run goes on (the result may still be written)."""
    failed = []

    def periodic(runner):
        try:
            save(runner)
        except OSError as exc:
            if not failed:
                print(f"{command}: warning: cannot write checkpoint {path} ({reason(exc)}); "
                      "the run goes on", file=sys.stderr)
            failed.append(exc)

    return periodic


def keep_state(save: Callable, runner, path: str) -> tuple:
    """Save ``runner`` to the checkpoint ``path``, else to the temporary directory.

    ``save(runner, file)`` writes a checkpoint. Returns ``(where, sentence)``:
    the file holding the state (None if none could be written) and what to do.
    """
    try:
        save(runner, path)
        return path, (f"the final state is in the checkpoint {path}: rerun the same command "
                      "with --resume to write the result from it without stepping")
    except Exception as exc:  # keep the state whatever broke the write
        first = reason(exc)
    if os.path.exists(path):
        return path, (f"the final state could not be saved ({first}); the last checkpoint "
                      f"{path} is kept: rerun the same command with --resume to continue from it")
    spare = os.path.join(tempfile.gettempdir(), os.path.basename(path))
    if os.path.abspath(spare) != os.path.abspath(path):
        with contextlib.suppress(Exception):
            save(runner, spare)
            return spare, (f"the final state is in {spare} (the checkpoint {path} could not be "
                           f"written: {first}): move it to {path} and rerun the same command "
                           "with --resume")
    return None, f"the final state is lost (checkpoint {path}: {first})"


def failed_write(target: str, exc: BaseException, kept: str) -> str:
    """One line: ``target`` could not be written, and ``kept`` (where the work is)."""
    return f"cannot write {target} ({reason(exc)}); {kept}"

"""Outputs that cannot be written and files that are not ours, through the command line.

Every case runs the command line's ``main`` in this process (as tests/test_cli.py
does), with a compile-event listener that counts how many compilations happened and,
where nothing may compile, JAX's caches cleared first. An output that cannot be
created and an input that is not a jaxdem result or checkpoint must give exit status
2, one line on stderr naming the option or the file, no traceback; an output case
must also compile nothing and leave no file behind. A result whose write fails at
the end (a writer that raises "No space left on device") leaves a checkpoint from
which ``--resume`` writes the result without stepping.

Scenes are tiny (4 grains, 0.002 s).
"""

import errno
import json
import os

import h5py
import jax
import jax.monitoring
import numpy as np
import pytest

from jaxdem.cli import main
from jaxdem.run import checkpoint, runner
from jaxdem.io import outputs, results as io
from jaxdem.protocol.scene import ConfigError

SCENE = ["--aspect", "2", "--bond", "0", "--particles", "4", "--seed", "3", "--insertion",
         "surface", "--drop-height", "2", "--feed-rate", "3000", "--k-n", "100",
         "--max-relax-time", "0.002", "--chunk-steps", "200", "--no-progress"]
SWEEP = """\
[scene]
n_grains = 4
insertion = "surface"
drop_height = 2.0
feed_rate = 3000.0
k_n = 100.0
max_relax_time = 0.002
chunk_steps = 200
seed = 3
[grid]
aspect_ratio = [2.0]
[sweep]
workers = 1
"""

def _full(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), args[0] if args else None)


def _refuse(self, length):
    raise AssertionError("a chunk was integrated")


@pytest.fixture
def jaxdem(monkeypatch, capfd):
    """``jaxdem(cwd, *argv, FAIL_WRITE=..., NO_STEPPING=...)`` runs the command line's
    ``main`` in ``cwd``, in this process: (exit status, stderr lines, compilations,
    stdout). Unless it is to write (FAIL_WRITE: the result writer raises ENOSPC) or
    resume (NO_STEPPING: integrating a chunk is an error), JAX's caches are cleared
    first, so a command that compiles anything counts it as a fresh process would."""
    compiles = []

    def listener(event, duration, **kwargs):
        if event.startswith("/jax/core/compile"):
            compiles.append(event)

    def run(cwd, *argv, FAIL_WRITE=None, NO_STEPPING=None):
        with monkeypatch.context() as patch:
            patch.chdir(cwd)
            if FAIL_WRITE:
                patch.setattr(io, "write_result", _full)
            if NO_STEPPING:
                patch.setattr(runner.Runner, "_chunk", _refuse)
            if not (FAIL_WRITE or NO_STEPPING):
                jax.clear_caches()
            capfd.readouterr()
            start = len(compiles)
            code = main([str(a) for a in argv])
            out, err = capfd.readouterr()
        return code, err.strip().splitlines(), len(compiles) - start, out

    jax.monitoring.register_event_duration_secs_listener(listener)
    yield run
    jax.monitoring.unregister_event_duration_listener(listener)


def listing(root):
    """Every path under ``root`` (relative), sorted."""
    return sorted(os.path.relpath(os.path.join(d, n), root)
                  for d, dirs, files in os.walk(root) for n in dirs + files)


def assert_refused(code, err, *words):
    assert code == 2, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    for word in words:
        assert word in err[0], (word, err)


def write_result(path, version=None):
    """A small genuine result file (synthetic state, no simulation)."""
    b, n = 1, 4
    io.write_result(str(path), config="[scene]\n", aspect=[2.0], bond=[0.0],
                    position=np.zeros((b, n, 2)), angle=np.zeros((b, n)),
                    active=np.ones((b, n), bool), relaxed=[True], steps=[10], dt=1e-5,
                    wall_seconds=0.0, width=1e-3)
    if version is not None:
        with h5py.File(path, "a") as f:
            f.attrs["format_version"] = version
    return path


def write_archive(path, fmt):
    """An ``.npz`` archive like a checkpoint, claiming format ``fmt``."""
    with open(path, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps({"format": fmt, "jaxdem_version": "9.0"})),
                 **{"state.step": np.arange(1000)})
    return path


def truncate(path):
    """Cut ``path`` to half its length (a copy that did not finish)."""
    data = open(path, "rb").read()
    open(path, "wb").write(data[:len(data) // 2])
    return path


@pytest.fixture
def work(tmp_path):
    """A working directory holding an ordinary file ``some_file``, a good result
    ``good.h5`` and the sweep file ``s.toml``."""
    (tmp_path / "some_file").write_text("an ordinary file\n")
    write_result(tmp_path / "good.h5")
    (tmp_path / "s.toml").write_text(SWEEP)
    return tmp_path


# ---- outputs that cannot be created: refused before anything compiles --------------------

OUTPUTS = {
    "deposit out under a file": (["deposit", *SCENE, "--out", "some_file/x.h5"],
                                 ["out:", "some_file"]),
    "deposit out too deep": (["deposit", *SCENE, "--out", "no/such/x.h5"], ["out:", "no/such"]),
    "deposit checkpoint is a directory": (["deposit", *SCENE, "--out", "blocked.h5"],
                                          ["checkpoint", "blocked.h5.ckpt"]),
    "deposit snapshot under a file": (["deposit", *SCENE, "--out", "x.h5", "--snapshot",
                                       "some_file/s.png"], ["snapshot:", "some_file"]),
    "plot out is a file": (["plot", "good.h5", "--out", "some_file"], ["out:", "some_file"]),
    "plot out under a file": (["plot", "good.h5", "--out", "some_file/figs"],
                              ["out:", "some_file"]),
    "sweep out under a file": (["sweep", "s.toml", "--out", "some_file/s.h5"],
                               ["out:", "some_file"]),
    "sweep parts file is a directory": (["sweep", "s.toml", "--out", "p.h5"],
                                        ["parts", "p.h5.parts.npz"]),
    "calibrate out under a file": (["calibrate", "restitution", "--out", "some_file/cal"],
                                   ["out:", "some_file"]),
}


@pytest.mark.parametrize("case", list(OUTPUTS))
def test_an_output_that_cannot_be_created_is_refused_before_compiling(jaxdem, work, case):
    argv, words = OUTPUTS[case]
    (work / "blocked.h5.ckpt").mkdir()
    (work / "p.h5.parts.npz").mkdir()
    before = listing(work)
    code, err, compiles, _ = jaxdem(work, *argv)
    assert_refused(code, err, *words)
    assert compiles == 0
    assert listing(work) == before


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="needs POSIX permissions that apply (not root)")
def test_a_directory_without_write_permission_is_refused(jaxdem, work):
    locked = work / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        code, err, compiles, _ = jaxdem(work, "deposit", *SCENE, "--out", "locked/x.h5")
        assert_refused(code, err, "out:", "locked")
        assert compiles == 0 and os.listdir(locked) == []
    finally:
        locked.chmod(0o755)


# ---- files that are not ours: one line naming the file ----------------------------------

def _bad_result(work, kind):
    """A result-like file of ``kind`` in ``work``: its name."""
    path = work / f"{kind}.h5"
    if kind == "junk":
        path.write_bytes(b"these are not the bytes of an HDF5 file\n")
    elif kind == "foreign":
        with h5py.File(path, "w") as f:
            f["something"] = np.zeros(3)
    elif kind == "newer":
        write_result(path, version=io.FORMAT_VERSION + 1)
    else:
        truncate(write_result(path))
    return path.name


RESULT_KINDS = {"junk": "not an HDF5 file", "foreign": "not a jaxdem result",
                "newer": "format version", "truncated": "truncated"}


@pytest.mark.parametrize("kind", list(RESULT_KINDS))
def test_plot_refuses_a_file_that_is_not_a_readable_result(jaxdem, work, kind):
    name = _bad_result(work, kind)
    code, err, compiles, _ = jaxdem(work, "plot", name, "--out", "figs")
    assert_refused(code, err, name, RESULT_KINDS[kind])
    assert not (work / "figs").exists()


def _bad_archive(path, kind, fmt):
    """An unusable checkpoint (or parts file) of ``kind`` at ``path``."""
    if kind == "junk":
        path.write_bytes(b"not a checkpoint at all\n")
    elif kind == "result":
        write_result(path)
    elif kind == "newer":
        stem, _, number = fmt.rpartition("-")
        write_archive(path, f"{stem}-{int(number) + 1}")
    else:
        truncate(write_archive(path, fmt))


ARCHIVE_KINDS = {"junk": "not an .npz archive", "result": "HDF5 file",
                 "newer": "newer jaxdem", "truncated": "truncated or damaged"}


@pytest.mark.parametrize("kind", list(ARCHIVE_KINDS))
def test_deposit_resume_refuses_a_checkpoint_that_is_not_ours(jaxdem, work, kind):
    _bad_archive(work / "x.h5.ckpt", kind, checkpoint.FORMAT)
    code, err, compiles, _ = jaxdem(work, "deposit", *SCENE, "--out", "x.h5", "--resume")
    assert_refused(code, err, "x.h5.ckpt", ARCHIVE_KINDS[kind])
    assert compiles == 0 and not (work / "x.h5").exists()


@pytest.mark.parametrize("kind", list(ARCHIVE_KINDS))
def test_sweep_resume_refuses_a_parts_file_that_is_not_ours(jaxdem, work, kind):
    from jaxdem.run.sweep import PARTS_FORMAT

    _bad_archive(work / "s.h5.parts.npz", kind, PARTS_FORMAT)
    code, err, compiles, _ = jaxdem(work, "sweep", "s.toml", "--out", "s.h5", "--resume")
    assert_refused(code, err, "s.h5.parts.npz", ARCHIVE_KINDS[kind])
    assert compiles == 0 and not (work / "s.h5").exists()


# ---- the write fails at the end: the state is kept, --resume writes it ------------------

def test_deposit_whose_result_cannot_be_written_keeps_a_checkpoint_to_resume(jaxdem, work):
    code, err, _, _ = jaxdem(work, "deposit", *SCENE, "--out", "x.h5", FAIL_WRITE="1")
    assert code == 1, err
    assert not any("Traceback" in line for line in err), err
    line = err[-1]
    for word in ("cannot write x.h5", os.strerror(errno.ENOSPC), "x.h5.ckpt", "--resume"):
        assert word in line, (word, err)
    assert listing(work) == sorted(["good.h5", "s.toml", "some_file", "x.h5.ckpt"])
    steps = checkpoint.read_header(str(work / "x.h5.ckpt")).steps

    code, err, _, out = jaxdem(work, "deposit", *SCENE, "--out", "x.h5", "--resume",
                               NO_STEPPING="1")
    assert code == 0, err
    assert "wrote x.h5" in out
    assert tuple(io.read_result(str(work / "x.h5"))["steps"]) == steps
    assert not (work / "x.h5.ckpt").exists()


def test_sweep_whose_result_cannot_be_written_keeps_its_parts_to_resume(jaxdem, work):
    code, err, _, _ = jaxdem(work, "sweep", "s.toml", "--out", "s.h5", "--no-progress",
                             FAIL_WRITE="1")
    assert code == 1, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    for word in ("cannot write s.h5", os.strerror(errno.ENOSPC), "s.h5.parts.npz", "--resume"):
        assert word in err[0], (word, err)
    assert (work / "s.h5.parts.npz").exists() and not (work / "s.h5").exists()

    code, err, _, out = jaxdem(work, "sweep", "s.toml", "--out", "s.h5", "--resume",
                               "--no-progress", NO_STEPPING="1")
    assert code == 0, err
    assert io.read_result(str(work / "s.h5"))["steps"].shape == (1,)
    assert listing(work) == sorted(["good.h5", "s.h5", "s.toml", "some_file"])


# ---- the pieces, in process ---------------------------------------------------------------

def test_the_probe_leaves_nothing_and_names_what_failed(tmp_path, monkeypatch):
    outputs.check_output_file(str(tmp_path / "new" / "r.h5"), "out")
    outputs.check_output_dir(str(tmp_path / "figs"), "out")
    assert os.listdir(tmp_path) == []

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(outputs.tempfile, "mkstemp", denied)
    with pytest.raises(ConfigError, match=r"^out: cannot create a file in .*: Permission denied$"):
        outputs.check_output_file(str(tmp_path / "r.h5"), "out")
    with pytest.raises(ConfigError, match=r"^snapshot: cannot create a file in .*new"):
        outputs.check_output_file(str(tmp_path / "new" / "s.png"), "snapshot")
    assert os.listdir(tmp_path) == []


def test_keep_state_falls_back_to_the_temporary_directory(tmp_path, monkeypatch):
    spare_dir = tmp_path / "spare"
    spare_dir.mkdir()
    monkeypatch.setattr(outputs.tempfile, "tempdir", str(spare_dir))
    target = str(tmp_path / "x.h5.ckpt")
    written = []

    def save(runner, path):
        if path == target:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        written.append(path)

    where, sentence = outputs.keep_state(save, None, target)
    assert where == str(spare_dir / "x.h5.ckpt") and written == [where]
    assert f"move it to {target}" in sentence

    open(target, "w").close()  # an older periodic checkpoint is kept as it is
    where, sentence = outputs.keep_state(save, None, target)
    assert where == target and "last checkpoint" in sentence

    def broken(runner, path):
        raise OSError(errno.EIO, os.strerror(errno.EIO), path)

    os.remove(target)
    where, sentence = outputs.keep_state(broken, None, target)
    assert where is None and "lost" in sentence


def test_open_result_and_verify_refuse_damaged_contents(tmp_path):
    path = tmp_path / "r.h5"
    write_result(path)
    assert io.open_result(str(path))["steps"].tolist() == [10]
    with pytest.raises(io.ResultFileError, match=r"r\.h5\.missing: no such file$"):
        io.check_result_file(str(tmp_path / "r.h5.missing"))

    ckpt = write_archive(tmp_path / "c.ckpt", checkpoint.FORMAT)
    data = bytearray(ckpt.read_bytes())
    data[data.index(np.arange(1000).tobytes()) + 800] ^= 0xFF  # flip a byte of an array
    ckpt.write_bytes(bytes(data))
    assert checkpoint.read_archive(str(ckpt), checkpoint.FORMAT)[0]["format"]  # meta: intact
    with pytest.raises(ConfigError, match=r"^resume: cannot read checkpoint .*truncated or dam"):
        checkpoint.verify(str(ckpt))  # an array: not


def test_failed_checkpoints_during_the_run_are_reported_not_fatal(tmp_path, capsys):
    import types

    from jaxdem import cli

    def full(runner, path=None):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)

    periodic = outputs.tolerant(full, "x.h5.ckpt", "jaxdem deposit")
    periodic(None)
    periodic(None)  # reported once, never raised
    boundary = types.SimpleNamespace(state=types.SimpleNamespace(step=np.array([40])))
    assert cli._interrupted(full, boundary, "x.h5.ckpt") == 130
    args = types.SimpleNamespace(keep_checkpoint=True, out="x.h5", snapshot="s.png")

    def no_snapshot(result, png):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), png)

    assert cli._after_result(args, full, None, "x.h5.ckpt", no_snapshot) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(os.strerror(errno.ENOSPC) in line for line in err[:3]), err
    assert "warning" in err[0] and "interrupted at step 40" in err[1]
    assert "wrote x.h5" in err[2] and "snapshot s.png" in err[3]

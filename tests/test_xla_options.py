"""jaxdem's default XLA options for CPU (jaxdem.xla_options): set only where it is safe."""

import os
import subprocess
import sys

from jaxdem import xla_options

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _apply(monkeypatch, flags=None, version=(0, 10, 2), started=False, opt_out=None):
    for name, value in (("XLA_FLAGS", flags), ("JAXDEM_XLA_DEFAULTS", opt_out)):
        if value is None:
            monkeypatch.delenv(name, raising=False)
        else:
            monkeypatch.setenv(name, value)
    monkeypatch.setattr(xla_options, "_jaxlib_version", lambda: version)
    monkeypatch.setattr(xla_options, "_backend_started", lambda: started)
    return xla_options.apply(), os.environ.get("XLA_FLAGS")


def test_option_added_only_where_safe_and_wanted(monkeypatch):
    both = " ".join(xla_options.FLAGS)
    assert _apply(monkeypatch) == (True, both)
    # other flags are kept
    assert _apply(monkeypatch, flags="--xla_force_host_platform_device_count=2") == (
        True, "--xla_force_host_platform_device_count=2 " + both)
    # the user's own choice of an option wins; the other is still added
    own = "--xla_cpu_use_fusion_emitters=true"
    assert _apply(monkeypatch, flags=own) == (True, own + " " + xla_options.FLAGS[1])
    own_both = own + " --xla_cpu_experimental_ynn_fusion_type=reduce"
    assert _apply(monkeypatch, flags=own_both) == (False, own_both)
    # opted out, a backend already started, or a jaxlib it was not measured on: untouched
    assert _apply(monkeypatch, opt_out="0") == (False, None)
    assert _apply(monkeypatch, started=True) == (False, None)
    assert _apply(monkeypatch, version=(0, 11, 0)) == (False, None)
    assert _apply(monkeypatch, version=(0, 4, 30)) == (False, None)
    # each option only from the jaxlib it was measured on
    assert _apply(monkeypatch, version=(0, 10, 0)) == (True, xla_options.FLAGS[0])


def test_a_fresh_process_gets_the_option_and_xla_accepts_it():
    code = ("import os, jaxdem, jax.numpy as jnp, jaxlib; "
            "print(os.environ.get('XLA_FLAGS'), jaxlib.__version__, float(jnp.ones(3).sum()), sep='|')")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXDEM_XLA_DEFAULTS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=dict(env, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT))
    assert out.returncode == 0, out.stderr[-2000:]
    flags, version, total = out.stdout.strip().split('|')
    expected = " ".join(xla_options.flags_for(xla_options._jaxlib_version())) or "None"
    assert flags == expected and float(total) == 3.0

"""Where the test suite's time goes: JAX tracing, lowering and XLA compilation per test.

A pytest plugin and its report. As a plugin it records, for every test, its wall time
and the seconds JAX spent tracing, lowering to MLIR and compiling in the test's
process (``jax.monitoring`` duration events; subprocesses a test starts are counted
in its wall time only), and writes one JSON file per pytest-xdist worker:

    PYTHONPATH=benchmarks SUITE_PROFILE_DIR=prof pytest -n 2 -p suite_profile
    python benchmarks/suite_profile.py prof            # totals, workers, slowest tests

A test's "other" time is its wall time less the three JAX phases: running the
compiled programs, Python, and subprocesses.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import sys
import time

import pytest

COMPILE = "/jax/core/compile/backend_compile_duration"
TRACE = "/jax/core/compile/jaxpr_trace_duration"
LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
HITS = "/jax/compilation_cache/cache_hits"
MISSES = "/jax/compilation_cache/cache_misses"

_seconds: collections.Counter = collections.Counter()
_counts: collections.Counter = collections.Counter()
_rows: list = []


def _on_duration(event, duration, **_):
    _seconds[event] += duration
    _counts[event] += 1


def _on_event(event, **_):
    _counts[event] += 1


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    s0, c0 = dict(_seconds), dict(_counts)
    t0 = time.perf_counter()
    yield
    wall = time.perf_counter() - t0
    seconds = {k: v - s0.get(k, 0.0) for k, v in _seconds.items() if v > s0.get(k, 0.0)}
    counts = {k: v - c0.get(k, 0) for k, v in _counts.items() if v > c0.get(k, 0)}
    _rows.append({"test": item.nodeid, "wall": wall, "seconds": seconds, "counts": counts})


def pytest_sessionfinish(session):
    if not _rows:
        return
    out = os.environ.get("SUITE_PROFILE_DIR", "suite-profile")
    os.makedirs(out, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(os.path.join(out, f"{worker}.json"), "w") as fh:
        json.dump(_rows, fh)


def report(directory: str, top: int = 30) -> str:
    rows, per_worker = [], {}
    for path in sorted(glob.glob(os.path.join(directory, "*.json"))):
        with open(path) as fh:
            mine = json.load(fh)
        per_worker[os.path.basename(path)[:-5]] = sum(r["wall"] for r in mine)
        rows += mine
    def phase(r, k):
        return r["seconds"].get(k, 0.0)

    total = sum(r["wall"] for r in rows)
    sums = {k: sum(phase(r, k) for r in rows) for k in (COMPILE, TRACE, LOWER)}
    n = {k: sum(r["counts"].get(k, 0) for r in rows) for k in (COMPILE, HITS, MISSES)}
    head = (f"{len(rows)} tests, {total:.0f} s of test wall time over the workers "
            f"({', '.join(f'{w} {s:.0f} s' for w, s in per_worker.items())})")
    phases = (f"XLA compilation {sums[COMPILE]:.0f} s ({n[COMPILE]} programs), tracing "
              f"{sums[TRACE]:.0f} s, lowering {sums[LOWER]:.0f} s, other "
              f"{total - sum(sums.values()):.0f} s; persistent cache: {n[HITS]} hits, "
              f"{n[MISSES]} misses")
    lines = [head, phases, "",
             "| wall [s] | compile [s] | programs | trace + lower [s] | other [s] | test |",
             "|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: -r["wall"])[:top]:
        jaxs = phase(r, COMPILE) + phase(r, TRACE) + phase(r, LOWER)
        lines.append(f"| {r['wall']:.1f} | {phase(r, COMPILE):.1f} | {r['counts'].get(COMPILE, 0)} "
                     f"| {phase(r, TRACE) + phase(r, LOWER):.1f} | {r['wall'] - jaxs:.1f} "
                     f"| {r['test']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(report(sys.argv[1] if len(sys.argv) > 1 else "suite-profile",
                 int(sys.argv[2]) if len(sys.argv) > 2 else 30))

"""Test-session settings, applied before any test module imports JAX.

Most of the suite's time is XLA compiling small programs that then run for
a few steps, so the tests compile with XLA's cheap pipeline (no backend
optimisation passes). Measured on the 2-core machine of 2026-12-18, quiet:
the default suite takes 10.6 minutes instead of 22 (18 CPU-minutes instead
of 39); tests/test_qmix.py and tests/test_mjx_batch.py alone 65 s instead
of 146 s. The programs compute the same things, only slower, which these
short runs do not feel. Float rounding may differ in the last bits; the
golden C-engine replays, whose contact-rich episodes grow such a difference
past their bound, compile with XLA's default pipeline (tests/golden).
Subprocesses (train.py, eval.py, Ray workers) inherit the setting through
the environment. Set XLA_FLAGS yourself with an optimisation level to test
with another pipeline; the slow learning tests (`-m slow`) keep XLA's
default, as training does.
"""

import os

import pytest

FAST_COMPILE_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def pytest_configure(config):
    flags = os.environ.get("XLA_FLAGS", "")
    # JAX reads XLA_FLAGS when its first backend starts, not on import, and
    # this hook runs before any test module is collected.
    selects_slow = "slow" in (config.getoption("markexpr") or "").replace("not slow", "")
    if "xla_backend_optimization_level" not in flags and not selects_slow:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAGS}".strip()


def pytest_collection_modifyitems(config, items):
    # `--dist loadgroup` sends ungrouped tests to the workers one by one, so a
    # module-scoped fixture (a compiled learner, a trained run) was built once
    # on each worker that got one of its module's tests. Each module is one
    # group unless its tests name another (the golden replays' two modules).
    # The suite's CPU time fell from 26 to 19 minutes (wall 15.1 to 11.4 on
    # the 2-core machine, 2026-12-21).
    if not config.pluginmanager.hasplugin("xdist"):  # `-p no:xdist`: the mark is unknown there
        return
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


def pytest_sessionfinish(session):
    # A pytest-xdist worker has 5 s after reporting its results to finish, or
    # execnet interrupts it (SIGINT). pytest's own exit then runs five full
    # garbage collections, each calling JAX's collector over every compiled
    # program the worker kept, and the interrupt surfaced as a KeyboardInterrupt
    # "ignored in _xla_gc_callback" after the last test (two runs of 742 and
    # 718 s, 2026-12-24). Dropping JAX's caches here, before the worker reports
    # (xdist sends its report after this hook), leaves those five collections
    # 29% and 44% of the objects. Measured at the end of the default suite on a
    # fast host (2026-12-24, 7.8 minutes): 5.0 and 3.4 s for the five in the two
    # workers before, 1.2 and 1.3 s after (the drop itself 5.5 and 2.3 s, spent
    # before the report, not after it).
    import sys

    if "jax" in sys.modules:
        import gc

        sys.modules["jax"].clear_caches()
        gc.collect()

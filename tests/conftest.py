"""Shared test settings, as the `flexserve` command runs: single-threaded BLAS (like CI's 2 cores)
and a short GIL switch interval (tests run simulated devices in their own process)."""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flexserve.cli import GIL_SWITCH_INTERVAL_S  # noqa: E402 - after the BLAS setting

sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)

KINDS = ("unit", "experiment", "live", "browser", "fuzz")  # declared in pyproject.toml; `pytest -m unit` is the fast core


def pytest_collection_modifyitems(config, items):
    """Every test says what kind it is, so that the fast core can run alone."""
    import pytest

    unmarked = [item.nodeid for item in items if not any(item.get_closest_marker(kind) for kind in KINDS)]
    # Live and browser tests run real processes against the wall clock on a 2-core machine whose
    # speed varies: one that fails on an assertion is run once more before it counts (the rerun is
    # reported). Each such rerun is a real-time margin that is too thin, and is open work.
    for item in items:
        if (item.get_closest_marker("live") or item.get_closest_marker("browser")) and not item.get_closest_marker("flaky"):
            item.add_marker(pytest.mark.flaky(reruns=1, only_rerun=["AssertionError"]))
    if unmarked:
        raise pytest.UsageError(f"mark every test with one of {', '.join(KINDS)} (pyproject.toml); unmarked: "
                                + ", ".join(unmarked[:10]) + (f" and {len(unmarked) - 10} more" if len(unmarked) > 10 else ""))

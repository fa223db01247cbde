"""Shared test settings, as the `flexserve` command runs: single-threaded BLAS (like CI's 2 cores)
and a short GIL switch interval (tests run simulated devices in their own process)."""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flexserve.cli import GIL_SWITCH_INTERVAL_S  # noqa: E402 - after the BLAS setting

sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)

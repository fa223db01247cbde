"""Shared test settings: single-threaded BLAS (as the `flexserve` command runs), like CI's 2 cores."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

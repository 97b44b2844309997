"""Shared set-up for the test suite."""

import os

# Two cores are shared by everything here: OpenBLAS threads fighting over them made large point-cloud
# transforms 4-5x slower. Set before numpy is first imported by any test module.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

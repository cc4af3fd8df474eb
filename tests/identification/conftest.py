"""Identification tests: single-threaded BLAS.

The fits do thousands of tiny (7x7) matrix operations; on a loaded machine a
multi-threaded OpenBLAS makes each of them some 40x slower. The variable only
takes effect when this file is imported before numpy (running this directory
alone); a project-wide tests/conftest.py doing the same would cover every run.
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

"""Root test configuration.

The identification fits do thousands of tiny matrix operations; a
multi-threaded OpenBLAS makes each many times slower on a small machine. This
runs before any test module imports numpy.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

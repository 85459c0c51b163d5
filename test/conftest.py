"""Session-wide test settings.

Two OpenMP threads are several times slower than one on a loaded 2-core machine (measured: a tiny
encoder step 40 ms with 1 thread, 150-600 ms with 2), and node tests run several processes at once,
so every test and every node process it starts uses one thread unless a test says otherwise.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

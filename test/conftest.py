"""Session-wide test settings.

Two OpenMP threads are several times slower than one on a loaded 2-core machine (measured: a tiny
encoder step 40 ms with 1 thread, 150-600 ms with 2), and node tests run several processes at once,
so every test and every node process it starts uses one thread unless a test says otherwise.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402  (after the environment: torch reads OMP_NUM_THREADS at import)
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    """Each test starts with one torch thread and leaves the count as it found it."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


_LEGACY: dict[int, object] = {}


def legacy_demo_bag(n_frames: int):
    """The generator-1 demo scenario (``sim.recipes.LEGACY_DEMO``, its first ``n_frames``),
    written once per test session: the importer tests' source scene (vehicles only, a roadside
    unit 4.9 m high)."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from v2x_ahd_ros.sim.cli import run_one
    from v2x_ahd_ros.sim.recipes import LEGACY_DEMO

    if n_frames not in _LEGACY:
        out = Path(tempfile.mkdtemp(prefix="legacy_demo_")) / "legacy_demo"
        run_one(out.name, dataclasses.replace(LEGACY_DEMO, n_frames=n_frames), out)
        _LEGACY[n_frames] = out
    return _LEGACY[n_frames]

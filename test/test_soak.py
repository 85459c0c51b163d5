"""60-second soak of the real node suite (bench/soak.py): 5 encoder processes + the ego's fusion
process with the shipped compact checkpoint, fed 10 Hz sweeps of 5 agents by the looping,
restamping player. No process crashes, every node stops cleanly, every cloud played is
accounted for (processed, dropped under a reason, lost on the way as counted by the node, or
still queued), the ego's fusion keeps producing frames, and no node's resident memory climbs
after warm-up (the 10-minute figures are in bench/README.md)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _soak_module():
    spec = importlib.util.spec_from_file_location("soak", REPO / "bench" / "soak.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["soak"] = mod          # dataclasses look their module up while being built
    spec.loader.exec_module(mod)
    return mod


def test_soak_60s(tmp_path: Path) -> None:
    soak = _soak_module()
    res = soak.run_soak(1.0, workdir=tmp_path, warmup_s=30.0, sample_s=2.0)
    print(soak.report(res, 30.0))
    assert not res.crashed, res.crashed
    assert set(res.exit_codes.values()) == {0}, res.exit_codes
    for agent, row in res.ledger.items():
        if agent == "fusion":
            continue
        assert row["played"] >= 100, row                   # >= 10 s worth of sweeps per agent
        assert row["unaccounted"] == 0, (agent, row)
        assert row["published"] >= 0.2 * row["played"], (agent, row)
    ego, fus = res.ledger[soak.EGO], res.ledger["fusion"]
    assert 0 < fus["frames"] <= ego["published"]
    # Every ego sweep is fused or, when the fusion falls more than max_lag_s behind on this
    # shared CPU, counted `behind`; the rest (<= 10 %: start-up, stale) is counted too.
    assert fus["frames"] + fus.get("drop:behind", 0) >= 0.9 * ego["published"], fus
    assert fus["frames"] >= 0.2 * ego["played"], fus          # >= 2 Hz of fused frames
    for proc, series in res.rss_mb.items():
        after = [v for t, v in series if t >= 30.0]
        assert len(after) >= 5, (proc, series)
        # A gross leak only: keeping ~1 MB per processed sweep (a cloud, a map) adds > 40 MB
        # between the first and last third of these 30 s (rsu_0 encodes ~2.3 sweeps/s here).
        # Medians of the thirds, as single samples jump by ~10 MB while large clouds wait in
        # the bounded queue; and rsu_0's heap still settles 15-20 MB higher in this window
        # (seen in CI; flat, -0.2 MB/min, over bench/soak.py's 10 minutes). Slow leaks are that
        # 10-minute run's job (its slope per process, bench/README.md).
        k = max(1, len(after) // 3)
        early, late = sorted(after[:k])[k // 2], sorted(after[-k:])[k // 2]
        assert late - early < 32.0, (proc, after)

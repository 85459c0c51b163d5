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
    ego = res.ledger[soak.EGO]
    assert 0 < res.ledger["fusion"]["frames"] <= ego["published"]
    assert res.ledger["fusion"]["frames"] >= 0.9 * ego["published"], res.ledger["fusion"]
    for proc, series in res.rss_mb.items():
        after = [v for t, v in series if t >= 30.0]
        assert len(after) >= 5, (proc, series)
        # 30 s after warm-up: a leak of 1 MB/min would be 0.5 MB. Single samples jump by
        # ~10 MB while large clouds wait in the bounded queue (rsu_0), so compare the medians of
        # the first and last third: a climb shows there, a transient queue does not.
        k = max(1, len(after) // 3)
        early, late = sorted(after[:k])[k // 2], sorted(after[-k:])[k // 2]
        assert late - early < 16.0, (proc, after)

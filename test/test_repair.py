"""v2x-ahd-bag-repair on MCAP files cut at every kind of offset: every message of every complete
chunk comes back (bytes and log times unchanged), nothing else does, the result is a bag that
rosbags and BagReader open; bad input fails with a clear error."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from v2x_ahd_ros.bag.layout import AgentInfo
from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.bag.repair import RepairError, mcap_is_complete, repair_bag
from v2x_ahd_ros.bag.writer import ScenarioWriter

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000_000_000_000


def _read(bag: Path) -> list[tuple[str, int, bytes]]:
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages()]


def _write(path: Path, frames: int = 12) -> list[int]:
    """A scenario bag flushed after every frame; returns the file size after each flush."""
    rng = np.random.default_rng(0)
    agents = [AgentInfo("cav_0"), AgentInfo("rsu_0", agent_type=1, sensor_height=5.0)]
    sizes = []
    with ScenarioWriter(path, agents) as w:
        w.write_agents()
        for i in range(frames):
            t = T0 + i * 100_000_000
            for a in agents:
                T = np.eye(4)
                T[:3, 3] = (i, 0.0, a.sensor_height)
                w.write_sweep(a.name, t, rng.uniform(-20, 20, (500, 4)).astype(np.float32), T)
            w.write_ground_truth(t, np.array([[5.0, 1.0, -1.0, 4.2, 1.8, 1.5, 0.2]]), [7], ["car"])
            w.flush()
            sizes.append((path / f"{path.name}.mcap").stat().st_size)
    return sizes


def test_repair_recovers_exactly_the_complete_chunks(tmp_path: Path) -> None:
    src = tmp_path / "src"
    sizes = _write(src)
    full = _read(src)
    per_frame = len(full) // len(sizes)       # 2 sweeps x (cloud, pose, tf) + GT = 7 (+/agents)
    mcap = src / "src.mcap"
    data = mcap.read_bytes()
    cuts = {"after chunk 5": sizes[4], "mid chunk 6": (sizes[4] + sizes[5]) // 2,
            "one byte into chunk 9": sizes[7] + 1, "inside the summary": len(data) - 40,
            "header only": 30}
    for name, cut in cuts.items():
        bag = tmp_path / name.replace(" ", "_")
        bag.mkdir()
        (bag / f"{bag.name}.mcap").write_bytes(data[:cut])      # no metadata.yaml: as killed
        from rosbags.rosbag2 import ReaderError

        with pytest.raises((ReaderError, FileNotFoundError)):   # unreadable before the repair
            _read(bag)
        rep = repair_bag(bag)
        got = _read(bag)
        complete = sum(1 for s in sizes if s <= cut)
        # the first chunk also holds /agents; a cut inside the summary keeps every message
        want = full if cut > sizes[-1] else [m for m in full if m[1] < T0 + complete * 100_000_000]
        assert got == want, (name, len(got), len(want))
        assert rep.messages == len(want)
        assert len(want) >= complete * per_frame
        assert mcap_is_complete(bag / f"{bag.name}.mcap")
        assert (bag / f"{bag.name}.mcap.truncated").stat().st_size == cut
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert meta["message_count"] == len(want)
        if want:
            hashes = {t["topic_metadata"]["type_description_hash"]
                      for t in meta["topics_with_message_count"]}
            assert all(h.startswith("RIHS01_") and h != "RIHS01_" + "0" * 64 for h in hashes)
            frames = list(BagReader(bag).frames())
            assert len(frames) == (len(sizes) if cut > sizes[-1] else complete)


def test_repair_cli_output_dir_and_errors(tmp_path: Path) -> None:
    src = tmp_path / "src"
    sizes = _write(src, frames=4)
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "x.mcap").write_bytes((src / "src.mcap").read_bytes()[: sizes[2] + 100])
    out = tmp_path / "fixed"
    r = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.tools.bag_repair", str(cut), "-o",
                        str(out)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "messages on" in r.stdout and "trailing bytes dropped" in r.stdout
    assert len(_read(out)) == 3 * 7 + 1
    assert (cut / "x.mcap").exists()                     # -o leaves the source alone
    # a complete bag is left alone; a non-MCAP file and a missing path are refused clearly
    rep = repair_bag(src)
    assert "already complete" in rep.stopped
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "bad.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RepairError, match="not an MCAP file"):
        repair_bag(bad)
    with pytest.raises(RepairError, match="no such bag"):
        repair_bag(tmp_path / "missing")
    two = tmp_path / "two"
    two.mkdir()
    for n in ("a.mcap", "b.mcap"):
        shutil.copy(src / "src.mcap", two / n)
    with pytest.raises(RepairError, match="exactly one"):
        repair_bag(two)
    r = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.tools.bag_repair", str(bad)],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 1 and "not an MCAP file" in r.stderr

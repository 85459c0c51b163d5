"""Streaming reader of scenario bags (rosbag2 directory with MCAP storage, or one .mcap file).

:class:`BagReader` is the facade over two parts: :class:`~v2x_ahd_ros.bag.records.McapRecordStream`
(mcap records -> raw, decodable messages; chunk-indexed seeks) and
:class:`~v2x_ahd_ros.bag.scenes.SceneAssembler` (agent list, topic routing, grouping by header
stamp with a re-ordering window, decoding into :class:`SceneFrame`). Memory stays bounded by a few
frames whatever the bag length.

Bad input never stops the iteration: corrupt chunks, undecodable messages, malformed clouds,
sweeps without a pose, unknown topics are skipped and counted in :attr:`BagReader.stats`, with a
warning naming the file, topic, stamp and problem. A truncated file yields everything before the
cut, then reports the corruption. ``strict=True`` raises :class:`BagError` instead.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from v2x_ahd_ros.bag.layout import AgentInfo
from v2x_ahd_ros.bag.records import BagError, BagMessage, McapRecordStream, ReadStats
from v2x_ahd_ros.bag.scenes import FrameInfo, SceneAssembler, SceneFrame

__all__ = ["BagError", "BagMessage", "BagReader", "FrameInfo", "ReadStats", "SceneFrame"]


class BagReader:
    """Streaming reader of one scenario bag. See the module docstring."""

    def __init__(self, path: str | Path, *, strict: bool = False, typestore: Any = None,
                 reorder_window_ns: int = 300_000_000,
                 intensity_scale: float | str = "auto") -> None:
        self.path = Path(path)
        self.name = self.path.stem if self.path.is_file() else self.path.name
        self.strict = strict
        stats = ReadStats()
        self.stream = McapRecordStream(self.path, strict=strict, typestore=typestore, stats=stats)
        self.scenes = SceneAssembler(self.stream, reorder_window_ns=reorder_window_ns,
                                     intensity_scale=intensity_scale)

    # -- the record stream --------------------------------------------------------------------
    @property
    def stats(self) -> ReadStats:
        return self.stream.stats

    @property
    def files(self) -> list[Path]:
        return self.stream.files

    @property
    def typestore(self) -> Any:
        # May change once: a bag's own types are registered into a private store.
        return self.stream.typestore

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """All raw messages (optionally only ``topics``) in file order, streaming."""
        return self.stream.messages(topics)

    def decode(self, m: BagMessage) -> Any:
        """Deserialize a raw message with the reader's typestore (raises on bad bytes)."""
        return self.stream.decode(m)

    # -- scenes ---------------------------------------------------------------------------------
    @property
    def reorder_window_ns(self) -> int:
        return self.scenes.reorder_window_ns

    @property
    def intensity_scale(self) -> float | str:
        return self.scenes.intensity_scale

    @property
    def agents(self) -> list[AgentInfo]:
        """The agent list from /agents, or inferred from the topics (with a warning)."""
        return self.scenes.agents

    def frames(self) -> Iterator[SceneFrame]:
        """Frames in stamp order (within the re-ordering window), streaming."""
        return self.scenes.frames()

    def scan(self) -> list[FrameInfo]:
        """Index the bag: stamps, agents with a sweep and their poses; clouds are not decoded."""
        return self.scenes.scan()

    def frame_at(self, stamp_ns: int, log_range: tuple[int, int] | None = None
                 ) -> SceneFrame | None:
        """The frame with header stamp ``stamp_ns`` (see :meth:`SceneAssembler.frame_at`)."""
        return self.scenes.frame_at(stamp_ns, log_range)

"""Rebuild a readable rosbag2 (MCAP) bag from a truncated or footer-less ``.mcap`` file.

A recorder killed with SIGKILL (or a full disk, a power cut) leaves an MCAP file without its
summary section, footer and closing magic, and a bag directory without ``metadata.yaml``: readers
that seek to the summary (``ros2 bag``, rosbags, BagReader) refuse it, although every chunk that
was written completely still holds its schemas, channels and messages. :func:`repair_bag` reads
the file front to back (the ``mcap`` library's stream reader: no summary needed), keeps every
record up to the first incomplete or corrupt one (at most the chunk being written when the
process died is lost) and writes a new bag with rosbags' writer: chunks, message indexes,
summary, footer and ``metadata.yaml`` (message counts, offered QoS profiles from the channels'
metadata, type hashes). Message bytes and log times are copied unchanged.

In place (default): the damaged file is kept beside the new one as ``<name>.mcap.truncated``.
No ROS import.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import struct
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["RepairError", "RepairReport", "find_mcap", "main", "mcap_is_complete", "repair_bag"]

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_ZERO_HASH = "RIHS01_" + "0" * 64


class RepairError(RuntimeError):
    """The bag cannot be repaired; the message names the file and the problem."""


@dataclass
class RepairReport:
    """What :func:`repair_bag` recovered."""

    source: Path
    output: Path
    messages: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    bytes_total: int = 0
    bytes_recovered: int = 0           # offset of the end of the last complete record
    stopped: str = ""                  # why reading stopped before the end ("" = clean end)

    def summary(self) -> str:
        lost = self.bytes_total - self.bytes_recovered
        lines = [f"repaired {self.source} -> {self.output}: {self.messages} messages on "
                 f"{len(self.topics)} topics; {lost} trailing bytes dropped"
                 + (f" ({self.stopped})" if self.stopped else "")]
        lines += [f"  {t}: {n}" for t, n in sorted(self.topics.items())]
        return "\n".join(lines)


def find_mcap(path: str | Path) -> Path:
    """The ``.mcap`` file of a bag directory (exactly one), or ``path`` itself if it is one."""
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_dir():
        raise RepairError(f"{p}: no such bag directory or .mcap file")
    files = sorted(p.glob("*.mcap"))
    if len(files) != 1:
        raise RepairError(f"{p}: expected exactly one .mcap file, found "
                          f"{[f.name for f in files] or 'none'}")
    return files[0]


def mcap_is_complete(path: str | Path) -> bool:
    """True when the file ends with a footer and the closing magic (summary readable)."""
    p = Path(path)
    size = p.stat().st_size
    if size < 2 * len(MAGIC) + 29:
        return False
    with p.open("rb") as f:
        f.seek(size - len(MAGIC) - 29)
        tail = f.read()
    # Footer record: opcode 0x02, length 20 (u64), summary_start, summary_offset_start, crc.
    return tail[-len(MAGIC):] == MAGIC and tail[0] == 0x02 and \
        struct.unpack("<Q", tail[1:9])[0] == 20


def _rihs01(msgtype: str, schema: Any, stores: dict[str, Any]) -> str:
    """Type hash for the repaired metadata: from the project typestore when it knows the type,
    else from the schema text in the file; all zeros ("unknown") if neither works."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg
    from rosbags.typesys import get_typestore as new_store

    from v2x_ahd_ros.msgs import get_typestore, register_types

    ts = get_typestore()
    try:
        if msgtype in ts.fielddefs:
            return ts.hash_rihs01(msgtype)
        store = stores.get("own")
        if store is None:
            store = stores["own"] = new_store(Stores.ROS2_JAZZY)
            register_types(store)
        text = bytes(schema.data).decode()
        types = (get_types_from_idl(text) if schema.encoding == "ros2idl"
                 else get_types_from_msg(text, msgtype))
        store.register({k: v for k, v in types.items() if k not in store.fielddefs})
        return store.hash_rihs01(msgtype)
    except Exception as e:  # noqa: BLE001 - a foreign type must not stop the repair
        log.warning("type hash of %s unknown (%s); metadata gets the all-zero hash", msgtype, e)
        return _ZERO_HASH


def _offered_qos(channel: Any) -> list[Any]:
    from rosbags.rosbag2.metadata import parse_qos

    text = (channel.metadata or {}).get("offered_qos_profiles", "")
    if not text:
        return []
    try:
        return parse_qos(text)
    except Exception as e:  # noqa: BLE001 - keep the messages even if the QoS text is damaged
        log.warning("channel %s: unreadable offered_qos_profiles (%s)", channel.topic, e)
        return []


def repair_bag(path: str | Path, output: str | Path | None = None, *,
               force: bool = False) -> RepairReport:
    """Rebuild a readable bag from ``path`` (bag directory or .mcap file); see module docstring.

    ``output``: a new bag directory (must not exist); None = repair in place. A complete file
    with its metadata.yaml is left alone unless ``force``.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    src = find_mcap(path)
    bag_dir = src.parent if Path(path).is_file() else Path(path)
    in_place = output is None
    dst_dir = bag_dir if in_place else Path(output)
    if not in_place and dst_dir.exists():
        raise RepairError(f"{dst_dir}: already exists")
    size = src.stat().st_size
    report = RepairReport(source=src, output=dst_dir, bytes_total=size)
    if in_place and not force and mcap_is_complete(src) and (bag_dir / "metadata.yaml").is_file():
        report.bytes_recovered = size
        report.stopped = "already complete, nothing to do (use --force to rebuild)"
        return report
    with src.open("rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise RepairError(f"{src}: not an MCAP file (bad magic)")
    tmp_parent = Path(tempfile.mkdtemp(prefix=".repair-", dir=dst_dir.parent))
    tmp_bag = tmp_parent / dst_dir.name
    writer = Writer(tmp_bag, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    conns: dict[int, Any] = {}
    stores: dict[str, Any] = {}
    try:
        with src.open("rb") as f:
            # A length beyond the file is corruption: never allocate for it.
            reader = StreamReader(f, record_size_limit=size)
            records = reader.records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except (McapError, EOFError, struct.error, ValueError, MemoryError) as e:
                    report.stopped = f"{type(e).__name__}: {e}".strip()
                    break
                except Exception as e:  # noqa: BLE001 - zstd errors and the like: stop here
                    report.stopped = f"{type(e).__name__}: {e}".strip()
                    break
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    conn = conns.get(rec.channel_id)
                    if conn is None:
                        ch = channels.get(rec.channel_id)
                        sc = schemas.get(ch.schema_id) if ch is not None else None
                        if ch is None or sc is None:
                            report.stopped = (f"message on unknown channel {rec.channel_id}; "
                                              "stopping")
                            break
                        conn = writer.add_connection(
                            ch.topic, sc.name, msgdef=bytes(sc.data).decode(),
                            rihs01=_rihs01(sc.name, sc, stores),
                            serialization_format=ch.message_encoding or "cdr",
                            offered_qos_profiles=_offered_qos(ch))
                        conns[rec.channel_id] = conn
                    writer.write(conn, int(rec.log_time), rec.data)
                    report.messages += 1
                    report.topics[conn.topic] = report.topics.get(conn.topic, 0) + 1
                # Position after the last complete top-level record (chunks end as one record).
                report.bytes_recovered = max(report.bytes_recovered, _stream_pos(reader))
        writer.close()
    except BaseException:
        shutil.rmtree(tmp_parent, ignore_errors=True)
        raise
    if report.stopped == "" and not mcap_is_complete(src):
        report.stopped = "no footer"
    new_mcap = tmp_bag / f"{dst_dir.name}.mcap"
    if in_place:
        kept = src.with_name(src.name + ".truncated")
        src.rename(kept)
        meta = bag_dir / "metadata.yaml"
        if meta.exists():
            meta.rename(bag_dir / "metadata.yaml.orig")
        shutil.move(str(new_mcap), str(bag_dir / new_mcap.name))
        shutil.move(str(tmp_bag / "metadata.yaml"), str(meta))
        shutil.rmtree(tmp_parent, ignore_errors=True)
    else:
        shutil.move(str(tmp_bag), str(dst_dir))
        shutil.rmtree(tmp_parent, ignore_errors=True)
    return report


def _stream_pos(reader: Any) -> int:
    stream = getattr(reader, "_stream", None)
    return int(getattr(stream, "count", 0)) if stream is not None else 0  # magic included


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-bag-repair", description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", type=Path, help="bag directory (or its .mcap file)")
    ap.add_argument("-o", "--output", type=Path, default=None,
                    help="write the repaired bag here instead of in place")
    ap.add_argument("--force", action="store_true", help="rebuild even a complete bag")
    args = ap.parse_args(argv)
    try:
        report = repair_bag(args.bag, args.output, force=args.force)
    except RepairError as e:
        print(f"v2x-ahd-bag-repair: {e}", file=sys.stderr)
        return 1
    print(report.summary(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

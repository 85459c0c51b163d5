"""MCAP record stream of a rosbag2 directory (or one .mcap file): raw messages, no scenes.

Records are read sequentially with the ``mcap`` library's StreamReader, one chunk at a time, or
through the chunk index for a log-time range (:meth:`McapRecordStream.seek`). Messages are decoded
with the project's rosbags typestore; types missing from it are registered from the schemas
stored in the bag (into a private store, never the shared one).

Corrupt chunks, orphan messages, undecodable types and truncated files are skipped, counted in
:class:`ReadStats` and warned about naming the file; ``strict=True`` raises :class:`BagError`.
The scene assembler (``scenes.py``) groups these messages into frames.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from v2x_ahd_ros.bag.layout import get_typestore

__all__ = ["BagError", "BagMessage", "McapRecordStream", "ReadStats"]

log = logging.getLogger("v2x_ahd_ros.bag.reader")

_WARN_PER_KEY = 3          # warnings per (reason, topic) before going quiet (counts continue)
_MAX_RECORD = 1 << 30      # refuse records larger than 1 GiB (a corrupt length field)
# A corrupt chunk header may claim any uncompressed size and the decompressor allocates it
# up front: refuse claims beyond this ratio to the compressed bytes (zstd/lz4 on sensor data
# stay far below it).
_MAX_CHUNK_RATIO = 1024


class BagError(RuntimeError):
    """A bag cannot be read (or, with strict=True, has bad content); names file and problem."""


@dataclass
class BagMessage:
    """One raw message: serialized CDR plus where it came from."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes
    file: str


@dataclass
class ReadStats:
    """Counters of what was read, skipped or repaired, with the warnings that were emitted."""

    counts: Counter[str] = field(default_factory=Counter)
    warnings: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)   # file-level corruption reports
    _warned: Counter[tuple[str, str]] = field(default_factory=Counter, repr=False)

    def count(self, reason: str, n: int = 1) -> None:
        self.counts[reason] += n

    def problem(self, reason: str, text: str, key: str = "", n: int = 1) -> None:
        """Count ``reason`` and warn (rate-limited per reason and ``key``)."""
        self.counts[reason] += n
        if len(self.warnings) < 1000:
            self.warnings.append(text)
        self._warned[(reason, key)] += 1
        if self._warned[(reason, key)] <= _WARN_PER_KEY:
            log.warning("%s", text)
        elif self._warned[(reason, key)] == _WARN_PER_KEY + 1:
            log.warning("%s (further '%s' warnings for %s are counted silently)", text, reason,
                        key or "this bag")

    @property
    def corrupt(self) -> bool:
        return bool(self.errors)

    def skipped(self) -> dict[str, int]:
        keep = {"messages", "frames", "clouds", "tf", "agents_msgs", "detections", "gt"}
        return {k: v for k, v in self.counts.items() if k not in keep and v}


def _resolve_files(path: Path, stats: ReadStats) -> list[Path]:
    if path.is_file():
        if path.suffix != ".mcap":
            raise BagError(f"{path}: not an .mcap file or rosbag2 directory")
        return [path]
    if not path.is_dir():
        raise BagError(f"{path}: no such bag (file or directory)")
    meta = path / "metadata.yaml"
    if meta.exists():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        except Exception as e:  # noqa: BLE001 - any parse error is reported the same way
            stats.problem("bad_metadata", f"{meta}: unreadable metadata.yaml ({e}); "
                          "reading the .mcap files of the directory")
        else:
            if info.get("storage_identifier", "mcap") != "mcap":
                raise BagError(f"{path}: storage {info.get('storage_identifier')!r} is not mcap")
            if info.get("compression_mode") == "file":
                raise BagError(f"{path}: file-compressed bags (compression_mode: file) are not "
                               "supported; decompress it or write with chunk compression")
            files = [path / p for p in info.get("relative_file_paths", [])]
            missing = [str(f) for f in files if not f.exists()]
            if missing:
                stats.problem("missing_file", f"{path}: files listed in metadata.yaml are missing: "
                              f"{missing}")
            files = [f for f in files if f.exists()]
            if files:
                return files
    else:
        stats.problem("missing_metadata", f"{path}: no metadata.yaml; reading its .mcap files")
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no .mcap files in the bag directory")
    return files


class McapRecordStream:
    """Raw messages of a bag's .mcap files, in file order (see the module docstring)."""

    def __init__(self, path: str | Path, *, strict: bool = False, typestore: Any = None,
                 stats: ReadStats | None = None) -> None:
        self.path = Path(path)
        self.strict = strict
        self.typestore = typestore if typestore is not None else get_typestore()
        self.stats = stats if stats is not None else ReadStats()
        self.files = _resolve_files(self.path, self.stats)
        self._checked_types: set[str] = set()
        self._own_typestore = False

    def problem(self, reason: str, text: str, key: str = "", n: int = 1) -> None:
        """Count and warn about ``reason``; raise :class:`BagError` instead when strict."""
        if self.strict:
            raise BagError(text)
        self.stats.problem(reason, text, key, n)

    # -- raw messages ----------------------------------------------------------------------------
    def _ensure_type(self, msgtype: str, schema: Any, topic: str) -> bool:
        """Make sure the typestore can decode ``msgtype`` (registering the bag's schema)."""
        if msgtype in self._checked_types:
            return True
        if msgtype not in self.typestore.fielddefs:
            if schema is None or not schema.data:
                return False
            from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg
            from rosbags.typesys import get_typestore as _new_store

            text = bytes(schema.data).decode()
            try:
                types = (get_types_from_idl(text) if schema.encoding == "ros2idl"
                         else get_types_from_msg(text, msgtype))
                if not self._own_typestore:
                    # Never register a bag's own types into the shared store: use a private one.
                    from v2x_ahd_ros import msgs

                    store = _new_store(Stores.ROS2_JAZZY)
                    msgs.register_types(store)
                    self.typestore, self._own_typestore = store, True
                self.typestore.register(
                    {k: v for k, v in types.items() if k not in self.typestore.fielddefs})
            except Exception as e:  # noqa: BLE001
                log.debug("cannot register %s from %s: %s", msgtype, topic, e)
                return False
        self._checked_types.add(msgtype)
        return True

    def _iter_file(self, f: Path, topics: set[str] | None,
                   log_range: tuple[int, int] | None = None) -> Iterator[BagMessage]:
        from mcap.records import Channel, Chunk, Footer, Message, Schema
        from mcap.stream_reader import StreamReader, breakup_chunk

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        n = 0
        try:
            fh = f.open("rb")
        except OSError as e:
            self._file_error(f, f"cannot open: {e}", 0)
            return
        with fh:
            # No record can be longer than the file: a corrupt length field must not make the
            # stream reader allocate up to _MAX_RECORD bytes (found by test_fuzz_decoders).
            limit = min(_MAX_RECORD, max(f.stat().st_size, 1))
            reader = StreamReader(fh, emit_chunks=True, record_size_limit=limit)
            records = reader.records
            saw_footer = False
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except Exception as e:  # noqa: BLE001 - truncated/corrupt: report, keep the rest
                    self._file_error(f, f"{type(e).__name__}: {e}" if str(e) else type(e).__name__,
                                     n)
                    break
                inner: Iterable[Any]
                if isinstance(rec, Chunk):
                    if log_range is not None and (rec.message_end_time < log_range[0]
                                                  or rec.message_start_time > log_range[1]):
                        continue  # cheap skip: the chunk header carries its time range
                    try:
                        claim = int(rec.uncompressed_size)
                        if claim > min(_MAX_RECORD, _MAX_CHUNK_RATIO * len(rec.data) + (1 << 20)):
                            raise ValueError(f"claims {claim} uncompressed bytes for "
                                             f"{len(rec.data)} compressed")
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception as e:  # noqa: BLE001 - one bad chunk; later chunks may be fine
                        text = (f"{f}: corrupt chunk (log time {rec.message_start_time}-"
                                f"{rec.message_end_time}) skipped: {type(e).__name__}: {e}")
                        self.stats.errors.append(text)
                        self.problem("corrupt_chunk", text, key=str(f))
                        continue
                else:
                    inner = (rec,)
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        ch = channels.get(r.channel_id)
                        if ch is None:
                            self.problem("orphan_message", f"{f}: message on unknown channel "
                                          f"{r.channel_id} at {r.log_time} skipped", key=str(f))
                            continue
                        if topics is not None and ch.topic not in topics:
                            continue
                        if log_range is not None and not (log_range[0] <= r.log_time
                                                          <= log_range[1]):
                            continue
                        schema = schemas.get(ch.schema_id)
                        msgtype = schema.name if schema is not None else ""
                        if not self._ensure_type(msgtype, schema, ch.topic):
                            self.problem("unknown_type", f"{f}: topic {ch.topic}: message type "
                                          f"{msgtype or '(no schema)'} cannot be decoded; ignored",
                                          key=ch.topic)
                            continue
                        n += 1
                        yield BagMessage(ch.topic, msgtype, r.log_time, r.data, str(f))
                    elif isinstance(r, Footer):
                        saw_footer = True
            if not saw_footer and not any(e.startswith(f"{f}:") for e in self.stats.errors):
                self._file_error(f, "file ends without a footer (truncated)", n)

    def _seek_file(self, f: Path, topics: set[str], log_range: tuple[int, int]
                   ) -> Iterator[BagMessage]:
        """Messages of ``log_range`` through the chunk index (seeks; reads only those chunks).
        Falls back to a sequential scan when the file has no usable summary (truncated)."""
        from mcap.reader import SeekingReader

        try:
            with f.open("rb") as fh:
                reader = SeekingReader(fh, record_size_limit=_MAX_RECORD)
                summary = reader.get_summary()
                if summary is None or not summary.chunk_indexes:
                    raise ValueError("no summary")
                out = []
                for schema, ch, r in reader.iter_messages(
                        topics=list(topics), starting_at=log_range[0], ending_at=log_range[1],
                        log_time_order=False):
                    msgtype = schema.name if schema is not None else ""
                    if self._ensure_type(msgtype, schema, ch.topic):
                        out.append(BagMessage(ch.topic, msgtype, r.log_time, r.data, str(f)))
        except Exception as e:  # noqa: BLE001 - damaged index: the sequential path reports it
            log.debug("%s: indexed read failed (%s); scanning sequentially", f, e)
            yield from self._iter_file(f, topics, log_range)
            return
        yield from out

    def _file_error(self, f: Path, what: str, n_ok: int) -> None:
        text = (f"{f}: corrupt or truncated bag file after {n_ok} readable messages: {what}; "
                "frames before this point were kept")
        if text not in self.stats.errors:
            self.stats.errors.append(text)
        self.problem("corrupt_file", text, key=str(f))

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """All raw messages (optionally only ``topics``) in file order, streaming."""
        tset = set(topics) if topics is not None else None
        for f in self.files:
            yield from self._iter_file(f, tset)

    def decode(self, m: BagMessage) -> Any:
        """Deserialize a raw message with the reader's typestore (raises on bad bytes)."""
        return self.typestore.deserialize_cdr(m.data, m.msgtype)

    def seek(self, topics: set[str], log_range: tuple[int, int]) -> Iterator[BagMessage]:
        """Messages of ``topics`` within ``log_range`` of every file, through the chunk index."""
        for f in self.files:
            yield from self._seek_file(f, topics, log_range)

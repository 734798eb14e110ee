"""MCAP files of bus samples: one channel per Zenoh key, payloads stored exactly as received.

Per sample: the channel's topic is the key, its schema names the message type and schema version
(`d3f.<type>/v<version>`, schema encoding `d3f-schema+json`: a JSON description of the fields), the message
encoding is `d3fm` (the wire format of `shared.codec`), `log_time` is the arrival time at the recorder and
`publish_time` the capture stamp (`stamp_ns` of the header), both ns since the Unix epoch; `sequence` is the
message's `seq` modulo 2³². Payloads that are not d3f messages keep their bytes under the schema `d3f.raw`.

Crash safety: the writer ends a chunk, flushes and fsyncs at least every `flush_period_s`, so a killed
process leaves a file whose complete chunks hold everything up to the last flush. Such an unfinished file
has no summary; `read_file` then reads it front to back and stops at the first incomplete record.
"""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import logging
import os
import struct
import threading
import time
from pathlib import Path
from typing import Iterator, NamedTuple

import msgpack
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from shared.codec import MAGIC
from shared.messages import MESSAGE_TYPES, SCHEMA_VERSION

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "d3fm"
SCHEMA_ENCODING = "d3f-schema+json"
RAW_TYPE = "raw"
PROFILE = "d3f"
_PREFIX = struct.Struct("<4sI")
# The writer never closes a chunk on its own (its size limit is out of reach); this module ends chunks at
# its own size limit and at every flush, so it knows where each chunk starts and what it holds.
_NEVER = 1 << 62
if not hasattr(Writer, "_Writer__finalize_chunk"):  # pragma: no cover - guards an mcap upgrade
    raise ImportError("shared.recording needs mcap 1.6 (Writer without a chunk finaliser found)")


class RecordingError(RuntimeError):
    """Recording cannot go on (disk full, quota reached, write failed); what was flushed stays readable."""


class RecordedSample(NamedTuple):
    key: str
    type: str  # message TYPE, or "raw"
    log_time_ns: int  # arrival at the recorder
    publish_time_ns: int  # capture stamp (stamp_ns), or the arrival time for raw payloads
    sequence: int
    payload: bytes


class Peek(NamedTuple):
    type: str
    schema: int
    rig: str
    seq: int
    stamp_ns: int


def peek(payload: bytes) -> Peek | None:
    """The header of a d3f payload without decoding (or validating) its arrays; None if it is not one."""
    try:
        magic, n = _PREFIX.unpack_from(payload, 0)
        if magic != MAGIC or n > len(payload) - _PREFIX.size:
            return None
        h = msgpack.unpackb(memoryview(payload)[_PREFIX.size:_PREFIX.size + n], raw=False)
        t, schema, rig, seq, stamp = h["type"], h["schema"], h["rig"], h["seq"], h["stamp_ns"]
        if not (isinstance(t, str) and isinstance(seq, int) and isinstance(stamp, int) and isinstance(rig, str)):
            return None
        return Peek(t, int(schema), rig, seq, stamp)
    except Exception:  # anything unreadable is simply not a d3f header
        return None


def retarget(payload: bytes, rig: str) -> bytes:
    """The same message with its header's `rig` replaced; array bytes are kept as they are."""
    magic, n = _PREFIX.unpack_from(payload, 0)
    if magic != MAGIC:
        return payload
    header = msgpack.unpackb(memoryview(payload)[_PREFIX.size:_PREFIX.size + n], raw=False)
    header["rig"] = rig
    packed = msgpack.packb(header, use_bin_type=True)
    return b"".join([_PREFIX.pack(MAGIC, len(packed)), packed, memoryview(payload)[_PREFIX.size + n:]])


def schema_description(type_name: str) -> bytes:
    """JSON naming the type, its schema version, the wire format and its fields (for other tools)."""
    cls = MESSAGE_TYPES.get(type_name)
    if cls is None:
        return json.dumps({"type": type_name, "wire_format": "bytes as received"}).encode()
    fields = {k: str(v) for k, v in cls.scalar_fields().items()}
    arrays = {k: {"dtypes": list(s.dtypes), "shape": [d if d is not None else "*" for d in s.shape],
                  "optional": s.optional} for k, s in cls.array_specs().items()}
    return json.dumps({"type": type_name, "schema_version": SCHEMA_VERSION, "class": cls.__name__,
                       "wire_format": "b'D3FM' | u32le header length | msgpack header | raw little-endian arrays",
                       "doc": (cls.__doc__ or "").strip(), "fields": fields, "arrays": arrays}).encode()


def schema_name(type_name: str, version: int = SCHEMA_VERSION) -> str:
    return f"d3f.{type_name}/v{version}" if type_name != RAW_TYPE else "d3f.raw"


def type_of_schema(name: str) -> str:
    if name == "d3f.raw" or not name.startswith("d3f."):
        return RAW_TYPE
    return name[4:].split("/", 1)[0]


def rotation_paths(path: str | Path) -> Iterator[Path]:
    """FILE.mcap, then FILE.1.mcap, FILE.2.mcap, … (the files of one rotated recording)."""
    p = Path(path)
    yield p
    i = 1
    while True:
        yield p.with_name(f"{p.stem}.{i}{p.suffix}")
        i += 1


def recording_files(path: str | Path) -> list[Path]:
    """The existing files of a recording that may have been rotated, in order."""
    out = []
    for p in rotation_paths(path):
        if not p.is_file():
            break
        out.append(p)
    if not out:
        raise FileNotFoundError(f"{path}: no such recording")
    return out


@dataclasses.dataclass
class ChunkRef:
    """Where a flushed chunk lies and what it holds: file, byte offset of its record, log-time span, keys."""

    path: Path
    offset: int
    start_ns: int
    end_ns: int
    keys: frozenset
    channels: dict  # channel id → (key, type) for this file (shared by its chunks: ids only ever get added)


@dataclasses.dataclass
class WriterConfig:
    """flush_period_s: longest time a sample waits in memory before it is on disk (fsync'd when `fsync`).
    chunk_bytes: a chunk closes when it holds this many payload bytes. max_file_bytes / max_file_s: rotate to
    the next file beyond this size / duration (0: never). max_total_bytes: quota over all files; reaching it
    stops recording with an error (0: none). compression: zstd | lz4 | none."""

    flush_period_s: float = 1.0
    chunk_bytes: int = 8 << 20
    max_file_bytes: int = 0
    max_file_s: float = 0.0
    max_total_bytes: int = 0
    compression: str = "zstd"
    fsync: bool = True

    def validate(self):
        if not self.flush_period_s > 0:
            raise ValueError(f"flush_period_s must be positive, got {self.flush_period_s}")
        if self.chunk_bytes < 1 or min(self.max_file_bytes, self.max_total_bytes, self.max_file_s) < 0:
            raise ValueError("chunk_bytes must be ≥ 1, max_file_bytes / max_file_s / max_total_bytes ≥ 0")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none, got {self.compression!r}")


_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class RecordingWriter:
    """Writes samples to FILE.mcap (rotating to FILE.1.mcap, …), thread-safe.

    It keeps, in memory, where every flushed chunk lies and the samples not yet flushed, so a store can
    answer time-range queries on a file that is still being written. `opener(path)` opens a file for
    binary writing (tests hand in one that fails like a full disk).
    """

    def __init__(self, path: str | Path, cfg: WriterConfig | None = None, opener=None):
        self.cfg = cfg or WriterConfig()
        self.cfg.validate()
        self._paths = rotation_paths(path)
        self._opener = opener or (lambda p: open(p, "wb"))
        self._lock = threading.RLock()
        self.files: list[Path] = []
        self.chunks: list[ChunkRef] = []
        self.pending: list[RecordedSample] = []  # written to the writer, not yet flushed to disk
        self.written = 0
        self.bytes_written = 0  # payload bytes
        self.flushed_bytes = 0  # file bytes on disk, every file
        self.error: str = ""
        self._writer: Writer | None = None
        self._file = None
        self._open_next()

    # -- files ----------------------------------------------------------------------------------------------
    def _open_next(self) -> None:
        path = next(self._paths)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self._opener(path)
        self._writer = Writer(self._file, chunk_size=_NEVER, compression=_COMPRESSION[self.cfg.compression])
        self._writer.start(profile=PROFILE, library="d3fields")
        self.files.append(path)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._channel_info: dict[int, tuple[str, str]] = {}
        self._view_channels: dict[str, int] = {}
        self._file_start_ns: int | None = None
        self._file_base = self.flushed_bytes
        self._sync()

    def _finish_file(self) -> None:
        self._end_chunk()
        self._writer.finish()  # writes the summary (and closes nothing: the file is ours)
        self._sync()
        self._file.close()

    def _sync(self) -> None:
        self._file.flush()
        if self.cfg.fsync:
            os.fsync(self._file.fileno())
        self.flushed_bytes = self._file_base + self._file.tell()

    def _channel(self, key: str, type_name: str, version: int) -> int:
        ch = self._channels.get(key)
        if ch is None:
            sname = schema_name(type_name, version)
            sid = self._schemas.get(sname)
            if sid is None:
                sid = self._schemas[sname] = self._writer.register_schema(sname, SCHEMA_ENCODING,
                                                                          schema_description(type_name))
            ch = self._channels[key] = self._writer.register_channel(key, MESSAGE_ENCODING, sid,
                                                                     {"d3f_type": type_name})
            self._channel_info[ch] = (key, type_name)
        return ch

    def _end_chunk(self) -> None:
        """Close the open chunk (if it holds samples) and put it on disk; the samples become `chunks`."""
        if not self.pending:
            return
        offset = self._file.tell()
        self._writer._Writer__finalize_chunk()  # noqa: SLF001 - mcap has no public "end the chunk now"
        self._sync()
        self.chunks.append(ChunkRef(self.files[-1], offset, min(s.log_time_ns for s in self.pending),
                                    max(s.log_time_ns for s in self.pending),
                                    frozenset(s.key for s in self.pending), self._channel_info))
        self.pending = []
        self._pending_bytes = 0

    # -- writing --------------------------------------------------------------------------------------------
    _pending_bytes = 0
    _last_flush = 0.0

    def write(self, key: str, payload: bytes, log_time_ns: int | None = None) -> RecordedSample:
        """Append one sample; raises RecordingError once recording has stopped (quota, disk, I/O)."""
        log_time_ns = time.time_ns() if log_time_ns is None else int(log_time_ns)
        head = peek(payload)
        type_name = head.type if head is not None else RAW_TYPE
        stamp = head.stamp_ns if head is not None else log_time_ns
        seq = (head.seq if head is not None else 0) & 0xFFFFFFFF
        sample = RecordedSample(key, type_name, log_time_ns, stamp, seq, bytes(payload))
        with self._lock:
            if self.error:
                raise RecordingError(self.error)
            try:
                if self.cfg.max_total_bytes and (self.flushed_bytes + self._pending_bytes + len(payload)
                                                 > self.cfg.max_total_bytes):
                    self._stop(f"quota of {self.cfg.max_total_bytes} bytes reached after {self.written} samples; "
                               f"recording stopped")
                self._maybe_rotate(log_time_ns, len(payload))
                ch = self._channel(key, type_name, head.schema if head is not None else SCHEMA_VERSION)
                self._writer.add_message(ch, log_time_ns, sample.payload, stamp, seq)
                if self._file_start_ns is None:
                    self._file_start_ns = log_time_ns
                self.pending.append(sample)
                self._pending_bytes += len(payload)
                self.written += 1
                self.bytes_written += len(payload)
                if self._pending_bytes >= self.cfg.chunk_bytes:
                    self._end_chunk()
            except OSError as exc:
                self._fail(exc)
        return sample

    def write_view(self, topic: str, schema: tuple[str, str, bytes], data: bytes, log_time_ns: int) -> None:
        """Append one message of another tool's schema (`schema` = (name, encoding, data), e.g. Foxglove's
        protobuf ones) on `topic`, with `log_time` = `publish_time` = `log_time_ns`. Such channels carry the
        schema's own message encoding; the project's readers, replay and queries pass over them."""
        name, encoding, schema_data = schema
        with self._lock:
            if self.error:
                raise RecordingError(self.error)
            try:
                ch = self._view_channels.get(topic)
                if ch is None:
                    sid = self._schemas.get(name)
                    if sid is None:
                        sid = self._schemas[name] = self._writer.register_schema(name, encoding, schema_data)
                    ch = self._view_channels[topic] = self._writer.register_channel(topic, encoding, sid)
                self._writer.add_message(ch, int(log_time_ns), data, int(log_time_ns), 0)
                self._pending_bytes += len(data)
                self.bytes_written += len(data)
            except OSError as exc:
                self._fail(exc)

    def _maybe_rotate(self, log_time_ns: int, nbytes: int) -> None:
        cfg = self.cfg
        size = self.flushed_bytes - self._file_base + self._pending_bytes
        too_big = (cfg.max_file_bytes and size + nbytes > cfg.max_file_bytes and self._file_start_ns is not None)
        too_long = (cfg.max_file_s and self._file_start_ns is not None
                    and log_time_ns - self._file_start_ns >= cfg.max_file_s * 1e9)
        if too_big or too_long:
            self._finish_file()
            self._file_base = self.flushed_bytes
            self._open_next()

    def _stop(self, reason: str) -> None:
        """End recording cleanly: what is pending is flushed, the file gets its summary."""
        self.error = reason
        try:
            self._finish_file()
        except OSError as exc:
            self.error = f"{reason}; closing failed too: {exc}"
        raise RecordingError(self.error)

    def _fail(self, exc: OSError) -> None:
        """A write failed (ENOSPC and the like): stop at once and touch the file no more, so that nothing
        already flushed can be damaged; samples since the last flush are lost."""
        what = "disk full" if exc.errno == errno.ENOSPC else f"write failed ({exc})"
        self.error = f"{what} after {self.written} samples; recording stopped, {self.files[-1]} holds " \
                     f"everything up to the last flush"
        self.pending = []
        try:
            self._file.close()
        except OSError:
            pass
        raise RecordingError(self.error) from exc

    def flush(self) -> None:
        """End the open chunk and put it on disk (called every flush period by the recorder)."""
        with self._lock:
            if self.error:
                return
            try:
                self._end_chunk()
            except OSError as exc:
                self._fail(exc)
            self._last_flush = time.monotonic()

    def due(self) -> bool:
        return time.monotonic() - self._last_flush >= self.cfg.flush_period_s

    def close(self) -> None:
        with self._lock:
            if self.error:
                return
            try:
                self._finish_file()
            except OSError as exc:
                self._fail(exc)
            self.error = "closed"

    def snapshot(self) -> tuple[list[ChunkRef], list[RecordedSample]]:
        """The flushed chunks and the pending samples at this instant (for queries)."""
        with self._lock:
            return list(self.chunks), list(self.pending)


# -- reading -------------------------------------------------------------------------------------------------
def read_chunk(ref: ChunkRef) -> list[RecordedSample]:
    """The samples of one flushed chunk, read straight from its offset (no summary needed)."""
    with open(ref.path, "rb") as f:
        f.seek(ref.offset + 1 + 8)  # opcode byte and record length
        chunk = Chunk.read(ReadDataStream(f))
    out = []
    for rec in breakup_chunk(chunk):
        if isinstance(rec, Message) and rec.channel_id in ref.channels:  # not another tool's view channel
            key, type_name = ref.channels[rec.channel_id]
            out.append(RecordedSample(key, type_name, rec.log_time, rec.publish_time, rec.sequence, rec.data))
    return out


@dataclasses.dataclass
class FileInfo:
    path: Path
    complete: bool  # has a summary (closed cleanly)
    messages: int = 0
    error: str = ""  # why reading stopped early, for unfinished files


def is_project_channel(channel: Channel) -> bool:
    """A channel of bus samples (not one of the views written beside them by `RecordingWriter.write_view`)."""
    return channel.message_encoding == MESSAGE_ENCODING


def _sample(schema: Schema | None, channel: Channel, msg: Message) -> RecordedSample:
    type_name = channel.metadata.get("d3f_type") or (type_of_schema(schema.name) if schema else RAW_TYPE)
    return RecordedSample(channel.topic, type_name, msg.log_time, msg.publish_time, msg.sequence, msg.data)


def is_complete(path: str | Path) -> bool:
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, EOFError, struct.error, ValueError, OSError):
        return False


def read_file(path: str | Path, start_ns: int | None = None, end_ns: int | None = None,
              info: FileInfo | None = None) -> Iterator[RecordedSample]:
    """Samples with start_ns ≤ log_time ≤ end_ns (either None: unbounded) in log-time order for a complete
    file (through its index), in file order for an unfinished one (read front to back up to the first
    incomplete record). `info`, when given, is filled in as reading goes."""
    path = Path(path)
    info = info if info is not None else FileInfo(path, False)
    info.path = path
    end_before = None if end_ns is None else end_ns + 1
    if is_complete(path):
        info.complete = True
        with open(path, "rb") as f:
            for schema, channel, msg in make_reader(f).iter_messages(start_time=start_ns, end_time=end_before):
                if not is_project_channel(channel):
                    continue
                info.messages += 1
                yield _sample(schema, channel, msg)
        return
    info.complete = False
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, skip_magic=False).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, struct.error, ValueError, io.UnsupportedOperation) as exc:
                info.error = f"stopped at an incomplete record ({type(exc).__name__}: {exc})"
                return
            except Exception as exc:  # a chunk cut short fails in the decompressor: its own exception types
                info.error = f"stopped at an incomplete record ({type(exc).__name__}: {exc})"
                return
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                if (start_ns is not None and rec.log_time < start_ns) or (end_ns is not None and rec.log_time > end_ns):
                    continue
                ch = channels[rec.channel_id]
                if not is_project_channel(ch):
                    continue
                info.messages += 1
                yield _sample(schemas.get(ch.schema_id), ch, rec)


def read_recording(path: str | Path, start_ns: int | None = None, end_ns: int | None = None,
                   infos: list | None = None) -> Iterator[RecordedSample]:
    """Every sample of a (possibly rotated) recording, file after file."""
    for p in recording_files(path):
        info = FileInfo(p, False)
        if infos is not None:
            infos.append(info)
        yield from read_file(p, start_ns, end_ns, info)


def repair(path: str | Path, out: str | Path) -> FileInfo:
    """Copy what an unfinished file holds into a complete one (with summary and index) at `out`."""
    from shared.files import atomic_write

    info = FileInfo(Path(path), False)
    with atomic_write(out) as tmp:
        w = RecordingWriter(tmp, WriterConfig(fsync=False))
        for s in read_file(path, info=info):
            w.write(s.key, s.payload, s.log_time_ns)
        w.close()
    return info

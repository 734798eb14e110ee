"""Replay of recordings onto the bus, and their summary (`d3f inspect`).

Replay republishes the recorded payloads byte for byte, in arrival order, with the recorded spacing of
arrival times divided by `speed` (0: as fast as the bus takes them), or one frame set per step. Keys can be
filtered by key expressions and moved to another rig: `d3f/<rig>/…` becomes `d3f/<new>/…` and the header's
`rig` is rewritten (arrays untouched). Publishers block rather than drop, so every sample arrives.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator

import zenoh

from shared import keys
from shared.recording.mcapio import (FileInfo, RecordedSample, is_project_channel, read_recording, recording_files,
                                     retarget)
from shared.recording.recorder import KeyMatcher
from shared.recording.timerange import format_instant

log = logging.getLogger(__name__)

# Messages that open a new frame set in step mode: camera frames with a capture stamp not seen before.
FRAME_TYPES = ("rgbd_frame",)


def remap_key(key: str, rig: str) -> str:
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != keys.ROOT:
        raise ValueError(f"key {key!r} is not under {keys.ROOT}/<rig>/: it cannot move to rig {rig!r}")
    keys.key(rig, "x", "x", "x")  # validates the rig as a key chunk
    return "/".join([parts[0], rig, *parts[2:]])


@dataclasses.dataclass
class ReplayStats:
    published: int = 0
    bytes: int = 0
    steps: int = 0
    skipped: int = 0  # filtered out by --keys
    wall_s: float = 0.0
    recorded_s: float = 0.0


def count(path: str | Path, key_exprs: list[str] | None = None) -> int | None:
    """How many samples match, from the files' summaries; None when a file is unfinished (no summary)."""
    from mcap.reader import make_reader

    matchers = [KeyMatcher(k) for k in key_exprs or []]
    total = 0
    for p in recording_files(path):
        try:
            with open(p, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception:  # unfinished: no summary to count from
            return None
        if summary is None or summary.statistics is None:
            return None
        for ch_id, n in summary.statistics.channel_message_counts.items():
            if not is_project_channel(summary.channels[ch_id]):
                continue
            topic = summary.channels[ch_id].topic
            if not matchers or any(m(topic) for m in matchers):
                total += n
    return total


def recorded_keys(path: str | Path) -> set[str]:
    """Every key of a recording: from the summaries of closed files, by reading through unfinished ones."""
    from mcap.reader import make_reader

    from shared.recording.mcapio import is_complete, is_project_channel, read_file

    out: set[str] = set()
    for p in recording_files(path):
        if is_complete(p):
            with open(p, "rb") as f:
                out |= {c.topic for c in make_reader(f).get_summary().channels.values() if is_project_channel(c)}
        else:
            out |= {s.key for s in read_file(p)}
    return out


def select(path: str | Path, key_exprs: list[str] | None = None,
           infos: list[FileInfo] | None = None) -> Iterator[RecordedSample]:
    """The samples of a recording that match `key_exprs` (all when None), in arrival order, read lazily."""
    matchers = [KeyMatcher(k) for k in key_exprs or []]
    for s in read_recording(path, infos=infos):
        if not matchers or any(m(s.key) for m in matchers):
            yield s


def replay(samples: Iterable[RecordedSample], publish: Callable[[str, bytes], None], speed: float = 1.0,
           step: Callable[[int, RecordedSample], bool] | None = None, rig: str | None = None,
           stop: threading.Event | None = None, progress: bool = False, total: int | None = None) -> ReplayStats:
    """Publish `samples` through `publish(key, payload)`.

    speed: recorded time / replay time (2: twice as fast; 0: no waiting). step: called before each new
    frame set (a camera frame with a new capture stamp) with the step number and that frame; returning
    False ends the replay. No timing is applied in step mode. rig: remap every key and header to this rig.
    """
    if speed < 0:
        raise ValueError(f"speed must be ≥ 0 (0: as fast as possible), got {speed}")
    from tqdm import tqdm

    stats = ReplayStats()
    bar = tqdm(total=total, unit="msg", disable=not progress, dynamic_ncols=True)
    t_first = None
    wall0 = time.monotonic()
    stamp_seen: set = set()
    try:
        for s in samples:
            if t_first is None:
                t_first = s.log_time_ns
            stats.recorded_s = (s.log_time_ns - t_first) * 1e-9
            if stop is not None and stop.is_set():
                break
            if step is not None:
                if s.type in FRAME_TYPES and s.publish_time_ns not in stamp_seen:
                    stamp_seen.add(s.publish_time_ns)
                    stats.steps += 1
                    if not step(stats.steps, s):
                        break
            elif speed > 0:
                wait = wall0 + (s.log_time_ns - t_first) * 1e-9 / speed - time.monotonic()
                if wait > 0:
                    if stop is not None:
                        if stop.wait(wait):
                            break
                    else:
                        time.sleep(wait)
            key, payload = s.key, s.payload
            if rig is not None:
                key, payload = remap_key(key, rig), retarget(payload, rig)
            publish(key, payload)
            stats.published += 1
            stats.bytes += len(payload)
            bar.update(1)
    finally:
        bar.close()
    stats.wall_s = time.monotonic() - wall0
    return stats


class SessionPublisher:
    """`publish(key, payload)` on a Zenoh session through declared, blocking publishers."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._pubs: dict[str, zenoh.Publisher] = {}

    def __call__(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload)

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()


def inspect(path: str | Path) -> dict:
    """Keys, types, counts, rates and time span of a recording (every file of a rotated one)."""
    infos: list[FileInfo] = []
    per: dict[str, dict] = {}
    first = last = None
    total = nbytes = 0
    for s in read_recording(path, infos=infos):
        e = per.get(s.key)
        if e is None:
            e = per[s.key] = {"type": s.type, "count": 0, "bytes": 0, "first_ns": s.log_time_ns,
                              "last_ns": s.log_time_ns}
        e["count"] += 1
        e["bytes"] += len(s.payload)
        e["first_ns"] = min(e["first_ns"], s.log_time_ns)
        e["last_ns"] = max(e["last_ns"], s.log_time_ns)
        first = s.log_time_ns if first is None else min(first, s.log_time_ns)
        last = s.log_time_ns if last is None else max(last, s.log_time_ns)
        total += 1
        nbytes += len(s.payload)
    for e in per.values():
        span = (e["last_ns"] - e["first_ns"]) * 1e-9
        e["rate_hz"] = (e["count"] - 1) / span if span > 0 else None
    return {"files": [{"path": str(i.path), "complete": i.complete, "messages": i.messages,
                       **({"stopped": i.error} if i.error else {})} for i in infos],
            "messages": total, "payload_bytes": nbytes,
            "start": format_instant(first) if first is not None else None,
            "end": format_instant(last) if last is not None else None,
            "duration_s": (last - first) * 1e-9 if first is not None else 0.0,
            "keys": dict(sorted(per.items()))}


def format_inspect(report: dict) -> str:
    lines = []
    for f in report["files"]:
        state = "complete" if f["complete"] else f"unfinished, recovered ({f.get('stopped', 'read to the end')})"
        lines.append(f"{f['path']}: {f['messages']} messages, {state}")
    lines.append(f"{report['messages']} messages, {report['payload_bytes'] / 1e6:.1f} MB, "
                 f"{report['duration_s']:.2f} s from {report['start']} to {report['end']}")
    width = max((len(k) for k in report["keys"]), default=3)
    lines.append(f"{'key':<{width}}  {'type':<15} {'count':>7} {'rate Hz':>8} {'MB':>8}")
    for k, e in report["keys"].items():
        rate = f"{e['rate_hz']:.2f}" if e["rate_hz"] is not None else "-"
        lines.append(f"{k:<{width}}  {e['type']:<15} {e['count']:>7} {rate:>8} {e['bytes'] / 1e6:>8.2f}")
    return "\n".join(lines)

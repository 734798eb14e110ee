"""Groups per-camera messages of the same capture into complete frame sets (pure, thread-safe).

A frame set is identified by capture time: messages whose `stamp_ns` lie within `tolerance_ns` of a set's
first message belong to it. Per-process counters (`seq`) do not identify captures across cameras or across
restarts: a camera that restarts from seq 1 must not look older than what came before.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from shared.messages import InstanceMasks, RgbdFrame


@dataclass
class _Pending:
    stamp_ns: int  # the first message's capture time: the set's identity
    parts: dict = field(default_factory=dict)  # (camera, part) → message


@dataclass(frozen=True)
class Incomplete:
    """A frame set given up on: its capture time (ns) and the (camera, part) slots that never came."""

    stamp_ns: int
    missing: tuple

    def describe(self) -> str:
        cams = sorted({f"{c}/{p}" for c, p in self.missing})
        return f"frame set captured at {self.stamp_ns} ns incomplete: missing {', '.join(cams)}"


class FrameSetAssembler:
    """Collects messages by capture time and camera; a set is complete when every expected camera has every
    expected part ("rgbd", "masks"), all stamped within `tolerance_ns` of the set's first message.

    A complete set supersedes every older pending one: those are given up and listed by `pop_incomplete()`
    (so a silent camera is reported, not waited for). At most `max_pending` incomplete sets are kept (the
    oldest go first), so a camera that stops sending cannot grow memory. Messages older than the newest
    complete set (or of that very capture) are late and ignored (`late` counts them)."""

    def __init__(self, cameras: list[str], parts: tuple[str, ...] = ("rgbd", "masks"), max_pending: int = 4,
                 tolerance_ns: int = 50_000_000):
        if not cameras:
            raise ValueError("at least one camera id is required")
        if tolerance_ns < 0:
            raise ValueError(f"tolerance_ns must be ≥ 0, got {tolerance_ns}")
        self.cameras = list(cameras)
        self.parts = tuple(parts)
        self.max_pending = max_pending
        self.tolerance_ns = int(tolerance_ns)
        self._pending: list[_Pending] = []  # oldest first
        self._latest_complete: tuple[int, dict | None] | None = None
        self._latest_complete_ns = 0  # time.time_ns() when the newest complete set became complete
        self._incomplete: list[Incomplete] = []
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self.dropped = 0  # incomplete sets given up
        self.late = 0  # messages older than the newest complete set

    def _give_up(self, p: _Pending) -> None:
        want = {(c, part) for c in self.cameras for part in self.parts}
        self._incomplete.append(Incomplete(p.stamp_ns, tuple(sorted(want - set(p.parts)))))
        del self._incomplete[:-32]  # bounded: the consumer may not drain it
        self.dropped += 1

    def add(self, stamp_ns: int, camera_id: str, part: str, msg) -> bool:
        """Store one message captured at `stamp_ns`; returns True when it completes its set. Unknown
        cameras/parts are ignored."""
        if camera_id not in self.cameras or part not in self.parts:
            return False
        stamp_ns = int(stamp_ns)
        with self._lock:
            if self._latest_complete is not None and stamp_ns <= self._latest_complete[0] + self.tolerance_ns:
                self.late += 1
                return False
            near = [p for p in self._pending if abs(p.stamp_ns - stamp_ns) <= self.tolerance_ns]
            if near:
                entry = min(near, key=lambda p: abs(p.stamp_ns - stamp_ns))
            else:
                entry = _Pending(stamp_ns)
                self._pending.append(entry)
                self._pending.sort(key=lambda p: p.stamp_ns)
            entry.parts[(camera_id, part)] = msg  # a repeat within the tolerance: the newer one wins
            while len(self._pending) > self.max_pending:
                self._give_up(self._pending.pop(0))
            if len(entry.parts) < len(self.cameras) * len(self.parts):
                return False
            self._pending.remove(entry)
            for old in [p for p in self._pending if p.stamp_ns < entry.stamp_ns]:
                self._pending.remove(old)
                self._give_up(old)
            self._latest_complete = (entry.stamp_ns, entry.parts)
            self._latest_complete_ns = time.time_ns()
            self._ready.notify_all()
            return True

    def take(self, timeout_s: float | None = None):
        """The newest complete set as (capture stamp_ns, {(camera, part): msg}) once, or None on timeout."""
        item = self.take_timed(timeout_s)
        return None if item is None else item[:2]

    def take_timed(self, timeout_s: float | None = None):
        """Like `take`, with a third element: when (time.time_ns()) the set's last message was filed, i.e.
        after it was received and decoded; or None on timeout."""
        with self._ready:
            if self._latest_complete is None or self._latest_complete[1] is None:
                self._ready.wait(timeout_s)
            if self._latest_complete is None or self._latest_complete[1] is None:
                return None
            stamp, entry = self._latest_complete
            self._latest_complete = (stamp, None)
            return stamp, entry, self._latest_complete_ns

    def pop_incomplete(self) -> list[Incomplete]:
        """The sets given up since the last call, oldest first."""
        with self._lock:
            out, self._incomplete = self._incomplete, []
            return out


def camera_messages(rig: str, seq: int, stamp_ns: int, camera_id: str, color, depth_m, intrinsics, world_to_camera,
                    seg=None, labels: dict | None = None) -> tuple[RgbdFrame, InstanceMasks | None]:
    """What a camera publishes for one capture: its RgbdFrame (colour (H, W, 3) uint8, depth (H, W) metres,
    intrinsics (3, 3), world→camera (4, 4)) and, for a simulated camera with ground truth, `seg` (H, W) as
    InstanceMasks labelled sim-oracle (labels: instance id → name), else None."""
    frame = RgbdFrame(rig=rig, seq=seq, stamp_ns=stamp_ns, camera_id=camera_id, color=color,
                      depth=np.asarray(depth_m, dtype=np.float32), intrinsics=intrinsics,
                      world_to_camera=world_to_camera)
    if seg is None:
        return frame, None
    ids = np.unique(seg[seg > 0]).astype(np.int32)
    masks = InstanceMasks(rig=rig, seq=seq, stamp_ns=stamp_ns, camera_id=camera_id, frame_seq=seq,
                          backend="sim-oracle", labels=[(labels or {}).get(int(i), f"instance_{i}") for i in ids],
                          label_map=np.asarray(seg, dtype=np.int32), scores=np.ones(len(ids), np.float32),
                          instance_ids=ids)
    return frame, masks

"""The simulated Gen3 behind the fake kortex_api: a strict firmware model for tests.

What it models, as the real arm behaves (per Kinova's documentation and examples), as strictly as the arm:
- Limits: the Gen3's (shared/robot/description.py, the one source): joints 2/4/6 within ±2.24/±2.57/±2.09
  rad, joint speeds within 80°/s (joints 1-4) and 70°/s (5-7), and in a pre-computed trajectory within 50°/s
  and the hard accelerations 4.94 rad/s² (1-4) and 9.5 rad/s² (5-7). `web_app_limits_deg` tightens the
  position limits as joint limits set in Kinova's Web App would. Floats are float32, as on the wire.
- Joint speeds (deg/s) from SendJointSpeedsCommand are integrated until Stop, another command or an e-stop;
  their `duration` is ignored. Positions are reported in degrees modulo 360 (0…360), velocities in deg/s.
- PlayPreComputedJointTrajectory: the upload takes its time on the link (`link_bytes_per_s`), then it is
  validated (`validate_s` + `validate_s_per_point`): position continuity mode, sample k at k ms (as float32
  holds it), at most 30 000 samples, 7 angles, speeds and accelerations a sample, the angles' own speed, the
  message's speeds and accelerations and the positions within the limits above, and some motion (a
  trajectory that stays where the arm is is refused with JOINT_NO_MOTION); then PREPROCESS_START/END,
  ACTION_START, played, and ACTION_END. The first sample must match the arm's position (modulo 360) or it
  aborts with CONTROL_WRONG_STARTING_POINT. Once ACTION_START came, Stop aborts it (CONTROL_MANUAL_STOP);
  before, while it is validated, neither Stop nor a speed command cancels it: it starts all the same (only
  an e-stop or a fault does). Notifications come from their own thread.
- ApplyEmergencyStop halts and leaves the arm in fault (ARMSTATE_IN_FAULT, EMERGENCY_STOP_ACTIVATED) until
  ClearFaults; a pressed hardware e-stop (`press_hardware_estop`) keeps it in fault even then. After
  ClearFaults the fault bits are gone at once, but the arm takes `ready_after_clear_s` to be ready again: its
  state is ARMSTATE_INITIALIZATION meanwhile and motion commands are refused (ROBOT_NOT_READY).
- Motion commands are refused outside single-level servoing (WRONG_SERVOING_MODE) and in fault; Stop with
  nothing moving is refused (ROBOT_NOT_MOVING). Every call needs an open session on its router; sessions check
  the credentials and keep themselves alive from a thread of their own (`keepalive_s`), which writes on the
  transport too. The TCP port is 10000, the UDP port 10001. Errors are KServerException built from the
  answer's frame; a call without an answer in its timeout raises concurrent.futures.TimeoutError.
- The TCP stream: a frame is written in one `send`; a second `send` on the same transport while a frame is
  on the wire interleaves the two (recorded in `interleaved`, and both frames are lost: KClientException).
- Test hooks: `delay(method, s)` (longer than the call's timeout → TimeoutError, the request lost),
  `fail(method, exc, times)`, `link_down("udp"|"tcp")`, `freeze_feedback()` (the same frame again),
  `inject_fault(...)`, and `calls`: every call with its time (when its frame arrived), channel and timeout.
- Its own clock (`clock`, a `FakeClock`): the firmware's motions, the calls' times and the calls' delays run
  on it. Hand the same clock to the backend under test (`KortexArm(clock=...)`) and read it in the tests:
  durations are then measured as the firmware and the backend saw them, not on the wall.
"""

from __future__ import annotations

import concurrent.futures
import heapq
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from shared.robot import description as gen3

_REGISTRY: dict[str, "FakeGen3"] = {}
VLIM_DEG_S = np.degrees(gen3.VELOCITY_LIMITS_RAD_S)  # the Gen3's joint speed limits
PRECOMPUTED_VLIM_DEG_S = np.degrees(np.full(7, gen3.PRECOMPUTED_SPEED_LIMIT_RAD_S))
PRECOMPUTED_ALIM_DEG_S2 = np.degrees(gen3.ACCELERATION_LIMITS_RAD_S2)
LIMITED = np.array([lim is not None for lim in gen3.POSITION_LIMITS_RAD])
LIMIT_DEG = np.degrees([lim or 0.0 for lim in gen3.POSITION_LIMITS_RAD])
MAX_POINTS = 30000  # a pre-computed trajectory: at most 30 s of 1 ms samples
NO_MOTION_DEG = 1e-3  # a trajectory moving no joint further than this from its first sample does not move
ELEMENT_BYTES = 3 * 7 * 5 + 9  # one encoded pre-computed sample, about (for the upload's time on the link)
FRAME_BYTES = 64  # any other frame


def server_error(sub: str, text: str = "", code: str = "ERROR_DEVICE"):
    """The KServerException the arm's answer raises: built from a frame whose payload is the error."""
    from kortex_api.autogen.messages import Errors_pb2, Frame_pb2
    from kortex_api.Exceptions.KServerException import KServerException

    err = Frame_pb2.Error(error_code=getattr(Errors_pb2, code), error_sub_code=getattr(Errors_pb2, sub),
                          error_sub_string=text)
    frame = Frame_pb2.Frame(payload=err.SerializeToString())
    return KServerException(frame)


def call_timeout():
    """What the real API raises when no answer came within a call's timeout: the future's TimeoutError,
    without a message."""
    return concurrent.futures.TimeoutError()


class WireFrame:
    """What RouterClient writes on a transport: a method's request, and about how many bytes it takes."""

    def __init__(self, method: str, payload):
        self.method = method
        n = len(payload.trajectory_elements) if method == "PlayPreComputedJointTrajectory" else 0
        self.size = FRAME_BYTES + n * ELEMENT_BYTES
        self.lost = False


class FakeClock:
    """Monotonic seconds as the test process lives them, blind to the stalls a loaded machine imposes on it.
    Between two readings it counts the wall time, but never more than the CPU time the process used in
    between plus one tick: a process that is not scheduled (or runs at a fraction of a core) does not see
    its deadlines expire in the time it was kept waiting, while time it spends asleep counts in full (a
    ticker thread reads the clock every `tick_s`; a stalled control thread's sleep is a real stall). Calling
    it reads it; `sleep(s)` returns once s of it passed; `advance(s)` moves it on at once."""

    def __init__(self, tick_s: float = 0.002):
        self.tick_s = float(tick_s)
        self._lock = threading.Lock()
        self._wall, self._cpu = time.monotonic(), time.process_time()
        self._now = self._wall  # starts at the wall's monotonic time, then goes its own way
        self._stopped = threading.Event()
        threading.Thread(target=self._tick, name="fake-clock", daemon=True).start()

    def __call__(self) -> float:
        with self._lock:
            wall, cpu = time.monotonic(), time.process_time()
            self._now += max(0.0, min(wall - self._wall, self.tick_s + (cpu - self._cpu)))
            self._wall, self._cpu = wall, cpu
            return self._now

    def _tick(self) -> None:
        while not self._stopped.wait(self.tick_s):
            self()

    def sleep(self, seconds: float) -> None:
        end = self() + seconds
        while (left := end - self()) > 0:
            time.sleep(min(left, self.tick_s))

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._now += float(seconds)

    def stop(self) -> None:
        self._stopped.set()


def lookup(ip: str) -> "FakeGen3":
    try:
        return _REGISTRY[ip]
    except KeyError:
        raise ConnectionRefusedError(f"no arm answers at {ip}") from None


def wrap180(deg):
    return (np.asarray(deg, dtype=float) + 180.0) % 360.0 - 180.0


@dataclass
class Call:
    t: float
    channel: str
    method: str
    timeout_ms: int
    detail: object = None


@dataclass
class Interleaved:
    t: float
    channel: str
    on_wire: str  # the method whose frame was being written
    method: str  # the one written over it


@dataclass
class _Trajectory:
    start_t: float
    times: np.ndarray
    angles: np.ndarray  # (N, 7) deg, as sent
    q0: np.ndarray  # the arm's continuous angles (deg) when it started
    identifier: int
    checked_start: bool = False

    def started(self, now: float) -> bool:
        return now >= self.start_t


@dataclass(order=True)
class _Event:
    at: float
    seq: int
    event: int = field(compare=False)
    action_type: int = field(compare=False)
    identifier: int = field(compare=False)
    abort_details: int = field(compare=False, default=0)


class FakeGen3:
    def __init__(self, ip: str = "192.0.2.10", username: str = "operator", password: str = "not-the-default",
                 actuators: int = 7, q_deg=None, gripper: bool = True, firmware=(2, 5, 2),
                 servoing: str = "LOW_LEVEL_SERVOING", clock: FakeClock | None = None,
                 link_bytes_per_s: float = 125e6, validate_s: float = 0.005, validate_s_per_point: float = 1e-6,
                 ready_after_clear_s: float = 0.03, keepalive_s: float = 0.02, web_app_limits_deg=None):
        from kortex_api.autogen.messages import Base_pb2

        self._own_clock = clock is None
        self.clock = clock or FakeClock()
        self.ip, self._username, self._password = ip, username, password
        self.actuators, self.gripper, self.firmware = actuators, gripper, firmware
        self.servoing_mode = getattr(Base_pb2, servoing)
        self.link_bytes_per_s = float(link_bytes_per_s)
        self.validate_s, self.validate_s_per_point = float(validate_s), float(validate_s_per_point)
        self.ready_after_clear_s = float(ready_after_clear_s)
        self.keepalive_s = float(keepalive_s)
        # Joint limits set in the Web App (deg, per joint, None: the arm's own), tighter than the arm's.
        self.web_app_limits_deg = list(web_app_limits_deg) if web_app_limits_deg is not None else [None] * 7
        self.ready_at = 0.0  # after ClearFaults: not ready before this time
        self.no_motion_deg = NO_MOTION_DEG
        self.interleaved: list[Interleaved] = []
        self.keepalives = 0
        self._on_wire: dict = {}  # transport → the frame being written on it
        self._wire_lock = threading.Lock()
        self.q = np.array(q_deg if q_deg is not None else [0.0, 20.0, 180.0, -120.0, 0.0, -60.0, 90.0], float)
        self.v = np.zeros(7)  # commanded joint speeds, deg/s
        self.traj: _Trajectory | None = None
        self.t_last = self.clock()
        self.gripper_closed = 0.0  # 0 open … 1 closed
        self.estop_applied = False
        self.hw_estop = False
        self.injected_base_faults = 0
        self.actuator_faults: dict[int, int] = {}
        self.frame_id = 0
        self._frozen = None
        self.delays: dict[str, float] = {}
        self.failures: dict[str, list] = {}
        self.down: set[str] = set()
        self.calls: list[Call] = []
        self.history: list[tuple[float, np.ndarray]] = []  # (t, continuous q deg) at every feedback frame
        self.transports: set = set()
        self.disconnects = 0
        self.sessions_created = {"tcp": 0, "udp": 0}
        self._subs: dict[int, tuple] = {}
        self._next_id = 1
        self._report = None
        self._lock = threading.RLock()
        self._events: list[_Event] = []
        self._event_cond = threading.Condition(self._lock)
        self._seq = 0
        self._closed = False
        self._dispatcher = threading.Thread(target=self._dispatch, name="fake-gen3-notifications", daemon=True)
        self._dispatcher.start()
        _REGISTRY[ip] = self

    # -- test hooks ------------------------------------------------------------------------------------------
    def delay(self, method: str, seconds: float) -> None:
        self.delays[method] = seconds

    def fail(self, method: str, exc, times: int | None = 1) -> None:
        """The next `times` calls of `method` raise `exc` (an exception or a factory); None: every call."""
        self.failures[method] = [exc] * times if times is not None else [exc, None]

    def link_down(self, channel: str) -> None:
        self.down.add(channel)

    def link_up(self, channel: str) -> None:
        self.down.discard(channel)

    def freeze_feedback(self, frozen: bool = True) -> None:
        with self._lock:
            self._frozen = self._frame() if frozen else None

    def press_hardware_estop(self) -> None:
        with self._lock:
            self._advance()
            self.hw_estop = True
            self._halt(abort=True)

    def release_hardware_estop(self) -> None:
        self.hw_estop = False

    def inject_fault(self, base_bits: int = 0, actuator: int | None = None, bits: int = 0) -> None:
        with self._lock:
            self._advance()
            self.injected_base_faults |= base_bits
            if actuator is not None:
                self.actuator_faults[actuator] = bits
            self._halt(abort=True)

    def names(self, channel: str | None = None) -> list[str]:
        return [c.method for c in self.calls if channel is None or c.channel == channel]

    def calls_of(self, method: str) -> list[Call]:
        return [c for c in list(self.calls) if c.method == method]

    @property
    def moving(self) -> bool:
        with self._lock:
            self._advance()
            return bool(np.any(self.v != 0.0)) or self.traj is not None

    def position(self) -> np.ndarray:
        """The continuous joint angles (deg), not wrapped: what the joints really did."""
        with self._lock:
            self._advance()
            return self.q.copy()

    def shutdown(self) -> None:
        with self._lock:
            self._closed = True
            self._event_cond.notify_all()
        _REGISTRY.pop(self.ip, None)
        if self._own_clock:
            self.clock.stop()

    # -- transports and calls ---------------------------------------------------------------------------------
    def connect(self, transport, port: int) -> None:
        expected = 10000 if transport._kind == "tcp" else 10001
        if port != expected:
            raise ConnectionRefusedError(f"{transport._kind.upper()} port {port}: the arm listens on {expected}")
        if transport._kind == "tcp" and transport._kind in self.down:  # UDP has no handshake to fail
            raise TimeoutError(f"{transport._kind} connect to {self.ip}: timed out")
        with self._lock:
            self.transports.add(transport)

    def disconnect(self, transport) -> None:
        with self._lock:
            self.transports.discard(transport)
            self.disconnects += 1

    @property
    def open_transports(self) -> int:
        return len(self.transports)

    def _server_error(self, sub: str, text: str = ""):
        return server_error(sub, text)

    def on_wire(self) -> list[str]:
        """The methods whose frames are being written on a TCP stream now."""
        with self._wire_lock:
            return [f.method for f in self._on_wire.values()]

    def transmit(self, transport, frame: WireFrame) -> None:
        """One frame on the transport, for as long as its bytes take on the link. On the TCP stream a frame
        written while another is on the wire interleaves with it: both are lost."""
        from kortex_api.Exceptions.KClientException import KClientException

        stream = transport._kind == "tcp"
        with self._wire_lock:
            other = self._on_wire.get(transport) if stream else None
            if other is not None:
                self.interleaved.append(Interleaved(self.clock(), transport._kind, other.method, frame.method))
                other.lost = True
                raise KClientException(f"{frame.method}: its frame was written into the middle of "
                                       f"{other.method}'s on the TCP stream")
            if stream:
                self._on_wire[transport] = frame
            if frame.method == "KeepAlive":
                self.keepalives += 1
        try:
            seconds = frame.size / self.link_bytes_per_s
            if seconds > 1e-4:
                self.clock.sleep(seconds)
        finally:
            if stream:
                with self._wire_lock:
                    self._on_wire.pop(transport, None)
        if frame.lost:
            raise KClientException(f"{frame.method}: another frame was written into the middle of its own")

    def handle(self, router, method: str, payload, options, device_id: int):
        channel = router.transport._kind
        timeout_s = options.getTimeoutInSecond()
        detail = None
        if method == "SendJointSpeedsCommand":
            detail = [js.value for js in payload.joint_speeds]
        elif method == "CreateSession":
            detail = payload.username  # never the password
        self.calls.append(Call(self.clock(), channel, method, options.timeout_ms, detail))
        if channel in self.down:
            self.clock.sleep(timeout_s)
            raise call_timeout()
        delay = self.delays.get(method, 0.0)
        if delay:
            if delay > timeout_s:
                self.clock.sleep(timeout_s)
                raise call_timeout()
            self.clock.sleep(delay)
        queue = self.failures.get(method)
        if queue:
            exc = queue[0] if queue[-1] is None else queue.pop(0)
            raise exc() if isinstance(exc, type) or callable(exc) and not isinstance(exc, BaseException) else exc
        if method != "CreateSession" and not router._session_open:
            raise self._server_error("INVALID_SESSION", f"{method} without a session")
        if channel == "udp" and method not in ("CreateSession", "CloseSession", "RefreshFeedback"):
            raise self._server_error("UNSUPPORTED_SERVICE", f"{method} over UDP")
        with self._lock:
            self._advance()
            return getattr(self, f"_m_{method}")(router, payload)

    # -- the firmware ----------------------------------------------------------------------------------------
    def _faulted(self) -> bool:
        return self.estop_applied or self.hw_estop or bool(self.injected_base_faults) or bool(self.actuator_faults)

    def _check_motion_allowed(self) -> None:
        from kortex_api.autogen.messages import Base_pb2

        if self.estop_applied or self.hw_estop:
            raise self._server_error("ROBOT_IN_EMERGENCY_STOP")
        if self._faulted():
            raise self._server_error("ROBOT_IN_FAULT")
        if self.servoing_mode != Base_pb2.SINGLE_LEVEL_SERVOING:
            raise self._server_error("WRONG_SERVOING_MODE", "motion commands need single-level servoing")
        if self.clock() < self.ready_at:
            raise self._server_error("ROBOT_NOT_READY", "the arm is not ready yet after ClearFaults")

    def _position_limits_deg(self) -> tuple[np.ndarray, np.ndarray]:
        """(limited (7,) bool, limit (7,) deg): the arm's own, tightened by the Web App's where set."""
        limited, limit = LIMITED.copy(), LIMIT_DEG.copy()
        for j, web in enumerate(self.web_app_limits_deg):
            if web is not None:
                limited[j] = True
                limit[j] = min(limit[j], float(web)) if LIMITED[j] else float(web)
        return limited, limit

    def _advance(self) -> None:
        now = self.clock()
        dt = now - self.t_last
        self.t_last = now
        tr = self.traj
        if tr is not None and tr.started(now):
            t = now - tr.start_t
            if not tr.checked_start:
                tr.checked_start = True
                self.v = np.zeros(7)  # the trajectory takes over from any speed command
                if np.abs(wrap180(tr.angles[0] - self.q)).max() > 0.2:
                    self.traj = None
                    self._drop_events(tr.identifier)
                    self._emit_abort(tr.identifier, "CONTROL_WRONG_STARTING_POINT")
                    return
            k = min(int(np.searchsorted(tr.times, t, side="right")) - 1, len(tr.times) - 1)
            if k >= len(tr.times) - 1:
                self.q = tr.q0 + (tr.angles[-1] - tr.angles[0])
                self.traj = None
                return
            a = (t - tr.times[k]) / (tr.times[k + 1] - tr.times[k])
            self.q = tr.q0 + ((1 - a) * tr.angles[k] + a * tr.angles[k + 1] - tr.angles[0])
            return
        if np.any(self.v):
            self.q = self.q + self.v * dt
            limited, limit = self._position_limits_deg()
            hit = limited & (np.abs(self.q) > limit)
            if hit.any():  # the firmware stops a joint at its limit
                self.q = np.where(hit, np.sign(self.q) * limit, self.q)
                self.v = np.where(hit, 0.0, self.v)

    def _velocity(self) -> np.ndarray:
        tr = self.traj
        if tr is not None and tr.started(self.clock()):
            t = self.clock() - tr.start_t
            k = int(np.searchsorted(tr.times, t, side="right")) - 1
            if 0 <= k < len(tr.times) - 1:
                return (tr.angles[k + 1] - tr.angles[k]) / (tr.times[k + 1] - tr.times[k])
            return np.zeros(7)
        return self.v.copy()

    def _halt(self, abort: bool, pending: bool = True) -> bool:
        """Stop everything; True if something was moving. A trajectory still being validated (before its
        ACTION_START) is cancelled only with `pending` (an e-stop, a fault), not by Stop."""
        tr = self.traj
        started = tr is not None and tr.started(self.clock())
        was = bool(np.any(self.v)) or started
        self.v = np.zeros(7)
        if tr is not None and (started or pending):
            ident = tr.identifier
            self.traj = None
            self._drop_events(ident)
            if abort:
                self._emit_abort(ident, "CONTROL_MANUAL_STOP")
        return was

    def _drop_events(self, identifier: int) -> None:
        self._events = [e for e in self._events if e.identifier != identifier]
        heapq.heapify(self._events)

    def _emit(self, at: float, event: str, action_type: str, identifier: int, abort: str = "") -> None:
        from kortex_api.autogen.messages import Base_pb2, Errors_pb2

        self._seq += 1
        heapq.heappush(self._events, _Event(at, self._seq, getattr(Base_pb2, event), getattr(Base_pb2, action_type),
                                            identifier, getattr(Errors_pb2, abort) if abort else 0))
        self._event_cond.notify_all()

    def _emit_abort(self, identifier: int, abort: str) -> None:
        self._emit(self.clock(), "ACTION_ABORT", "PLAY_PRE_COMPUTED_TRAJECTORY", identifier, abort)

    def _dispatch(self) -> None:
        from kortex_api.autogen.messages import Base_pb2

        while True:
            with self._lock:
                while not self._closed and (not self._events or self._events[0].at > self.clock()):
                    wait = None if not self._events else max(0.0, self._events[0].at - self.clock())
                    self._event_cond.wait(wait)
                if self._closed:
                    return
                ev = heapq.heappop(self._events)
                self._advance()
                subs = list(self._subs.values())
            for callback, _router in subs:
                note = Base_pb2.ActionNotification()
                note.action_event = ev.event
                note.handle.action_type = ev.action_type
                note.handle.identifier = ev.identifier
                note.abort_details = ev.abort_details
                try:
                    callback(note)
                except Exception:  # a failing subscriber must not stop the others
                    pass

    def _frame(self):
        from kortex_api.autogen.messages import Base_pb2, BaseCyclic_pb2, Common_pb2

        self.frame_id += 1
        fb = BaseCyclic_pb2.Feedback()
        fb.frame_id = self.frame_id & 0xFFFF
        fb.base.active_state = self._frame_state()
        bank = self.injected_base_faults
        if self.estop_applied:
            bank |= Base_pb2.EMERGENCY_STOP_ACTIVATED
        if self.hw_estop:
            bank |= Base_pb2.EMERGENCY_LINE_ACTIVATED
        fb.base.fault_bank_a = bank
        vel = self._velocity()
        for i in range(self.actuators):
            a = fb.actuators.add()
            a.position = float(self.q[i % 7] % 360.0)
            a.velocity = float(vel[i % 7])
            a.fault_bank_a = self.actuator_faults.get(i, 0)
        if self.gripper:
            m = fb.interconnect.gripper_feedback.motor.add()
            m.motor_id = 1
            m.position = float(100.0 * self.gripper_closed)
        self.history.append((self.clock(), self.q.copy()))
        return fb

    # -- methods -----------------------------------------------------------------------------------------------
    def _m_CreateSession(self, router, info):
        channel = router.transport._kind
        if info.username != self._username or info.password != self._password:
            raise self._server_error("INVALID_PASSWORD", "wrong username or password")
        if not (info.session_inactivity_timeout > 0 and info.connection_inactivity_timeout > 0):
            raise self._server_error("INVALID_PARAM", "inactivity timeouts must be set")
        router._session_open = True
        self.sessions_created[channel] += 1

    def _m_CloseSession(self, router, _):
        router._session_open = False

    def _m_GetActuatorCount(self, router, _):
        from kortex_api.autogen.messages import Base_pb2

        return Base_pb2.ActuatorInformation(count=self.actuators)

    def _m_SetServoingMode(self, router, info):
        from kortex_api.autogen.messages import Base_pb2

        if info.servoing_mode not in (Base_pb2.SINGLE_LEVEL_SERVOING, Base_pb2.LOW_LEVEL_SERVOING,
                                      Base_pb2.BYPASS_SERVOING):
            raise self._server_error("INVALID_PARAM", "unknown servoing mode")
        self.servoing_mode = info.servoing_mode

    def _m_GetServoingMode(self, router, _):
        from kortex_api.autogen.messages import Base_pb2

        return Base_pb2.ServoingModeInformation(servoing_mode=self.servoing_mode)

    def _m_GetArmState(self, router, _):
        from kortex_api.autogen.messages import Base_pb2

        return Base_pb2.ArmStateInformation(active_state=self._frame_state())

    def _frame_state(self) -> int:
        from kortex_api.autogen.messages import Base_pb2, Common_pb2

        if self._faulted():
            return Common_pb2.ARMSTATE_IN_FAULT
        if self.clock() < self.ready_at:
            return Common_pb2.ARMSTATE_INITIALIZATION
        return (Common_pb2.ARMSTATE_SERVOING_READY if self.servoing_mode == Base_pb2.SINGLE_LEVEL_SERVOING
                else Common_pb2.ARMSTATE_SERVOING_LOW_LEVEL)

    def _m_GetProductConfiguration(self, router, _):
        from kortex_api.autogen.messages import ProductConfiguration_pb2 as pc

        return pc.CompleteProductConfiguration(
            model=pc.MODEL_ID_L53, degree_of_freedom=self.actuators,
            end_effector_type=pc.END_EFFECTOR_TYPE_ROBOTIQ_2F_85 if self.gripper else pc.END_EFFECTOR_TYPE_NOT_INSTALLED)

    def _m_GetFirmwareVersion(self, router, _):
        from kortex_api.autogen.messages import DeviceConfig_pb2

        major, minor, patch = self.firmware
        return DeviceConfig_pb2.FirmwareVersion(firmware_version=(major << 16) | (minor << 8) | patch)

    def _m_SendJointSpeedsCommand(self, router, cmd):
        self._check_motion_allowed()
        ids = sorted(js.joint_identifier for js in cmd.joint_speeds)
        if ids != list(range(self.actuators)):
            raise self._server_error("INVALID_PARAM", f"speeds must name every joint once, got {ids}")
        v = np.zeros(7)
        for js in cmd.joint_speeds:
            if abs(js.value) > VLIM_DEG_S[js.joint_identifier] * 1.001:
                raise self._server_error("INVALID_PARAM", f"joint {js.joint_identifier} speed {js.value} deg/s")
            v[js.joint_identifier] = js.value
        if self.traj is not None and self.traj.started(self.clock()):  # a new action preempts the trajectory
            self._halt(abort=True)
        self.v = v  # persists until Stop: `duration` is not implemented

    def _m_SendGripperCommand(self, router, cmd):
        from kortex_api.autogen.messages import Base_pb2

        self._check_motion_allowed()
        if not self.gripper:
            raise self._server_error("UNSUPPORTED_ACTION", "no gripper")
        if cmd.mode != Base_pb2.GRIPPER_POSITION or len(cmd.gripper.finger) != 1:
            raise self._server_error("INVALID_PARAM", "position mode, one finger")
        value = cmd.gripper.finger[0].value
        if not 0.0 <= value <= 1.0:
            raise self._server_error("INVALID_PARAM", f"gripper position {value} outside 0…1")
        self.gripper_closed = value

    def _m_Stop(self, router, _):
        if not self._halt(abort=True, pending=False):
            raise self._server_error("ROBOT_NOT_MOVING")

    def _m_ApplyEmergencyStop(self, router, _):
        self._halt(abort=True)
        self.estop_applied = True

    def _m_ClearFaults(self, router, _):
        if self._faulted():
            self.ready_at = self.clock() + self.ready_after_clear_s
        self.estop_applied = False
        self.injected_base_faults = 0
        self.actuator_faults.clear()

    def _m_GetTrajectoryErrorReport(self, router, _):
        from kortex_api.autogen.messages import Base_pb2

        report = Base_pb2.TrajectoryErrorReport()
        if self._report is not None:
            report.CopyFrom(self._report)
        return report

    def _reject(self, identifier: int, validated_at: float, error_type: str, index: int, value: float, lo: float,
                hi: float, text: str) -> None:
        from kortex_api.autogen.messages import Base_pb2

        self._report = Base_pb2.TrajectoryErrorReport()
        e = self._report.trajectory_error_elements.add()
        e.error_type = getattr(Base_pb2, error_type)
        e.index, e.error_value, e.min_value, e.max_value, e.message = index, value, lo, hi, text
        self._emit(self.clock(), "ACTION_PREPROCESS_START", "PLAY_PRE_COMPUTED_TRAJECTORY", identifier)
        self._emit(validated_at, "ACTION_PREPROCESS_ABORT", "PLAY_PRE_COMPUTED_TRAJECTORY", identifier)

    def _m_PlayPreComputedJointTrajectory(self, router, traj):
        from kortex_api.autogen.messages import Base_pb2

        self._check_motion_allowed()
        if self.traj is not None:
            raise self._server_error("CONTROL_ALREADY_RUNNING")
        ident = self._next_id
        self._next_id += 1
        elements = list(traj.trajectory_elements)
        n = len(elements)
        done = self.clock() + self.validate_s + self.validate_s_per_point * n  # when validation ends

        def reject(*args):
            return self._reject(ident, done, *args)

        if traj.mode != Base_pb2.TRAJECTORY_CONTINUITY_MODE_POSITION:
            return reject("TRAJECTORY_ERROR_TYPE_UNSPECIFIED", 0, traj.mode, 1, 1, "only position continuity")
        if not 1 <= n <= MAX_POINTS:
            return reject("TRAJECTORY_ERROR_TYPE_INVALID_TRAJECTORY_SIZE", 0, n, 1, MAX_POINTS, "size")
        for k, e in enumerate(elements):
            for name in ("joint_angles", "joint_speeds", "joint_accelerations"):
                if len(getattr(e, name)) != self.actuators:
                    return reject("TRAJECTORY_ERROR_TYPE_ACTUATOR_COUNT_MISMATCH", 0, len(getattr(e, name)),
                                  self.actuators, self.actuators, f"{name} of sample {k}")
        times = np.array([e.time_from_start for e in elements])
        # Sample k at k ms, as a float32 holds it.
        expected = (np.arange(n) / 1000.0).astype(np.float32).astype(float)
        off = np.nonzero(times != expected)[0]
        if len(off):
            k = int(off[0])
            return reject("TRAJECTORY_ERROR_TYPE_INVALID_TIME_STEP", k, float(times[k]), expected[k], expected[k],
                          f"sample {k} is not at {k} ms")
        angles = np.array([list(e.joint_angles) for e in elements])
        speeds = np.array([list(e.joint_speeds) for e in elements])
        accelerations = np.array([list(e.joint_accelerations) for e in elements])
        limited, limit = self._position_limits_deg()
        bad = limited & (np.abs(angles) > limit).any(axis=0)
        if bad.any():
            j = int(np.argmax(bad))
            return reject("TRAJECTORY_ERROR_TYPE_INVALID_JOINT_POSITION", j, float(np.abs(angles[:, j]).max()),
                          -limit[j], limit[j], "position limit")
        if n > 1:  # the angles' own speed (within float32 rounding), then the speeds the message states
            moved = np.abs(np.diff(angles, axis=0)) / 0.001
            k, j = np.unravel_index(np.argmax(moved / PRECOMPUTED_VLIM_DEG_S), moved.shape)
            if moved[k, j] > PRECOMPUTED_VLIM_DEG_S[j] * (1 + 1e-3):
                return reject("TRAJECTORY_ERROR_TYPE_INVALID_JOINT_SPEED", int(j), float(moved[k, j]),
                              -PRECOMPUTED_VLIM_DEG_S[j], PRECOMPUTED_VLIM_DEG_S[j], f"angles of sample {k}")
        for values, limit, error, what in (
                (speeds, PRECOMPUTED_VLIM_DEG_S, "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_SPEED", "speed"),
                (accelerations, PRECOMPUTED_ALIM_DEG_S2, "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_ACCELERATION",
                 "acceleration")):
            k, j = np.unravel_index(np.argmax(np.abs(values) / limit), values.shape)
            if abs(values[k, j]) > limit[j]:
                return reject(error, int(j), float(values[k, j]), -limit[j], limit[j], f"{what} of sample {k}")
        if np.abs(angles - angles[0]).max() <= self.no_motion_deg:
            return reject("TRAJECTORY_ERROR_TYPE_JOINT_NO_MOTION", 0, 0.0, 0.0, 0.0,
                          "the actuators are already at the trajectory's configuration")
        self.traj = _Trajectory(done, times, angles, self.q.copy(), ident)
        self._emit(self.clock(), "ACTION_PREPROCESS_START", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)
        self._emit(done, "ACTION_PREPROCESS_END", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)
        self._emit(done, "ACTION_START", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)
        self._emit(done + float(times[-1]), "ACTION_END", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)

    def _m_OnNotificationActionTopic(self, router, args):
        from kortex_api.autogen.messages import Common_pb2

        callback, _options = args
        handle = Common_pb2.NotificationHandle(identifier=self._next_id)
        self._next_id += 1
        self._subs[handle.identifier] = (callback, router)
        return handle

    def _m_Unsubscribe(self, router, handle):
        if self._subs.pop(handle.identifier, None) is None:
            raise self._server_error("ENTITY_NOT_FOUND", f"notification handle {handle.identifier}")

    def _m_RefreshFeedback(self, router, _):
        if self._frozen is not None:
            return self._frozen
        return self._frame()

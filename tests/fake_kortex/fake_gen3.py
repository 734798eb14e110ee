"""The simulated Gen3 behind the fake kortex_api: a strict firmware model for tests.

What it models, as the real arm behaves (per Kinova's documentation and examples):
- Joint speeds (deg/s) from SendJointSpeedsCommand are integrated until Stop, another command or an e-stop;
  their `duration` is ignored. Positions are reported in degrees modulo 360 (0…360), velocities in deg/s.
- PlayPreComputedJointTrajectory: validated (position continuity mode, 1 ms steps from 0, ≤ 30 000 samples,
  7 angles a sample, speeds within the joint limits), then PREPROCESS_START/END, ACTION_START, played, and
  ACTION_END; the first sample must match the arm's position (modulo 360) or it aborts with
  CONTROL_WRONG_STARTING_POINT; Stop aborts it (CONTROL_MANUAL_STOP). Notifications come from their own thread.
- ApplyEmergencyStop halts and leaves the arm in fault (ARMSTATE_IN_FAULT, EMERGENCY_STOP_ACTIVATED) until
  ClearFaults; a pressed hardware e-stop (`press_hardware_estop`) keeps it in fault even then.
- Motion commands are refused outside single-level servoing (WRONG_SERVOING_MODE) and in fault; Stop with
  nothing moving is refused (ROBOT_NOT_MOVING). Every call needs an open session on its router; sessions check
  the credentials. The TCP port is 10000, the UDP port 10001.
- Test hooks: `delay(method, s)` (longer than the call's timeout → TimeoutError, the request lost),
  `fail(method, exc, times)`, `link_down("udp"|"tcp")`, `freeze_feedback()` (the same frame again),
  `inject_fault(...)`, and `calls`: every call with its time, channel and timeout.
- Its own clock (`clock`, a `FakeClock`): the firmware's motions, the calls' times and the calls' delays run
  on it. Hand the same clock to the backend under test (`KortexArm(clock=...)`) and read it in the tests:
  durations are then measured as the firmware and the backend saw them, not on the wall.
"""

from __future__ import annotations

import heapq
import threading
import time
from dataclasses import dataclass, field

import numpy as np

_REGISTRY: dict[str, "FakeGen3"] = {}
VLIM_DEG_S = np.array([80.0] * 4 + [70.0] * 3)  # the Gen3's joint speed limits
LIMITED = np.array([False, True, False, True, False, True, False])
LIMIT_DEG = np.array([0, 138.0, 0, 152.0, 0, 128.0, 0])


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
class _Trajectory:
    start_t: float
    times: np.ndarray
    angles: np.ndarray  # (N, 7) deg, as sent
    q0: np.ndarray  # the arm's continuous angles (deg) when it started
    identifier: int
    checked_start: bool = False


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
                 servoing: str = "LOW_LEVEL_SERVOING", clock: FakeClock | None = None):
        from kortex_api.autogen.messages import Base_pb2

        self._own_clock = clock is None
        self.clock = clock or FakeClock()
        self.ip, self._username, self._password = ip, username, password
        self.actuators, self.gripper, self.firmware = actuators, gripper, firmware
        self.servoing_mode = getattr(Base_pb2, servoing)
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
        from kortex_api.autogen.messages import Errors_pb2
        from kortex_api.Exceptions.KServerException import KServerException

        return KServerException(Errors_pb2.ERROR_DEVICE, getattr(Errors_pb2, sub), text)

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
            raise TimeoutError(f"{method}: no answer within {options.timeout_ms} ms")
        delay = self.delays.get(method, 0.0)
        if delay:
            if delay > timeout_s:
                self.clock.sleep(timeout_s)
                raise TimeoutError(f"{method}: no answer within {options.timeout_ms} ms")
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

    def _advance(self) -> None:
        now = self.clock()
        dt = now - self.t_last
        self.t_last = now
        tr = self.traj
        if tr is not None:
            t = now - tr.start_t
            if t < 0:
                return
            if not tr.checked_start:
                tr.checked_start = True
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
            hit = LIMITED & (np.abs(self.q) > LIMIT_DEG)
            if hit.any():  # the firmware stops a joint at its limit
                self.q = np.where(hit, np.sign(self.q) * LIMIT_DEG, self.q)
                self.v = np.where(hit, 0.0, self.v)

    def _velocity(self) -> np.ndarray:
        tr = self.traj
        if tr is not None:
            t = self.clock() - tr.start_t
            k = int(np.searchsorted(tr.times, t, side="right")) - 1
            if 0 <= k < len(tr.times) - 1:
                return (tr.angles[k + 1] - tr.angles[k]) / (tr.times[k + 1] - tr.times[k])
            return np.zeros(7)
        return self.v.copy()

    def _halt(self, abort: bool) -> bool:
        """Stop everything; True if something was moving."""
        was = bool(np.any(self.v)) or self.traj is not None
        self.v = np.zeros(7)
        if self.traj is not None:
            ident = self.traj.identifier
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
        fb.base.active_state = (Common_pb2.ARMSTATE_IN_FAULT if self._faulted() else
                                Common_pb2.ARMSTATE_SERVOING_READY
                                if self.servoing_mode == Base_pb2.SINGLE_LEVEL_SERVOING
                                else Common_pb2.ARMSTATE_SERVOING_LOW_LEVEL)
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
        if self.traj is not None:  # a new action preempts the trajectory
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
        if not self._halt(abort=True):
            raise self._server_error("ROBOT_NOT_MOVING")

    def _m_ApplyEmergencyStop(self, router, _):
        self._halt(abort=True)
        self.estop_applied = True

    def _m_ClearFaults(self, router, _):
        self.estop_applied = False
        self.injected_base_faults = 0
        self.actuator_faults.clear()

    def _m_GetTrajectoryErrorReport(self, router, _):
        from kortex_api.autogen.messages import Base_pb2

        report = Base_pb2.TrajectoryErrorReport()
        if self._report is not None:
            report.CopyFrom(self._report)
        return report

    def _reject(self, identifier: int, error_type: str, index: int, value: float, lo: float, hi: float,
                text: str) -> None:
        from kortex_api.autogen.messages import Base_pb2

        self._report = Base_pb2.TrajectoryErrorReport()
        e = self._report.trajectory_error_elements.add()
        e.error_type = getattr(Base_pb2, error_type)
        e.index, e.error_value, e.min_value, e.max_value, e.message = index, value, lo, hi, text
        now = self.clock()
        self._emit(now, "ACTION_PREPROCESS_START", "PLAY_PRE_COMPUTED_TRAJECTORY", identifier)
        self._emit(now + 0.002, "ACTION_PREPROCESS_ABORT", "PLAY_PRE_COMPUTED_TRAJECTORY", identifier)

    def _m_PlayPreComputedJointTrajectory(self, router, traj):
        from kortex_api.autogen.messages import Base_pb2

        self._check_motion_allowed()
        if self.traj is not None:
            raise self._server_error("CONTROL_ALREADY_RUNNING")
        ident = self._next_id
        self._next_id += 1
        elements = list(traj.trajectory_elements)
        if traj.mode != Base_pb2.TRAJECTORY_CONTINUITY_MODE_POSITION:
            return self._reject(ident, "TRAJECTORY_ERROR_TYPE_UNSPECIFIED", 0, traj.mode, 1, 1,
                                "only position continuity is supported")
        if not 1 <= len(elements) <= 30001:
            return self._reject(ident, "TRAJECTORY_ERROR_TYPE_INVALID_TRAJECTORY_SIZE", 0, len(elements), 1,
                                30000, "size")
        times = np.array([e.time_from_start for e in elements])
        for k, e in enumerate(elements):
            if len(e.joint_angles) != self.actuators:
                return self._reject(ident, "TRAJECTORY_ERROR_TYPE_ACTUATOR_COUNT_MISMATCH", 0,
                                    len(e.joint_angles), self.actuators, self.actuators, f"sample {k}")
        steps = np.diff(times)
        if times[0] != 0.0 or (len(steps) > 1 and np.abs(steps[:-1] - 0.001).max() > 1e-6):
            return self._reject(ident, "TRAJECTORY_ERROR_TYPE_INVALID_TIME_STEP", 0, float(times[0]), 0, 0,
                                "1 ms steps from 0")
        angles = np.array([list(e.joint_angles) for e in elements])
        if len(elements) > 1:
            speed = np.abs(np.diff(angles, axis=0)) / steps[:, None]
            k, j = np.unravel_index(np.argmax(speed / VLIM_DEG_S), speed.shape)
            if speed[k, j] > VLIM_DEG_S[j] * 1.01:
                return self._reject(ident, "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_SPEED", int(j), float(speed[k, j]),
                                    -VLIM_DEG_S[j], VLIM_DEG_S[j], f"sample {k}")
        bad = LIMITED & (np.abs(angles) > LIMIT_DEG).any(axis=0)
        if bad.any():
            j = int(np.argmax(bad))
            return self._reject(ident, "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_POSITION", j,
                                float(np.abs(angles[:, j]).max()), -LIMIT_DEG[j], LIMIT_DEG[j], "position limit")
        now = self.clock()
        start = now + 0.01
        self.v = np.zeros(7)
        self.traj = _Trajectory(start, times, angles, self.q.copy(), ident)
        self._emit(now, "ACTION_PREPROCESS_START", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)
        self._emit(now + 0.005, "ACTION_PREPROCESS_END", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)
        self._emit(start, "ACTION_START", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)
        self._emit(start + float(times[-1]), "ACTION_END", "PLAY_PRE_COMPUTED_TRAJECTORY", ident)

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

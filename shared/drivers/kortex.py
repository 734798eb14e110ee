"""The Kortex backend: a real Kinova Gen3 through Kinova's `kortex_api` (imported lazily, in `_sdk`).

Links. Commands go over TCP (port 10000) with their own session; feedback comes over UDP (port 10001) with a
second session, read by a thread of its own at `feedback_rate_hz` (≥ 100 Hz); a third session, over TCP too,
carries the e-stop only. Every call has a timeout: `control_timeout_ms` (50 ms) for calls in the control path
(stop, e-stop, speeds, feedback), the longer `setup_timeout_ms` for set-up. A lost feedback link is
reconnected in its thread, the command and e-stop links before the next motion, with exponential back-off; a
failed CreateSession closes its transport.

One writer per transport. The SDK's TCP transport writes a frame with no lock of its own, and several threads
send on the command session: the control thread, the deadman thread, an e-stop callback, and the SDK's own
session keep-alive thread. Each link therefore wraps its transport's `send` in one lock, which every frame of
that transport takes, the SDK's included. A frame cannot be cut short on a byte stream, so the e-stop could
wait behind a trajectory upload of several MB on the command link; it has a link of its own instead, which
never carries an upload (ApplyEmergencyStop acts on the arm whichever session sends it), and falls back to
the command link only when that link fails.

Motion. `execution: trajectory` (the default): the controller's checked trajectory is resampled at the 1 ms
the arm plays and checked as it will be sent: at most 30 000 samples, sample k at k ms as float32 holds it,
the positions within the joint limits, the speeds within the commanded cap and the 50°/s Kinova documents for
pre-computed trajectories, the accelerations within Kinova's hard limits scaled by `limits.velocity_scale`
(as the safety layer scales the velocity limits), and within 1 mrad of the checked path (else
TrajectoryRejected, nothing sent). A trajectory that does not move is not sent (the arm refuses it with
JOINT_NO_MOTION): the motion is done when the arm is at its goal. The rest is sent with
PlayPreComputedJointTrajectory; the arm validates it, executes it and stops at its end by itself. The backend
waits for ACTION_END / ACTION_ABORT on the action notification topic, polling the controller every period; a
stop, the e-stop, stale feedback or a deviation from the plan abort it with Stop. The start timeout counts
from the end of the upload. A motion stopped before ACTION_START may still start: the arm does not cancel a
trajectory it is validating, so after that Stop the backend keeps listening until ACTION_START (then it stops
again) or an abort, for at most `late_start_s`. `execution: speeds` streams SendJointSpeedsCommand instead,
bounded: the plan's velocity (feed-forward) plus a proportional term on the position error, clipped at the
commanded velocity scale; a deadman thread sends zero speeds and Stop when no fresh command came for
`deadman_s` (joint speeds persist on the arm until Stop); a deviation beyond `limits.position_tolerance_rad`
aborts. After every trajectory and every exception: zero speeds and Stop, always.

E-stop and faults. `emergency_stop` → ApplyEmergencyStop (the arm stays in fault until ClearFaults, which the
operator's clear sends; the backend then waits until the arm reports ARMSTATE_SERVOING_READY in a frame taken
after it, at most `ready_timeout_s`, before anything moves again). A fault or hardware e-stop the arm reports
(the arm state IN_FAULT, the base or an actuator fault bank) is reported in every reading
(`MeasuredState.arm_fault`), and the controller latches the project's e-stop on it.

Angles. The arm reports degrees in 0…360; readings are unwrapped (shared/robot/angles.py) so continuous joints
keep their turns, and each trajectory is shifted by whole turns so that its first sample lies in ±180°, the
range the arm compares its position with; a plan through ±π is sent as it is, continuous.

Credentials come from the environment (`D3F_KORTEX_USERNAME`, `D3F_KORTEX_PASSWORD`, names configurable) or
from a secret file named in the config (`credentials_file`: one line `username:password`, mode 0600). There is
no default; the password is read when a session is opened, never stored on the backend, never logged.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from types import SimpleNamespace

import numpy as np

from shared.robot.backend import ArmBackend, MeasuredState, TrajectoryOutcome, TrajectoryRequest
from shared.robot import description as gen3
from shared.robot.angles import JointUnwrapper, hardware_offsets
from shared.robot.safety import SafetyError, SafetyLimits, StateFault, StateMonitor
from shared.robot.trajectory import resample, velocity_at
from shared.security import SecretError, check_private_file

log = logging.getLogger("d3f.arm.kortex")

SDK_WHEEL = "kortex_api-2.6.0.post3-py3-none-any.whl"
SDK_URL = f"https://artifactory.kinovaapps.com/artifactory/generic-public/kortex/API/2.6.0/{SDK_WHEEL}"
SDK_HINT = (f"the kortex backend needs Kinova's kortex_api package, which is not on PyPI: download {SDK_WHEEL} "
            f"from Kinova's artifactory ({SDK_URL}), then `pip install --no-deps {SDK_WHEEL} 'protobuf==3.20.*'` in "
            "the service's environment")
USERNAME_ENV = "D3F_KORTEX_USERNAME"
PASSWORD_ENV = "D3F_KORTEX_PASSWORD"
N_JOINTS = 7
PRECOMPUTED_STEP_S = 0.001  # the arm plays pre-computed trajectories at exactly 1 ms per sample
PRECOMPUTED_MAX_POINTS = 30000  # and accepts at most 30 000 of them: 29.999 s
PRECOMPUTED_SPEED_LIMIT_DEG_S = np.degrees(gen3.PRECOMPUTED_SPEED_LIMIT_RAD_S)
ACCELERATION_LIMITS_DEG_S2 = np.degrees(gen3.ACCELERATION_LIMITS_RAD_S2)
NO_MOTION_RAD = 1e-4  # a trajectory that moves no joint further than this from its start does not move
EXECUTION_MODES = ("trajectory", "speeds")
GRIPPER_MODES = ("auto", "none", "robotiq_2f_85")


class KortexError(RuntimeError):
    """The arm or its link failed (or refused to start)."""


class KortexCredentialsError(KortexError):
    """No usable credentials: nothing was sent to the arm."""


class TrajectoryRejected(SafetyError):
    """A trajectory the arm could not play as checked (too long, too fast or accelerating too hard once
    resampled, outside the joint limits); nothing was sent."""


def load_credentials(credentials_file: str = "", username_env: str = USERNAME_ENV,
                     password_env: str = PASSWORD_ENV) -> tuple[str, str]:
    """(username, password) from the secret file when one is named, else from the two environment variables.

    The file holds one line `username:password`; it must be a regular file of this user that no one else may
    read (mode 0600 or stricter). Raises KortexCredentialsError, naming where it looked, never the password."""
    if credentials_file:
        try:
            path = check_private_file(credentials_file, "Kortex credentials file")
        except SecretError as exc:
            raise KortexCredentialsError(str(exc)) from None
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        if not lines or ":" not in lines[0]:
            raise KortexCredentialsError(f"Kortex credentials file {path} must hold one line username:password")
        username, password = lines[0].split(":", 1)
        if not username or not password:
            raise KortexCredentialsError(f"Kortex credentials file {path}: empty username or password")
        return username, password
    username, password = os.environ.get(username_env, ""), os.environ.get(password_env, "")
    if not username or not password:
        missing = [name for name, v in ((username_env, username), (password_env, password)) if not v]
        raise KortexCredentialsError(
            f"no Kortex credentials: {' and '.join(missing)} not set in the arm service's environment. Set "
            f"{username_env} and {password_env}, or name a secret file in the backend config "
            f"(credentials_file: /path, one line username:password, mode 0600). There is no default.")
    return username, password


def _sdk() -> SimpleNamespace:
    """Kinova's modules; a missing or broken install (its import failure is not always an ImportError, e.g.
    with a protobuf it was not built for) gives one error naming the package and how to install it."""
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.client_stubs.DeviceConfigClientRpc import DeviceConfigClient
        from kortex_api.autogen.messages import (Base_pb2, Common_pb2, Errors_pb2, ProductConfiguration_pb2,
                                                 Session_pb2)
        from kortex_api.Exceptions.KServerException import KServerException
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
        from kortex_api.UDPTransport import UDPTransport
    except Exception as exc:
        raise KortexError(f"{SDK_HINT} ({_describe(exc)})") from exc
    return SimpleNamespace(**{k: v for k, v in locals().items() if k != "exc"})


def precomputed_samples(duration_s: float) -> int:
    """How many 1 ms samples a trajectory of this duration takes, both ends included (what `resample` gives)."""
    return int(np.ceil(float(duration_s) / PRECOMPUTED_STEP_S - 1e-9)) + 1 if duration_s > 0 else 1


def _describe(exc: BaseException) -> str:
    """"Type: message"; the SDK's call timeouts (concurrent.futures.TimeoutError) carry no message."""
    text = str(exc).strip()
    if not text and isinstance(exc, TimeoutError):
        text = "no answer within the call's timeout"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _enum_name(enum, value) -> str:
    try:
        return enum.Name(int(value))
    except Exception:
        return str(value)


def _serialise_sends(transport, lock) -> None:
    """Every frame written on `transport` takes `lock`: the SDK's routers and session keep-alive write through
    the transport's `send`, which takes no lock of its own, so wrapping it serialises them all."""
    send = getattr(transport, "send", None)
    if not callable(send):
        raise KortexError(f"this kortex_api's {type(transport).__name__} has no send(): its writers cannot be "
                          f"serialised ({SDK_HINT})")

    def send_one_at_a_time(*args, **kwargs):
        with lock:
            return send(*args, **kwargs)

    transport.send = send_one_at_a_time


class _Link:
    """One transport, its router and its session (the TCP command link, the TCP e-stop link or the UDP
    feedback link). `send_lock` is the one lock every frame written on its transport takes."""

    def __init__(self, sdk, ip: str, port: int, udp: bool, name: str):
        self.sdk, self.ip, self.port, self.udp, self.name = sdk, ip, port, udp, name
        self.transport = self.router = self.session = None
        self.send_lock = threading.RLock()
        self.broken = False

    def _on_router_error(self, exc) -> None:
        self.broken = True
        log.error("Kortex %s link to %s:%d: %s", self.name, self.ip, self.port, _describe(exc))

    def open(self, credentials, session_inactivity_ms: int, connection_inactivity_ms: int, options) -> None:
        """Connect and create the session; whatever fails, the transport is closed again."""
        sdk = self.sdk
        self.transport = sdk.UDPTransport() if self.udp else sdk.TCPTransport()
        try:
            _serialise_sends(self.transport, self.send_lock)
            self.router = sdk.RouterClient(self.transport, self._on_router_error)
            self.transport.connect(self.ip, self.port)
            username, password = credentials()
            info = sdk.Session_pb2.CreateSessionInfo()
            info.username = username
            info.password = password
            info.session_inactivity_timeout = int(session_inactivity_ms)
            info.connection_inactivity_timeout = int(connection_inactivity_ms)
            del password  # only the session info holds it, until the call returns
            self.session = sdk.SessionManager(self.router)
            try:
                self.session.CreateSession(info, options=options)
            except Exception as exc:
                raise KortexError(f"could not open a Kortex session on {self.ip}:{self.port} ({self.name}) as "
                                  f"{username!r}: {_describe(exc)}") from None
            finally:
                info.password = ""
        except BaseException:
            self.session = None
            self._disconnect()
            raise
        self.broken = False
        log.info("Kortex %s session open on %s:%d", self.name, self.ip, self.port)

    def _disconnect(self) -> None:
        transport, self.transport = self.transport, None
        if transport is not None:
            try:
                transport.disconnect()
            except Exception as exc:
                log.warning("disconnecting the Kortex %s transport: %s", self.name, _describe(exc))

    def close(self, options) -> None:
        """Close the session (bounded by `options`' timeout), then the transport, whatever the first did."""
        session, self.session = self.session, None
        try:
            if session is not None:
                session.CloseSession(options=options)
        except Exception as exc:
            log.warning("closing the Kortex %s session: %s", self.name, _describe(exc))
        finally:
            self._disconnect()


class KortexArm(ArmBackend):
    """A real Gen3 over the Kortex API. See the module docstring for what it guarantees; the arguments are
    the `backend:` section of the arm service's config (type: kortex).

    ip: the arm's address. credentials_file / username_env / password_env: where the credentials are (no
    default credentials, and none in the config). execution: trajectory | speeds. feedback_rate_hz: cyclic
    feedback rate (≥ 100). control_timeout_ms / setup_timeout_ms: call timeouts. connection_inactivity_timeout_ms:
    the arm stops motions started by this session when the link is silent this long. position_gain_per_s,
    deadman_s: the speeds mode. start_timeout_s / end_margin_s: how long a pre-computed trajectory may take to
    start once uploaded, and to end after its duration. late_start_s: how long to watch, after stopping a
    trajectory that had not started, for an ACTION_START that would need another Stop. goal_tolerance_rad: how
    close the arm must end to the plan's end. ready_timeout_s: how long the arm may take to be ready again
    after ClearFaults.
    gripper: auto (from the product configuration) | none | robotiq_2f_85. reconnect_min_s / reconnect_max_s /
    reconnect_timeout_ms: the back-off between reconnection attempts and the timeout of each. limits: the
    safety limits (for the per-sample plausibility check). clock: the monotonic clock (s).
    """

    executes_trajectories = True

    def __init__(self, ip: str = "", port: int = 10000, cyclic_port: int = 10001, credentials_file: str = "",
                 username_env: str = USERNAME_ENV, password_env: str = PASSWORD_ENV,
                 execution: str = "trajectory", feedback_rate_hz: float = 200.0, control_timeout_ms: int = 50,
                 setup_timeout_ms: int = 3000, session_inactivity_timeout_ms: int = 60000,
                 connection_inactivity_timeout_ms: int = 2000, position_gain_per_s: float = 2.0,
                 deadman_s: float = 0.1, start_timeout_s: float = 2.0, end_margin_s: float = 1.0,
                 late_start_s: float = 2.0, goal_tolerance_rad: float = 0.01, settle_s: float = 0.5,
                 ready_timeout_s: float = 2.0, gripper: str = "auto",
                 reconnect_min_s: float = 0.1, reconnect_max_s: float = 2.0, reconnect_timeout_ms: int = 500,
                 close_timeout_s: float = 3.0,
                 limits: SafetyLimits | None = None, clock=time.monotonic, **unknown):
        if unknown.keys() & {"password", "username"}:
            raise KortexCredentialsError(
                "Kortex credentials are not read from the config or the command line: set "
                f"{username_env} / {password_env} in the service's environment, or name a secret file "
                "(credentials_file)")
        if unknown:
            raise ValueError(f"kortex backend: unknown settings {sorted(unknown)}")
        if not ip:
            raise ValueError("kortex backend: `ip` (the arm's address) is required")
        if execution not in EXECUTION_MODES:
            raise ValueError(f"kortex backend: execution must be one of {EXECUTION_MODES}, got {execution!r}")
        if gripper not in GRIPPER_MODES:
            raise ValueError(f"kortex backend: gripper must be one of {GRIPPER_MODES}, got {gripper!r}")
        if not feedback_rate_hz >= 100:
            raise ValueError(f"kortex backend: feedback_rate_hz must be ≥ 100, got {feedback_rate_hz}")
        if not (0 < deadman_s <= 0.5 and control_timeout_ms > 0 and setup_timeout_ms > 0 and late_start_s > 0
                and ready_timeout_s > 0 and start_timeout_s > 0):
            raise ValueError("kortex backend: deadman_s must be in (0, 0.5], timeouts positive")
        self._credentials_source = (credentials_file, username_env, password_env)
        load_credentials(*self._credentials_source)  # fail here, before anything is opened
        self.sdk = sdk = _sdk()
        self.ip = ip
        self.execution = execution
        self.clock = clock
        self.limits = limits or SafetyLimits()
        self.vmax = np.asarray(gen3.VELOCITY_LIMITS_RAD_S, dtype=float)
        self.feedback_period_s = 1.0 / float(feedback_rate_hz)
        self.stale_after_s = max(0.05, 5 * self.feedback_period_s)
        self.control_timeout_ms, self.setup_timeout_ms = int(control_timeout_ms), int(setup_timeout_ms)
        self._session_ms = (int(session_inactivity_timeout_ms), int(connection_inactivity_timeout_ms))
        self.gain, self.deadman_s, self.settle_s = float(position_gain_per_s), float(deadman_s), float(settle_s)
        self.start_timeout_s, self.end_margin_s = float(start_timeout_s), float(end_margin_s)
        self.late_start_s, self.ready_timeout_s = float(late_start_s), float(ready_timeout_s)
        self.goal_tolerance_rad = float(goal_tolerance_rad)
        # What a pre-computed trajectory may accelerate at: Kinova's hard limits, scaled by the velocity scale
        # that scales the safety layer's velocity limits.
        self.amax = np.asarray(gen3.ACCELERATION_LIMITS_RAD_S2, dtype=float) * self.limits.velocity_scale
        if execution == "trajectory":
            self._warn_about_limits()
        self._backoff = (float(reconnect_min_s), float(reconnect_max_s))
        self.reconnect_timeout_ms = int(reconnect_timeout_ms)
        self.close_timeout_s = float(close_timeout_s)
        self._gripper_mode = gripper
        self.gripper_attached = False
        self.stroke_m = gen3.GRIPPER_STROKE_M

        # Measured state, written by the feedback thread.
        self._state_lock = threading.Lock()
        self._latest: MeasuredState | None = None
        self._fault = ""
        self._last_frame = None
        self._arm_state = None  # the arm's active state in the newest frame
        self._unwrap = JointUnwrapper()
        self._monitor = StateMonitor(self.vmax, self.limits)
        self.feedback_frames = self.feedback_errors = self.feedback_stale_frames = 0
        # Speed commands and their deadman (which speed commands may go out; the transports have their own lock).
        self._speed_lock = threading.Lock()
        self._dm_armed = False
        self._dm_fed = 0.0
        self._dm_tripped = False
        # Action notifications, from the SDK's notification thread.
        self._notes: list = []
        self._notes_lock = threading.Lock()
        self._note_event = threading.Event()
        self._notif_handle = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False
        self._tcp_next_try = 0.0
        self._tcp_backoff = self._backoff[0]
        self._control_failures = 0

        self._tcp = _Link(sdk, ip, port, udp=False, name="command (TCP)")
        self._estop_link = _Link(sdk, ip, port, udp=False, name="e-stop (TCP)")
        self._udp = _Link(sdk, ip, cyclic_port, udp=True, name="feedback (UDP)")
        self.estop_base = None
        self._estop_next_try = 0.0
        try:
            self._open_tcp()
            self._open_estop()
            self._open_udp()
            self._start_thread(self._feedback_loop, "kortex-feedback")
            self._start_thread(self._deadman_loop, "kortex-deadman")
            deadline = self.clock() + self.setup_timeout_ms / 1000.0
            while self._latest is None and self.clock() < deadline:
                time.sleep(self.feedback_period_s)
            if self._latest is None:
                raise KortexError(f"no cyclic feedback from {ip}:{cyclic_port} within {self.setup_timeout_ms} ms")
        except BaseException:
            self._shutdown()
            raise

    def _warn_about_limits(self) -> None:
        """Limits the arm will not take in a pre-computed trajectory: every motion that uses them is refused."""
        v = self.vmax * self.limits.velocity_scale
        if (v > gen3.PRECOMPUTED_SPEED_LIMIT_RAD_S).any():
            log.warning("limits.velocity_scale %.2f allows joint speeds up to %.0f°/s; the arm plays pre-computed "
                        "trajectories at most %.0f°/s, so faster motions are refused (velocity_scale ≤ %.2f keeps "
                        "every motion within it)", self.limits.velocity_scale, np.degrees(v.max()),
                        PRECOMPUTED_SPEED_LIMIT_DEG_S, gen3.PRECOMPUTED_SPEED_LIMIT_RAD_S / self.vmax.max())
        if self.limits.acceleration_rad_s2 > self.amax.min():
            log.warning("limits.acceleration_rad_s2 %.2f is above %.2f rad/s² (Kinova's hard limit × "
                        "velocity_scale %.2f): motions that accelerate that hard are refused",
                        self.limits.acceleration_rad_s2, self.amax.min(), self.limits.velocity_scale)

    # -- links -----------------------------------------------------------------------------------------------
    def _options(self, timeout_ms: int):
        opts = self.sdk.RouterClientSendOptions()
        opts.timeout_ms = int(timeout_ms)
        return opts

    def _control(self):
        return self._options(self.control_timeout_ms)

    def _setup(self):
        return self._options(self.setup_timeout_ms)

    def _credentials(self):
        return load_credentials(*self._credentials_source)

    def _open_tcp(self) -> None:
        """The command link, its checks, and the action notifications."""
        sdk = self.sdk
        self._tcp.open(self._credentials, *self._session_ms, self._setup())
        try:
            self.base = sdk.BaseClient(self._tcp.router)
            self.device_config = sdk.DeviceConfigClient(self._tcp.router)
            self._startup_checks()
            self._stop_arm()  # joint speeds a previous process left running persist until Stop
            self._notif_handle = self.base.OnNotificationActionTopic(
                self._on_action, sdk.Common_pb2.NotificationOptions(), options=self._setup())
        except BaseException:
            self._tcp.close(self._options(min(self.setup_timeout_ms, 1000)))
            raise
        self._control_failures = 0

    def _open_estop(self) -> None:
        """The e-stop link: a session of its own on which only ApplyEmergencyStop is sent, so that it never
        waits behind a frame of the command link. Without it the e-stop goes over the command link."""
        self.estop_base = None
        self._estop_link.close(self._options(min(self.setup_timeout_ms, 500)))
        try:
            self._estop_link.open(self._credentials, *self._session_ms, self._setup())
        except Exception as exc:
            self._estop_next_try = self.clock() + self._backoff[1]
            log.error("no e-stop link to %s (%s); the e-stop goes over the command link", self.ip, _describe(exc))
            return
        self.estop_base = self.sdk.BaseClient(self._estop_link.router)

    def _open_udp(self, timeout_ms: int | None = None) -> None:
        self._udp.open(self._credentials, *self._session_ms, self._options(timeout_ms or self.setup_timeout_ms))
        self.cyclic = self.sdk.BaseCyclicClient(self._udp.router)

    def _startup_checks(self) -> None:
        """7 actuators, single-level servoing, an arm that is ready (or in a fault the operator will clear),
        the firmware version in the log, and whether a gripper this backend can drive is attached."""
        sdk, base, opts = self.sdk, self.base, self._setup()
        count = base.GetActuatorCount(options=opts).count
        if count != N_JOINTS:
            raise KortexError(f"the arm at {self.ip} reports {count} actuators; this backend drives the "
                              f"{N_JOINTS}-DoF Gen3")
        mode = sdk.Base_pb2.ServoingModeInformation()
        mode.servoing_mode = sdk.Base_pb2.SINGLE_LEVEL_SERVOING
        base.SetServoingMode(mode, options=opts)
        got = base.GetServoingMode(options=opts).servoing_mode
        if got != sdk.Base_pb2.SINGLE_LEVEL_SERVOING:
            raise KortexError(f"the arm stays in servoing mode {_enum_name(sdk.Base_pb2.ServoingMode, got)} "
                              f"after SetServoingMode(SINGLE_LEVEL_SERVOING)")
        state = base.GetArmState(options=opts).active_state
        name = _enum_name(sdk.Common_pb2.ArmState, state)
        if state == sdk.Common_pb2.ARMSTATE_IN_FAULT:
            log.warning("the arm at %s is in fault: the e-stop latches until the operator clears it", self.ip)
        elif state != sdk.Common_pb2.ARMSTATE_SERVOING_READY:
            raise KortexError(f"the arm at {self.ip} is in state {name}, not ARMSTATE_SERVOING_READY (is it "
                              f"being driven by a joystick, a sequence or another client?)")
        try:
            v = int(self.device_config.GetFirmwareVersion(options=opts).firmware_version)
            firmware = f"{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}.{v & 0xFF}"
        except Exception as exc:
            firmware = f"unknown ({_describe(exc)})"
        self.firmware = firmware
        pc = sdk.ProductConfiguration_pb2
        if self._gripper_mode == "auto":
            eet = base.GetProductConfiguration(options=opts).end_effector_type
            self.gripper_attached = eet == pc.END_EFFECTOR_TYPE_ROBOTIQ_2F_85
            if not self.gripper_attached and eet != pc.END_EFFECTOR_TYPE_NOT_INSTALLED:
                log.warning("end effector %s is not driven by this backend: gripper commands are refused and "
                            "its opening reported unknown", _enum_name(pc.EndEffectorType, eet))
        else:
            self.gripper_attached = self._gripper_mode == "robotiq_2f_85"
        log.info("Gen3 at %s: firmware %s, %d actuators, %s, single-level servoing, gripper %s, execution %s",
                 self.ip, firmware, count, name, "2F-85" if self.gripper_attached else "none", self.execution)

    def _ensure_tcp(self) -> None:
        """Reconnect the command link if it broke, no more often than the back-off allows (and the e-stop link,
        whose failure does not keep motions from starting)."""
        if (self.estop_base is None or self._estop_link.broken) and self.clock() >= self._estop_next_try:
            self._open_estop()
        if not self._tcp.broken and self._control_failures < 3:
            return
        now = self.clock()
        if now < self._tcp_next_try:
            raise KortexError(f"the command link to {self.ip} is down; next reconnection in "
                              f"{self._tcp_next_try - now:.1f} s")
        log.warning("reconnecting the command link to %s", self.ip)
        self._unsubscribe()
        self._tcp.close(self._options(min(self.setup_timeout_ms, 500)))
        try:
            self._open_tcp()
        except Exception as exc:
            self._tcp.broken = True
            self._tcp_next_try = self.clock() + self._tcp_backoff
            self._tcp_backoff = min(2 * self._tcp_backoff, self._backoff[1])
            raise KortexError(f"the command link to {self.ip} is down: {_describe(exc)}") from exc
        self._tcp_backoff = self._backoff[0]

    def _call_failed(self, exc) -> None:
        """Count failures that are not the arm's answer (timeouts, a broken transport): three in a row mark
        the command link for reconnection."""
        if not isinstance(exc, self.sdk.KServerException):
            self._control_failures += 1

    def _start_thread(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    # -- feedback --------------------------------------------------------------------------------------------
    def _feedback_loop(self) -> None:
        last_ok = self.clock()
        backoff = self._backoff[0]
        while not self._stop.is_set():
            t0 = self.clock()
            try:
                fb = self.cyclic.RefreshFeedback(options=self._control())
                self._on_feedback(fb, self.clock())
                last_ok, backoff = self.clock(), self._backoff[0]
            except Exception as exc:
                self.feedback_errors += 1
                if self.feedback_errors % 100 == 1:
                    log.warning("cyclic feedback from %s failed: %s", self.ip, _describe(exc))
                if self._udp.broken or self.clock() - last_ok > max(0.25, 20 * self.feedback_period_s):
                    if self._stop.wait(backoff):
                        return
                    backoff = min(2 * backoff, self._backoff[1])
                    self._reconnect_udp()
                    last_ok = self.clock()  # give the new session its time before the next attempt
                    continue
            self._stop.wait(max(0.0, self.feedback_period_s - (self.clock() - t0)))

    def _reconnect_udp(self) -> None:
        log.warning("reconnecting the feedback link to %s", self.ip)
        self._udp.close(self._options(min(self.control_timeout_ms * 4, 500)))
        try:
            self._open_udp(self.reconnect_timeout_ms)
        except Exception as exc:
            log.error("feedback link to %s not reopened: %s", self.ip, _describe(exc))

    def _on_feedback(self, fb, t_s: float) -> None:
        """One cyclic frame: degrees (0…360) → unwrapped radians, the arm's own fault flags, the gripper, and
        the per-sample plausibility check (jumps between frames the control loop never reads count too)."""
        acts = list(fb.actuators)
        # The same frame again (same id, bit-identical readings, torques included, which are never still on a
        # powered arm): nothing new was measured, so the reading keeps its old time and ages.
        signature = (fb.frame_id, tuple((a.position, a.velocity, a.torque) for a in acts))
        if signature == self._last_frame:
            self.feedback_stale_frames += 1
            return
        self._last_frame = signature
        if len(acts) != N_JOINTS:
            with self._state_lock:
                self._fault = self._fault or f"feedback has {len(acts)} actuators, not {N_JOINTS}"
            return
        q = self._unwrap.update(np.radians([a.position for a in acts]))
        dq = np.radians([a.velocity for a in acts])
        grip = float("nan")
        if self.gripper_attached:
            motors = fb.interconnect.gripper_feedback.motor
            if len(motors):
                grip = float(self.stroke_m * (1.0 - np.clip(motors[0].position, 0.0, 100.0) / 100.0))
        arm_fault = self._arm_fault(fb, acts)
        with self._state_lock:
            try:
                self._monitor.check(q, t_s)
            except StateFault as exc:
                self._fault = self._fault or f"feedback sample: {exc}"
            self._latest = MeasuredState(q, dq, grip, t_s, arm_fault=arm_fault)
            self._arm_state = int(fb.base.active_state)
            self.feedback_frames += 1

    def _arm_fault(self, fb, acts) -> str:
        sdk = self.sdk
        problems = []
        if fb.base.active_state == sdk.Common_pb2.ARMSTATE_IN_FAULT:
            problems.append("arm state ARMSTATE_IN_FAULT")
        for bank in ("fault_bank_a", "fault_bank_b"):
            bits = int(getattr(fb.base, bank))
            if bits:
                names = [_enum_name(sdk.Base_pb2.SafetyIdentifier, 1 << b) for b in range(32) if bits >> b & 1]
                problems.append(f"base {bank} {', '.join(names)}")
        for i, a in enumerate(acts):
            if a.fault_bank_a or a.fault_bank_b:
                problems.append(f"actuator {i + 1} faults 0x{int(a.fault_bank_a):x}/0x{int(a.fault_bank_b):x}")
        return "; ".join(problems)

    def read(self) -> MeasuredState:
        """The newest cyclic reading (unwrapped rad), its age, and any implausible sample since the last read."""
        with self._state_lock:
            s, fault, self._fault = self._latest, self._fault, ""
        if s is None:
            raise KortexError(f"no feedback from the arm at {self.ip}")
        return MeasuredState(s.q_rad.copy(), s.dq_rad_s.copy(), s.gripper_opening_m, s.t_s, fault, s.arm_fault,
                             max(0.0, self.clock() - s.t_s))

    def reset_state_checks(self) -> None:
        with self._state_lock:
            self._monitor.reset()
            self._fault = ""

    # -- stopping --------------------------------------------------------------------------------------------
    def _benign(self, exc) -> bool:
        """The arm refusing a stop because it is not moving or is already stopped by a fault / e-stop."""
        codes = self.sdk.Errors_pb2
        sub = getattr(exc, "get_error_sub_code", lambda: None)()
        return isinstance(exc, self.sdk.KServerException) and sub in (
            codes.ROBOT_NOT_MOVING, codes.ROBOT_IN_FAULT, codes.ROBOT_IN_EMERGENCY_STOP)

    def _zero_speeds(self):
        cmd = self.sdk.Base_pb2.JointSpeeds()
        for i in range(N_JOINTS):
            js = cmd.joint_speeds.add()
            js.joint_identifier = i
            js.value = 0.0
            js.duration = 0
        return cmd

    def _stop_arm(self) -> str:
        """Zero speeds, then Stop, each tried whatever the other did; "" when the arm took the Stop (or was
        stopped already), else what failed. Never raises: it runs in finally blocks and in the deadman."""
        self._dm_armed = False
        problems = []
        for what, call in (("zero speeds", lambda: self.base.SendJointSpeedsCommand(self._zero_speeds(),
                                                                                 options=self._control())),
                           ("Stop", lambda: self.base.Stop(options=self._control()))):
            try:
                call()
            except Exception as exc:
                if not self._benign(exc):
                    self._call_failed(exc)
                    problems.append(f"{what}: {_describe(exc)}")
        if problems:
            log.error("stopping the arm at %s: %s", self.ip, "; ".join(problems))
        else:
            self._control_failures = 0
        return "; ".join(p for p in problems if p.startswith("Stop"))

    def halt(self) -> None:
        err = self._stop_arm()
        if err:
            raise KortexError(f"the arm did not take the stop: {err}")

    def hold(self, q_rad=None) -> None:
        """The arm's own Stop: it decelerates and holds where it is; no target is needed."""
        self.halt()

    def emergency_stop(self, reason: str) -> None:
        """ApplyEmergencyStop at once (the arm then refuses motion until ClearFaults), over the e-stop link, which
        never waits behind a frame of the command link; over the command link when that fails; Stop if both do."""
        self._dm_armed = False
        for link, base in ((self._estop_link, self.estop_base), (self._tcp, self.base)):
            if base is None:
                continue
            try:
                base.ApplyEmergencyStop(options=self._control())
                log.error("ApplyEmergencyStop sent to %s over the %s link (%s)", self.ip, link.name, reason)
                return
            except Exception as exc:
                if not isinstance(exc, self.sdk.KServerException):
                    if link is self._tcp:
                        self._call_failed(exc)
                    else:
                        link.broken = True
                log.error("ApplyEmergencyStop to %s over the %s link failed (%s)", self.ip, link.name, _describe(exc))
        log.error("sending Stop to %s instead", self.ip)
        self._stop_arm()

    def clear_faults(self, wait_s: float | None = None) -> None:
        """ClearFaults, then wait until a frame taken after it shows no fault and the arm ready
        (ARMSTATE_SERVOING_READY), at most `wait_s` (ready_timeout_s): the arm refuses motions until then. Raises
        while the arm still reports a fault (a hardware e-stop still pressed, a joint fault) or is not ready."""
        wait_s = self.ready_timeout_s if wait_s is None else float(wait_s)
        ready = self.sdk.Common_pb2.ARMSTATE_SERVOING_READY
        self._ensure_tcp()
        self.base.ClearFaults(options=self._setup())
        cleared_at = self.clock()
        fault, state = "", None
        while True:
            with self._state_lock:
                s, state = self._latest, self._arm_state
            if s is not None and s.t_s > cleared_at:
                fault = s.arm_fault
                if not fault and state == ready:
                    log.info("ClearFaults: the arm at %s is ready", self.ip)
                    return
            if self.clock() - cleared_at > wait_s:
                break
            self._stop.wait(self.feedback_period_s)
        if fault:
            raise KortexError(f"the arm still reports a fault after ClearFaults: {fault}")
        raise KortexError(f"the arm is not ready {wait_s:.1f} s after ClearFaults (arm state "
                          f"{_enum_name(self.sdk.Common_pb2.ArmState, state)})")

    # -- speeds ----------------------------------------------------------------------------------------------
    def _send_speeds(self, speeds_rad_s) -> bool:
        """One SendJointSpeedsCommand (deg/s). Refused (False) once the deadman tripped: a stalled loop that
        wakes up must not start the arm again. A nonzero command (re)arms the deadman."""
        speeds = np.asarray(speeds_rad_s, dtype=float)
        cmd = self.sdk.Base_pb2.JointSpeeds()
        for i, v in enumerate(np.degrees(speeds)):
            js = cmd.joint_speeds.add()
            js.joint_identifier = i
            js.value = float(v)
            js.duration = 0  # not implemented by the arm: speeds persist until Stop
        with self._speed_lock:
            moving = bool(np.any(speeds != 0.0))
            if moving and self._dm_tripped:
                return False
            try:
                self.base.SendJointSpeedsCommand(cmd, options=self._control())
            except Exception as exc:
                self._call_failed(exc)
                raise
            self._dm_armed, self._dm_fed = moving, self.clock()
            self._control_failures = 0
        return True

    def _deadman_loop(self) -> None:
        # Wakes every deadman_s / 20 and trips at 0.9 deadman_s, so that the Stop goes out within deadman_s
        # of the last fresh command.
        while not self._stop.wait(self.deadman_s / 20):
            if self._dm_armed and self.clock() - self._dm_fed > 0.9 * self.deadman_s:
                self._trip_deadman()

    def _trip_deadman(self) -> None:
        log.error("deadman: no fresh joint speed command for %.0f ms; stopping the arm", self.deadman_s * 1000)
        self._stop_arm()
        with self._speed_lock:  # a command in flight has landed now; nothing new goes out after this
            self._dm_tripped = True
        self._stop_arm()

    def send_joint_target(self, q_rad) -> None:
        """Track q (7,) unwrapped rad with one proportional speed command, guarded by the deadman (the
        controller only streams to backends that do not execute trajectories; this is for direct use)."""
        q = self.read().q_rad
        cap = self.vmax * self.limits.velocity_scale
        if not self._send_speeds(np.clip(self.gain * (np.asarray(q_rad, float) - q), -cap, cap)):
            raise KortexError("the deadman tripped: speed commands are refused until the next motion")

    def send_gripper(self, opening_m: float) -> None:
        """Open the 2F-85 to opening_m (m between the fingers); refused when no such gripper is attached."""
        if not self.gripper_attached:
            raise ValueError(f"no gripper this backend drives is attached to the arm at {self.ip}")
        self._ensure_tcp()
        cmd = self.sdk.Base_pb2.GripperCommand()
        cmd.mode = self.sdk.Base_pb2.GRIPPER_POSITION
        finger = cmd.gripper.finger.add()
        finger.finger_identifier = 1
        finger.value = float(np.clip(1.0 - opening_m / self.stroke_m, 0.0, 1.0))  # 0 open … 1 closed
        self.base.SendGripperCommand(cmd, options=self._control())

    # -- trajectories ----------------------------------------------------------------------------------------
    def execute_trajectory(self, request: TrajectoryRequest, poll) -> TrajectoryOutcome:
        """See ArmBackend.execute_trajectory. Zero speeds and Stop after it, however it ends."""
        self._ensure_tcp()
        with self._speed_lock:
            self._dm_tripped = False  # a new motion: speed commands are allowed again
        try:
            if self.execution == "speeds":
                return self._execute_speeds(request, poll)
            return self._execute_precomputed(request, poll)
        finally:
            self._stop_arm()

    def _latest_q(self) -> np.ndarray:
        with self._state_lock:
            return self._latest.q_rad.copy()

    def _execute_speeds(self, request: TrajectoryRequest, poll) -> TrajectoryOutcome:
        traj, cap = request.trajectory, np.asarray(request.velocity_cap_rad_s, dtype=float)
        period, tol = request.period_s, self.limits.position_tolerance_rad
        duration = traj.duration_s
        t0 = self.clock()
        ticks = 0
        while True:
            t = self.clock() - t0
            reason = poll(min(t, duration))
            ticks += 1
            if reason:
                return TrajectoryOutcome(False, reason, ticks)
            if self._dm_tripped:
                return TrajectoryOutcome(False, f"deadman: no fresh speed command for more than "
                                                f"{self.deadman_s * 1000:.0f} ms", ticks)
            q = self._latest_q()
            ref = traj.sample(t)
            err = ref - q
            if np.abs(err).max() > tol:
                j = int(np.argmax(np.abs(err)))
                return TrajectoryOutcome(False, f"joint {j + 1} is {abs(err[j]):.3f} rad from its plan "
                                                f"(tolerance {tol})", ticks)
            if t >= duration:
                if np.abs(err).max() <= self.goal_tolerance_rad:
                    return TrajectoryOutcome(True, "done", ticks)
                if t > duration + self.settle_s:
                    return TrajectoryOutcome(False, f"did not settle within {self.settle_s} s of the end "
                                                    f"({np.abs(err).max():.3f} rad off)", ticks)
            v = np.clip(velocity_at(traj, t) + self.gain * err, -cap, cap)
            if not self._send_speeds(v):
                return TrajectoryOutcome(False, f"deadman: no fresh speed command for more than "
                                                f"{self.deadman_s * 1000:.0f} ms", ticks)
            self._stop.wait(max(0.0, t0 + ticks * period - self.clock()))

    def _build_precomputed(self, request: TrajectoryRequest):
        """The arm's message for the checked trajectory, resampled at 1 ms and in degrees, its first sample in
        ±180°, and its sample count; None when it does not move (the arm would refuse it: JOINT_NO_MOTION).
        Refused (TrajectoryRejected, nothing sent) when what would be sent breaks what the arm or the request
        allows: more than 30 000 samples; positions outside the joint limits; speeds above the commanded cap
        (+5 %) or the 50°/s of pre-computed trajectories; accelerations above Kinova's hard limits × the
        velocity scale; a curve more than 1 mrad from the checked one. The checks read the float32 values the
        message carries, as the arm reads them."""
        traj = request.trajectory
        t = np.asarray(traj.times_s, dtype=float)
        n = precomputed_samples(t[-1] - t[0])
        if n > PRECOMPUTED_MAX_POINTS:
            raise TrajectoryRejected(
                f"trajectory lasts {t[-1] - t[0]:.3f} s: {n} samples of 1 ms, and the arm plays at most "
                f"{PRECOMPUTED_MAX_POINTS} ({(PRECOMPUTED_MAX_POINTS - 1) * PRECOMPUTED_STEP_S:.3f} s; set "
                f"limits.max_motion_duration_s below 30)")
        grid, pos, vel, acc = resample(traj, PRECOMPUTED_STEP_S)
        if np.abs(pos - pos[0]).max() <= NO_MOTION_RAD:
            return None
        linear = np.stack([np.interp(grid, t - t[0], traj.q_rad[:, j]) for j in range(traj.q_rad.shape[1])],
                          axis=1)
        if np.abs(pos - linear).max() > 1e-3:
            raise TrajectoryRejected("the resampled trajectory strays more than 1 mrad from the checked one")
        # What goes on the wire: float32, degrees. Sample k at k ms, computed in float32 (exactly the float32 a
        # firmware gets for k ms, whatever the trajectory's length).
        deg = np.degrees(pos - hardware_offsets(pos[0])).astype(np.float32)
        vdeg, adeg = np.degrees(vel).astype(np.float32), np.degrees(acc).astype(np.float32)
        times = np.arange(n).astype(np.float32) / np.float32(1000.0)
        self._check_sent(request, deg, vdeg, adeg)
        base_pb2 = self.sdk.Base_pb2
        msg = base_pb2.PreComputedJointTrajectory()
        msg.mode = base_pb2.TRAJECTORY_CONTINUITY_MODE_POSITION
        for k in range(n):
            e = msg.trajectory_elements.add()
            e.joint_angles.extend(deg[k].tolist())
            e.joint_speeds.extend(vdeg[k].tolist())
            e.joint_accelerations.extend(adeg[k].tolist())
            e.time_from_start = float(times[k])
        return msg, n

    def _check_sent(self, request: TrajectoryRequest, deg, vdeg, adeg) -> None:
        """Positions (deg), speeds (deg/s) and accelerations (deg/s²) as sent, (N, 7) float32 each, against
        the joint limits, the commanded velocity cap, the pre-computed speed limit and the acceleration
        limits (see `_build_precomputed`). A refusal names the worst sample."""
        def worst(values, limit):
            """(joint, value) of the largest values / limit, or None when every value is within its limit."""
            ratio = values / limit
            k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            return (int(j), float(values[k, j])) if ratio[k, j] > 1.0 else None

        for j, lim in enumerate(gen3.POSITION_LIMITS_RAD):
            if lim is not None and np.abs(deg[:, j]).max() > np.degrees(lim):
                raise TrajectoryRejected(f"resampled, joint {j + 1} would reach {np.abs(deg[:, j]).max():.2f}°, "
                                         f"beyond its limit ±{np.degrees(lim):.2f}°")
        # The speeds the message states, and the speeds of its angles (1 ms apart).
        speed = np.abs(vdeg.astype(float))
        if len(deg) > 1:
            moved = np.abs(np.diff(deg.astype(float), axis=0)) / PRECOMPUTED_STEP_S
            speed = np.maximum(speed, np.vstack([moved, np.zeros((1, deg.shape[1]))]))
        cap = np.degrees(np.asarray(request.velocity_cap_rad_s, dtype=float))
        over = worst(speed, cap * 1.05 + 1e-4)
        if over:
            j, v = over
            raise TrajectoryRejected(f"resampled, joint {j + 1} would move at {np.radians(v):.3f} rad/s, above the "
                                     f"commanded cap {np.radians(cap[j]):.3f}")
        over = worst(speed, np.full(speed.shape[1], PRECOMPUTED_SPEED_LIMIT_DEG_S))
        if over:
            j, v = over
            raise TrajectoryRejected(
                f"joint {j + 1} would move at {v:.1f}°/s, above the {PRECOMPUTED_SPEED_LIMIT_DEG_S:.0f}°/s the arm "
                f"takes in a pre-computed trajectory (lower the speed scale, or limits.velocity_scale to "
                f"{gen3.PRECOMPUTED_SPEED_LIMIT_RAD_S / self.vmax.max():.2f} or less)")
        over = worst(np.abs(adeg.astype(float)), np.degrees(self.amax))
        if over:
            j, a = over
            raise TrajectoryRejected(
                f"resampled at 1 ms, joint {j + 1} would accelerate at {np.radians(a):.2f} rad/s², above "
                f"{self.amax[j]:.2f} (Kinova's hard limit {gen3.ACCELERATION_LIMITS_RAD_S2[j]:.2f} × "
                f"limits.velocity_scale {self.limits.velocity_scale:.2f}; lower limits.acceleration_rad_s2)")

    def _on_action(self, notification) -> None:
        with self._notes_lock:
            self._notes.append((self.clock(), notification))
        self._note_event.set()

    def _take_notes(self) -> list:
        with self._notes_lock:
            notes, self._notes = self._notes, []
            self._note_event.clear()
        return notes

    def _trajectory_notes(self) -> list:
        play = self.sdk.Base_pb2.PLAY_PRE_COMPUTED_TRAJECTORY
        return [(at, n) for at, n in self._take_notes() if n.handle.action_type == play]

    def _unsubscribe(self) -> None:
        handle, self._notif_handle = self._notif_handle, None
        if handle is not None:
            try:
                self.base.Unsubscribe(handle, options=self._control())
            except Exception as exc:
                log.warning("unsubscribing the action notifications: %s", _describe(exc))

    def _error_report(self) -> tuple[str, set]:
        """The arm's trajectory error report: its text, and the error types in it."""
        try:
            report = self.base.GetTrajectoryErrorReport(options=self._setup())
        except Exception as exc:
            return f"(no error report: {_describe(exc)})", set()
        out, types = [], set()
        for e in report.trajectory_error_elements:
            types.add(int(e.error_type))
            out.append(f"{_enum_name(self.sdk.Base_pb2.TrajectoryErrorType, e.error_type)} on joint {e.index + 1}:"
                       f" {e.error_value:g} not in [{e.min_value:g}, {e.max_value:g}]"
                       + (f" ({e.message})" if e.message else ""))
        return "; ".join(out) or "(empty error report)", types

    def _at_goal(self, traj, ticks: int, what: str) -> TrajectoryOutcome:
        """A trajectory the arm has no motion for: done when the arm is at its goal already."""
        err = float(np.abs(self._latest_q() - traj.q_rad[-1]).max())
        if err <= self.goal_tolerance_rad:
            return TrajectoryOutcome(True, "done", ticks)
        return TrajectoryOutcome(False, f"{what}, but the arm is {err:.3f} rad from its goal", ticks)

    def _watch_for_late_start(self, why: str) -> None:
        """After a motion was abandoned before its ACTION_START (`why`): Stop, then listen, since the arm does
        not cancel a trajectory it is still validating and may start it afterwards. Another Stop on a late
        ACTION_START; done on an abort or an end, or `late_start_s` after the stop."""
        base_pb2 = self.sdk.Base_pb2
        self._stop_arm()
        deadline = self.clock() + self.late_start_s
        started = False
        while True:
            for _, note in self._trajectory_notes():
                ev = note.action_event
                if ev == base_pb2.ACTION_START:
                    log.warning("the arm started the trajectory after it was stopped (%s); stopping it again", why)
                    self._stop_arm()
                    started = True
                elif ev in (base_pb2.ACTION_ABORT, base_pb2.ACTION_PREPROCESS_ABORT, base_pb2.ACTION_END):
                    return
            if self.clock() > deadline:
                log.error("%s within %.1f s of stopping a trajectory before its start (%s): it may still be "
                          "playing", "no ACTION_ABORT" if started else "neither ACTION_START nor an abort",
                          self.late_start_s, why)
                return
            self._note_event.wait(min(0.01, self.late_start_s))

    def _execute_precomputed(self, request: TrajectoryRequest, poll) -> TrajectoryOutcome:
        base_pb2 = self.sdk.Base_pb2
        traj = request.trajectory
        built = self._build_precomputed(request)
        if built is None:  # the arm would refuse it (JOINT_NO_MOTION): nothing to send
            reason = poll(None)
            return TrajectoryOutcome(False, reason, 1) if reason else self._at_goal(traj, 1, "nothing to move")
        msg, n = built
        self._take_notes()
        started_at = None
        ended = False
        ticks = 0
        try:
            # The upload grows with the trajectory: 30 000 samples take far longer than a control call.
            self.base.PlayPreComputedJointTrajectory(msg, options=self._options(self.setup_timeout_ms + n // 10))
        except Exception as exc:
            if not isinstance(exc, self.sdk.KServerException):  # it may have arrived, its answer not
                self._watch_for_late_start(f"the upload failed: {type(exc).__name__}")
            raise
        uploaded_at = self.clock()  # the start timeout counts from here: the upload itself takes its time
        while not ended:
            for at, note in self._trajectory_notes():
                ev = note.action_event
                if ev == base_pb2.ACTION_PREPROCESS_ABORT:
                    text, types = self._error_report()
                    if base_pb2.TRAJECTORY_ERROR_TYPE_JOINT_NO_MOTION in types:
                        return self._at_goal(traj, ticks, f"the arm found no motion in the trajectory ({text})")
                    return TrajectoryOutcome(False, f"the arm rejected the trajectory: {text}", ticks)
                if ev == base_pb2.ACTION_ABORT:
                    detail = _enum_name(self.sdk.Errors_pb2.SubErrorCodes, note.abort_details)
                    return TrajectoryOutcome(False, f"the arm aborted the trajectory ({detail})", ticks)
                if ev == base_pb2.ACTION_START and started_at is None:
                    started_at = at
                if ev == base_pb2.ACTION_END:
                    ended = True
            if ended:
                break
            now = self.clock()
            t = None if started_at is None else now - started_at
            reason = poll(t)
            ticks += 1
            if not reason and started_at is None and now - uploaded_at > self.start_timeout_s:
                reason = f"the arm did not start the trajectory within {self.start_timeout_s} s"
            if reason:
                if started_at is None:
                    self._watch_for_late_start(reason)
                return TrajectoryOutcome(False, reason, ticks)
            if t is not None and t > traj.duration_s + self.end_margin_s:
                return TrajectoryOutcome(False, f"no ACTION_END within {self.end_margin_s} s of the trajectory's "
                                                f"{traj.duration_s:.2f} s", ticks)
            self._note_event.wait(request.period_s)
        # The arm says it is done: it must be where the plan ends (the feedback may lag a frame or two).
        goal = traj.q_rad[-1]
        deadline = self.clock() + max(0.1, 10 * self.feedback_period_s)
        while True:
            err = float(np.abs(self._latest_q() - goal).max())
            if err <= self.goal_tolerance_rad:
                return TrajectoryOutcome(True, "done", ticks)
            if self.clock() > deadline:
                return TrajectoryOutcome(False, f"the trajectory ended {err:.3f} rad from its goal", ticks)
            time.sleep(self.feedback_period_s)

    # -- closing ---------------------------------------------------------------------------------------------
    def _shutdown(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=max(0.5, 4 * self.control_timeout_ms / 1000))
        if self._tcp.session is not None:
            self._stop_arm()
            self._unsubscribe()
        links = (self._tcp, self._estop_link, self._udp)
        opts = self._options(min(self.setup_timeout_ms, 1000, 1000 * self.close_timeout_s / (len(links) + 1)))
        for link in links:
            try:
                link.close(opts)
            except Exception:
                log.exception("closing the Kortex %s link", link.name)

    def close(self) -> None:
        """Zero speeds and Stop, then the sessions and transports; bounded by close_timeout_s even when a
        call hangs or Stop fails (the arm's connection-inactivity timeout stops it then)."""
        if self._closed:
            return
        self._closed = True
        worker = threading.Thread(target=self._shutdown, name="kortex-close", daemon=True)
        worker.start()
        worker.join(self.close_timeout_s)
        if worker.is_alive():
            log.error("closing the Kortex links to %s took more than %.1f s; abandoning them", self.ip,
                      self.close_timeout_s)

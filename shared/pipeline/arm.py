"""The arm stage: commands → commands (planner, users) → age check → safety layer → arm.

Commands arrive on `arm_command`: joint goals, TCP goals in the arm base frame (Kinova's convention), gripper,
stop and e-stop. Stale, future-stamped or excess commands are dropped and counted. Every motion becomes a
checked trajectory from the measured configuration, streamed as joint targets on `joint_target` for the sim
(or sent to the Kortex API with backend type kortex). Refusals and drops go to the errors key, e-stop events
to the safety key with their source. Commands run in this service's control thread, never in a Zenoh
callback; the e-stop is the exception: engaging it reaches the backend's emergency stop (Kortex
ApplyEmergencyStop) inside the callback that received it. A fault the arm reports latches the e-stop and goes
to the errors key, as does feedback older than the backend allows. The e-stop is cleared only through the
operator's Unix socket on this host (`d3f arm clear-estop`), which also clears the arm's faults. An exception
escaping a backend call in the control loop stops the arm and is reported; the loop keeps serving.
"""


from __future__ import annotations

import dataclasses
import logging
import threading
import time
from pathlib import Path

import numpy as np

from shared.drivers.arm import make_backend
from shared.robot.backend import ArmBackend, MeasuredState
from shared.robot.controller import ArmController
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import ArmCommand, ArmState, SafetyEvent
from shared.robot import description as gen3
from shared.robot.commands import CommandInbox
from shared.robot.kinematics import Gen3Kinematics
from shared.robot.mount import ArmMount
from shared.robot.operator import OperatorServer, default_socket_path
from shared.robot.safety import SafetyError, SafetyLimits
from shared.robot.trajectory import PlanningError

log = logging.getLogger("d3f.arm")


@dataclasses.dataclass
class ArmServiceConfig:
    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    arm_id: str = "gen3"
    backend: dict = dataclasses.field(default_factory=lambda: {"type": "sim"})  # sim, or kortex and its settings
    # The calibrated arm mount: base_link in the world, position (m) and roll-pitch-yaw (rad).
    base_xyz_m: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_XYZ_M))
    base_rpy_rad: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_RPY_RAD))
    rate_hz: float = 100.0  # control period of the command loop and the state it publishes
    speed_scale: float = 0.5  # fraction of the joint speed limits a motion may use at most
    max_command_age_s: float = 0.2  # older commands are dropped, never executed late
    future_tolerance_s: float = 0.05  # commands stamped further ahead than this (a wrong clock) are dropped
    command_queue: int = 8  # commands waiting behind the motion in progress; more are dropped
    operator_socket: str = ""  # the operator's local channel; "" = default_socket_path(rig, arm_id)
    limits: dict = dataclasses.field(default_factory=dict)  # SafetyLimits fields
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        known = {f.name for f in dataclasses.fields(SafetyLimits)}
        unknown = set(self.limits) - known
        if unknown:
            raise ValueError(f"limits: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        SafetyLimits(**self.limits).validate()
        ArmMount(self.base_xyz_m, self.base_rpy_rad)  # raises on a malformed mount
        if not 0 < self.speed_scale <= 1:
            raise ValueError(f"speed_scale must be in (0, 1], got {self.speed_scale}")
        if not 1 <= self.rate_hz <= 1000:
            raise ValueError(f"rate_hz must be in [1, 1000], got {self.rate_hz}")
        if not (self.max_command_age_s > 0 and self.future_tolerance_s >= 0 and self.command_queue >= 1):
            raise ValueError("max_command_age_s must be > 0, future_tolerance_s ≥ 0, command_queue ≥ 1")

    def socket_path(self) -> Path:
        return Path(self.operator_socket) if self.operator_socket else default_socket_path(self.rig, self.arm_id)


class StartupEstops:
    """E-stops that arrive while the arm stage is still starting (its backend not yet answering): collected
    here from the moment the session exists, and engaged the moment the stage does (`hand_over`), so an
    e-stop is never lost to a slow start."""

    def __init__(self, bus: Bus, cfg: "ArmServiceConfig"):
        self._lock = threading.Lock()
        self._pending: list[tuple[str, ArmCommand]] = []
        self._subs = [bus.subscribe(k, self._on, expected=ArmCommand)
                      for k in (keys.arm_estop(cfg.rig, cfg.arm_id), keys.arm_command(cfg.rig, cfg.arm_id))]

    def _on(self, key, cmd: ArmCommand) -> None:
        if cmd.kind == "estop":
            with self._lock:
                self._pending.append((key, cmd))

    def hand_over(self, service: "ArmService") -> int:
        """Stop collecting and engage every e-stop collected (the stage's own subscriptions now take them);
        returns how many there were."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        with self._lock:
            pending, self._pending = self._pending, []
        for key, cmd in pending:
            service._on_command(key, cmd)
        return len(pending)


def _sender(cmd: ArmCommand) -> str:
    return f"bus: {cmd.source or 'unnamed sender'} (rig {cmd.rig}, seq {cmd.seq})"


class ArmService:
    """The arm process: bus commands → age check → safety layer (controller) → backend; state and safety
    events out; the operator's socket for clearing the e-stop. `run` is its control loop."""

    def __init__(self, cfg: ArmServiceConfig, bus: Bus, backend: ArmBackend | None = None,
                 stopping: threading.Event | None = None):
        self.cfg, self.bus = cfg, bus
        self.stopping = stopping or threading.Event()  # the process is shutting down: end motions now
        self.mount = ArmMount(cfg.base_xyz_m, cfg.base_rpy_rad)
        self.kin = Gen3Kinematics(mount=self.mount)
        self.backend = backend if backend is not None else make_backend(cfg.backend, bus, cfg)
        self.ctl = ArmController(self.backend, self.kin, SafetyLimits(**cfg.limits))
        self.inbox = CommandInbox(cfg.max_command_age_s, cfg.command_queue, cfg.future_tolerance_s)
        self.urgent = threading.Event()  # a stop or e-stop: interrupts the motion at its next tick
        self.executed = 0
        self._state_seq = self._event_seq = 0
        self._last_drop_report = 0.0
        self._last_stale_report = 0.0
        self._reported_arm_fault = ""
        self._last_finite_q = np.zeros(7)  # see publish_state
        self.command_key = keys.arm_command(cfg.rig, cfg.arm_id)
        self.ctl.estop.listeners.append(self._on_estop_event)
        bus.subscribe(keys.arm_estop(cfg.rig, cfg.arm_id), self._on_estop_request, expected=ArmCommand)
        bus.subscribe(self.command_key, self._on_command, expected=ArmCommand)
        self.operator = OperatorServer(cfg.socket_path(), self._on_operator)

    # -- inputs (bus and operator threads) ------------------------------------------------------------------
    def _on_command(self, key, cmd: ArmCommand) -> None:
        misaddressed = cmd.arm_id != self.cfg.arm_id or cmd.rig != self.cfg.rig
        if cmd.kind == "estop":  # open to every client, whatever its stamp or address: an e-stop fails safe
            if misaddressed:
                self.bus.report_error(key, f"estop addressed to rig {cmd.rig!r} arm {cmd.arm_id!r} arrived on "
                                           f"{key}: engaged anyway")
            self.ctl.engage_estop("commanded", _sender(cmd))
            self.urgent.set()
            self.inbox.flush()
            return
        if misaddressed:
            self.bus.report_error(key, f"{cmd.kind} refused: addressed to rig {cmd.rig!r} arm {cmd.arm_id!r}, "
                                       f"this is rig {self.cfg.rig!r} arm {self.cfg.arm_id!r}")
            return
        if cmd.kind == "stop":
            self.urgent.set()
            self.inbox.flush()  # a stop cancels what was waiting too
            return
        self.inbox.put(cmd)

    def _on_estop_request(self, key, cmd: ArmCommand) -> None:
        """The e-stop key takes e-stops only: it is open to every identity, so nothing else may pass it."""
        if cmd.kind != "estop":
            self.bus.report_error(key, f"{cmd.kind} refused: only estop is accepted on {key} (from {_sender(cmd)})")
            return
        self._on_command(key, cmd)

    def _on_operator(self, command: str, source: str) -> dict:
        estop = self.ctl.estop
        if command == "status":
            return {"ok": True, "message": "e-stop engaged" if estop.engaged else "armed", "estop": estop.engaged,
                    "reason": estop.reason, "trusted": self.ctl.trusted}
        if command == "estop":
            self.ctl.engage_estop("operator", source)
            self.urgent.set()
            self.inbox.flush()
            return {"ok": True, "message": "e-stop engaged"}
        if not estop.engaged:
            return {"ok": False, "message": "the e-stop is not engaged"}
        was = estop.reason
        self.inbox.flush()  # commands sent while stopped never run after the clear
        try:
            self.ctl.clear_estop(source)
        except Exception as exc:  # the arm still reports a fault, or its link is down: stay latched
            log.error("e-stop not cleared: %s", exc)
            return {"ok": False, "message": f"e-stop not cleared: {exc}"}
        return {"ok": True, "message": f"e-stop cleared (was: {was}); the arm did not move and plans its next "
                                       f"motion from the measured configuration"}

    def _on_estop_event(self, ev) -> None:
        what = "estop_engaged" if ev.engaged else "estop_cleared"
        (log.error if ev.engaged else log.warning)("%s by %s: %s", what, ev.source, ev.reason)
        self._event_seq += 1
        try:
            self.bus.publish(keys.arm_safety(self.cfg.rig, self.cfg.arm_id),
                             SafetyEvent(rig=self.cfg.rig, seq=self._event_seq, stamp_ns=ev.stamp_ns,
                                         arm_id=self.cfg.arm_id, event=what, source=ev.source[:200],
                                         reason=ev.reason[:2000]))
        except Exception:
            log.exception("could not publish the safety event")
        if ev.engaged and ev.source == "state monitor":
            self.bus.report_error(keys.hardware_state(self.cfg.rig, self.cfg.arm_id),
                                  f"measured state not trusted, e-stop latched: {ev.reason}")
        if ev.engaged and ev.source == "arm":
            self._reported_arm_fault = self.ctl.arm_fault
            self.bus.report_error(keys.hardware_state(self.cfg.rig, self.cfg.arm_id),
                                  f"fault reported by the arm, e-stop latched: {ev.reason}")

    # -- control thread -------------------------------------------------------------------------------------
    def _interrupt(self):
        if self.stopping.is_set():
            return "the arm service is stopping"
        return "stop commanded" if self.urgent.is_set() else None

    def handle(self, cmd: ArmCommand) -> None:
        """Carry out one fresh command; raises SafetyError / PlanningError / ValueError when refused."""
        scale = self.cfg.speed_scale * cmd.max_velocity_scale
        stale_after = getattr(self.backend, "stale_after_s", float("inf"))
        age = self.ctl.measure().age_s  # through the controller: its checks see every reading
        if age > stale_after:  # planning from an old state would stream targets for a state timeout first
            raise SafetyError(f"arm feedback is {age * 1000:.0f} ms old (more than {stale_after * 1000:.0f} ms): "
                              f"holding, no motion starts from a stale state")
        if cmd.kind == "gripper":
            self.ctl.command_gripper(cmd.gripper_opening_m)
            return
        if cmd.kind == "joint_position":
            rep = self.ctl.move_joints(cmd.joint_positions, scale, self._interrupt, self.publish_state)
        elif cmd.kind == "cartesian_pose":
            rep = self.ctl.move_tcp(self.mount.to_world(cmd.pose), scale, self._interrupt, self.publish_state)
        else:
            raise ValueError(f"{cmd.kind} is not a motion command")
        self.executed += 1
        if not rep.completed:  # a sender waiting for this motion must not take it as done
            self.bus.report_error(self.command_key, f"{cmd.kind} interrupted ({_sender(cmd)}): {rep.reason}")

    def publish_state(self, s) -> None:
        ctl = self.ctl
        mode = "fault" if not ctl.trusted else "estop" if ctl.estop.engaged else "moving" if ctl.moving else "ready"
        known = bool(np.isfinite(s.gripper_opening_m))
        q, dq = np.asarray(s.q_rad, float), np.asarray(s.dq_rad_s, float)
        # A reading that is not finite (the state monitor faulted it) is published as the fault it is, with the
        # last finite configuration and trusted False, rather than failing to publish (and reporting) every tick.
        if np.isfinite(q).all():
            self._last_finite_q = q
        else:
            q = self._last_finite_q
        dq = np.where(np.isfinite(dq), dq, 0.0)
        self._state_seq += 1
        self.bus.publish(keys.arm_state(self.cfg.rig, self.cfg.arm_id),
                         ArmState(rig=self.cfg.rig, seq=self._state_seq, stamp_ns=time.time_ns(),
                                  arm_id=self.cfg.arm_id, mode=mode, estop=ctl.estop.engaged, trusted=ctl.trusted,
                                  gripper_known=known,
                                  gripper_opening_m=float(np.clip(s.gripper_opening_m, 0, gen3.GRIPPER_STROKE_M))
                                  if known else 0.0,
                                  commands_executed=self.executed, commands_dropped=self.inbox.total.total,
                                  joint_positions=q, joint_velocities=dq, tcp_pose=self.kin.fk_base(q)))

    def _report_drops(self) -> None:
        now = time.monotonic()
        if now - self._last_drop_report < 1.0:
            return
        drops = self.inbox.unreported()
        if drops is None:
            return
        self._last_drop_report = now
        self.bus.report_error(self.command_key,
                              f"dropped {drops.total} arm commands (stale: {drops.stale} older than "
                              f"{self.cfg.max_command_age_s} s, future-stamped: {drops.future}, queue full: "
                              f"{drops.full}, cancelled by stop/e-stop: {drops.flushed}); "
                              f"{self.inbox.total.total} in all")

    def _report_arm(self, s: MeasuredState) -> None:
        """Arm faults the e-stop did not already report (it was engaged before), and stale feedback."""
        fault = self.ctl.arm_fault
        if fault and fault != self._reported_arm_fault:
            self.bus.report_error(keys.hardware_state(self.cfg.rig, self.cfg.arm_id),
                                  f"fault reported by the arm: {fault}")
        self._reported_arm_fault = fault
        stale_after = getattr(self.backend, "stale_after_s", float("inf"))
        now = time.monotonic()
        if s.age_s > stale_after and now - self._last_stale_report >= 1.0:
            self._last_stale_report = now
            self.bus.report_error(keys.hardware_state(self.cfg.rig, self.cfg.arm_id),
                                  f"arm feedback is {s.age_s * 1000:.0f} ms old (more than "
                                  f"{stale_after * 1000:.0f} ms): is the link to the arm down?")

    def _halt_after(self, what: str, exc: Exception) -> None:
        """An exception escaped a backend call: stop the arm (a checked hold, else the backend's plain halt),
        report it, keep serving."""
        log.exception("%s failed", what)
        self.bus.report_error(self.command_key, f"{what} failed: {type(exc).__name__}: {exc}")
        self.ctl.stop_or_halt(f"{what} failed")

    def step(self) -> None:
        """One control period: a pending stop, then at most one command, then the state. Nothing a backend
        raises leaves this method: the arm is stopped and the failure reported instead."""
        try:
            if self.urgent.is_set():
                self.urgent.clear()
                self.ctl.stop("stop commanded")
        except Exception as exc:
            self._halt_after("stop", exc)
        cmd = self.inbox.take(timeout_s=1.0 / self.cfg.rate_hz)
        if cmd is not None:
            try:
                self.ctl.estop.check()
                self.handle(cmd)
            except (SafetyError, PlanningError, ValueError) as exc:
                self.bus.report_error(self.command_key, f"{cmd.kind} refused: {exc}")
            except Exception as exc:  # a backend failure: stop the arm, report, keep serving
                self._halt_after(cmd.kind, exc)
        try:
            s = self.ctl.tick()
            self.publish_state(s)
            self._report_arm(s)
        except Exception as exc:
            self._halt_after("state update", exc)
            time.sleep(1.0 / self.cfg.rate_hz)  # a dead link must not spin the loop
        self._report_drops()

    def close(self) -> None:
        """Stop the arm (a checked hold, else the backend's halt: a dead link must not keep the service from
        closing its backend), then close the backend."""
        self.operator.close()
        try:
            self.ctl.stop_or_halt("service stopping")
        finally:
            self.backend.close()



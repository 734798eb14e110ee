"""Arm service: config → session → commands (planner, users) → safety layer → joint targets → arm.

Commands arrive on `arm_command`; joint targets leave on `joint_target` for the sim (or go to the Kortex
API directly with backend type kortex). Every refusal is published on the errors key with its reason.
Commands run in this service's worker thread, never in a Zenoh callback.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time

import numpy as np

from services.arm.backends import BACKENDS, ArmBackend, MeasuredState
from services.arm.controller import ArmController
from services.common import Heartbeats, service_main
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import ArmCommand, ArmState
from shared.robot.kinematics import Gen3Kinematics
from shared.robot.safety import SafetyError, SafetyLimits
from shared.robot.trajectory import PlanningError, cartesian_line, joint_move

log = logging.getLogger("d3f.arm")


@dataclasses.dataclass
class ArmServiceConfig:
    rig: str = "default"
    arm_id: str = "gen3"
    backend: dict = dataclasses.field(default_factory=lambda: {"type": "sim"})
    base_xyz_m: list = dataclasses.field(default_factory=lambda: [-0.55, 0.0, 0.0])  # arm base in the world
    rate_hz: float = 100.0
    speed_scale: float = 0.5
    limits: dict = dataclasses.field(default_factory=dict)  # SafetyLimits fields
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        known = {f.name for f in dataclasses.fields(SafetyLimits)}
        unknown = set(self.limits) - known
        if unknown:
            raise ValueError(f"limits: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        if len(self.base_xyz_m) != 3:
            raise ValueError("base_xyz_m must be [x, y, z] in metres")
        if not 0 < self.speed_scale <= 1:
            raise ValueError(f"speed_scale must be in (0, 1], got {self.speed_scale}")


class BusSimArm(ArmBackend):
    """The sim service's arm, over the bus: targets out on joint_target, state in from hardware_state."""

    def __init__(self, bus: Bus, rig: str, arm_id: str, wait_s: float = 10.0):
        self.bus, self.rig, self.arm_id = bus, rig, arm_id
        self._state: ArmState | None = None
        self._cond = threading.Condition()
        bus.subscribe(keys.hardware_state(rig, arm_id), self._on_state, expected=ArmState)
        with self._cond:
            if not self._cond.wait_for(lambda: self._state is not None, timeout=wait_s):
                raise RuntimeError(f"no arm state on {keys.hardware_state(rig, arm_id)} within {wait_s} s: "
                                   f"is the sim service running?")
        self._seq = 0

    def _on_state(self, key, msg: ArmState):
        with self._cond:
            self._state = msg
            self._cond.notify_all()

    def read(self) -> MeasuredState:
        with self._cond:
            s = self._state
        return MeasuredState(np.array(s.joint_positions), np.array(s.joint_velocities), s.gripper_opening_m)

    def _send(self, **kw):
        self._seq += 1
        self.bus.publish(keys.joint_target(self.rig, self.arm_id),
                         ArmCommand(rig=self.rig, seq=self._seq, stamp_ns=time.time_ns(), arm_id=self.arm_id, **kw))

    def send_joint_target(self, q_rad) -> None:
        self._send(kind="joint_position", joint_positions=np.asarray(q_rad, dtype=np.float64))

    def send_gripper(self, opening_m: float) -> None:
        self._send(kind="gripper", gripper_opening_m=float(opening_m))


def make_backend(spec: dict, bus: Bus, cfg: ArmServiceConfig) -> ArmBackend:
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind == "sim":
        return BusSimArm(bus, cfg.rig, cfg.arm_id, **spec)
    if kind in BACKENDS:
        return BACKENDS[kind](**spec)
    raise ValueError(f"arm backend type {kind!r} unknown; available: sim, {', '.join(BACKENDS)}")


def handle_command(ctl: ArmController, kin, cmd: ArmCommand, state: dict, speed_scale: float, stop_flag) -> None:
    """Carry out one command; raises SafetyError / PlanningError (reported by the caller)."""
    if cmd.kind == "estop":
        ctl.engage_estop(f"commanded by {cmd.rig}")
    elif cmd.kind == "clear_estop":
        ctl.clear_estop()
    elif cmd.kind == "stop":
        ctl.stop()
    elif cmd.kind == "gripper":
        ctl.command_gripper(cmd.gripper_opening_m)
    elif cmd.kind == "joint_position":
        now = time.monotonic()
        dt = now - state.get("last_stream", now - 0.01)
        state["last_stream"] = now
        ctl.command_joint_position(cmd.joint_positions, max(dt, 1e-3))
    elif cmd.kind == "cartesian_pose":
        ctl.safety.check_pose(cmd.pose)
        q = ctl.backend.read().q_rad
        scale = speed_scale * cmd.max_velocity_scale
        try:
            traj = cartesian_line(kin, q, cmd.pose, speed_scale=scale)
        except PlanningError:
            res = kin.ik(cmd.pose, q)
            if not res.success:
                raise PlanningError(f"pose unreachable: {res.message}") from None
            traj = joint_move(q, res.q, kin.velocity_limits, 2 * kin.velocity_limits, speed_scale=scale)
        rep = ctl.execute(traj, interrupt=lambda: "stopped" if stop_flag.is_set() else None)
        if not rep.completed:
            log.warning("motion interrupted: %s", rep.reason)


def run(cfg: ArmServiceConfig, stop: threading.Event, bus: Bus | None = None) -> None:
    own_bus = bus is None
    bus = bus or Bus(cfg.bus, cfg.rig, "arm")
    base = np.eye(4)
    base[:3, 3] = cfg.base_xyz_m
    kin = Gen3Kinematics(base_to_world=base)
    backend = make_backend(cfg.backend, bus, cfg)
    limits = SafetyLimits(**cfg.limits)
    limits.base_xy_m = tuple(cfg.base_xyz_m[:2])
    ctl = ArmController(backend, kin, limits)
    commands: queue.Queue = queue.Queue(maxsize=256)
    urgent = threading.Event()

    def on_command(key, cmd: ArmCommand):
        if cmd.arm_id != cfg.arm_id:
            return
        if cmd.kind in ("estop", "stop"):
            urgent.set()  # interrupts a running motion at its next tick
            if cmd.kind == "estop":
                ctl.estop.engage("commanded")
        try:
            commands.put_nowait(cmd)
        except queue.Full:
            bus.report_error(key, "arm command queue full; command dropped")

    bus.subscribe(keys.arm_command(cfg.rig, cfg.arm_id), on_command, expected=ArmCommand)
    beats = Heartbeats(bus, "arm", status=lambda: "estop" if ctl.estop.engaged else "ok")
    stream_state: dict = {}
    seq = 0
    try:
        while not stop.is_set():
            try:
                cmd = commands.get(timeout=1.0 / cfg.rate_hz)
                if cmd.kind not in ("estop", "stop"):
                    urgent.clear()
                try:
                    handle_command(ctl, kin, cmd, stream_state, cfg.speed_scale, urgent)
                except (SafetyError, PlanningError, ValueError) as exc:
                    bus.report_error(keys.arm_command(cfg.rig, cfg.arm_id), f"{cmd.kind} refused: {exc}")
            except queue.Empty:
                pass
            ctl.tick()
            s = backend.read()
            seq += 1
            bus.publish(keys.arm_state(cfg.rig, cfg.arm_id),
                        ArmState(rig=cfg.rig, seq=seq, stamp_ns=time.time_ns(), arm_id=cfg.arm_id,
                                 mode="estop" if ctl.estop.engaged else "ready", estop=ctl.estop.engaged,
                                 gripper_opening_m=s.gripper_opening_m, joint_positions=s.q_rad,
                                 joint_velocities=s.dq_rad_s, flange_pose=kin.fk(s.q_rad, "end_effector_link")))
    finally:
        beats.stop()
        backend.close()
        if own_bus:
            bus.close()


def main(argv: list[str] | None = None) -> int:
    return service_main("arm", ArmServiceConfig, run, argv)

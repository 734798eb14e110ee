"""Arm backends, registered by config `type`: `sim` drives the sim service's arm over the bus (targets on
joint_target, state from hardware_state), `sim_world` an in-process MuJoCo world, `kortex` a real Gen3
through Kinova's kortex_api (shared/drivers/kortex.py, the SDK imported lazily)."""

from __future__ import annotations

import threading
import time

import numpy as np

from shared import keys
from shared.bus import Bus
from shared.messages import ArmCommand, ArmState
from shared.robot import description as gen3
from shared.robot.backend import ArmBackend, MeasuredState
from shared.robot.safety import SafetyLimits, StateFault, StateMonitor


class SimWorldArm(ArmBackend):
    """The arm of an in-process SimWorld; `advance` steps its physics. Its `clock` is the world's simulated
    time, so the controller's deadlines (watchdog, state freshness) count what the world lived through: the
    physics stands still while the process is held up, and a loaded host is then no stall of the arm."""

    def __init__(self, world):
        self.world = world

    def clock(self) -> float:
        return float(self.world.data.time)

    def read(self) -> MeasuredState:
        s = self.world.arm_state()
        return MeasuredState(s.q_rad, s.dq_rad_s, s.gripper_opening_m, float(self.world.data.time))

    def send_joint_target(self, q_rad) -> None:
        self.world.set_arm_target(q_rad)

    def send_gripper(self, opening_m: float) -> None:
        self.world.set_gripper(opening_m)

    def advance(self, dt_s: float) -> None:
        self.world.step(dt_s)


def _kortex(**spec):
    from shared.drivers.kortex import KortexArm  # the vendor SDK is imported there, lazily

    return KortexArm(**spec)


BACKENDS = {"kortex": _kortex}


class BusSimArm(ArmBackend):
    """The sim service's arm, over the bus: targets out on joint_target, state in from hardware_state.

    Every arriving sample (not only the ones the control loop happens to read) is checked against the one
    before it, so a forger flooding the key cannot hide its jumps between reads."""

    def __init__(self, bus: Bus, rig: str, arm_id: str, wait_s: float = 10.0, limits: SafetyLimits | None = None):
        self.bus, self.rig, self.arm_id = bus, rig, arm_id
        self._state: ArmState | None = None
        self._arrival_s = 0.0
        self._monitor = StateMonitor(gen3.VELOCITY_LIMITS_RAD_S, limits or SafetyLimits())
        # Feedback older than the safety layer's state timeout is reported as stale by the arm service.
        self.stale_after_s = (limits or SafetyLimits()).state_timeout_s
        self._fault = ""
        self._cond = threading.Condition()
        bus.subscribe(keys.hardware_state(rig, arm_id), self._on_state, expected=ArmState)
        with self._cond:
            if not self._cond.wait_for(lambda: self._state is not None, timeout=wait_s):
                raise RuntimeError(f"no arm state on {keys.hardware_state(rig, arm_id)} within {wait_s} s: "
                                   f"is the sim service running?")
        self._seq = 0

    def _on_state(self, key, msg: ArmState):
        now = time.monotonic()
        with self._cond:
            try:
                self._monitor.check(msg.joint_positions, now)
            except StateFault as exc:
                self._fault = self._fault or f"hardware state sample: {exc}"
            self._state = msg
            self._arrival_s = now
            self._cond.notify_all()

    def reset_state_checks(self) -> None:
        with self._cond:
            self._monitor.reset()
            self._fault = ""

    def read(self) -> MeasuredState:
        """The latest hardware state; its time is when it arrived here (the sender's stamp is not trusted)."""
        with self._cond:
            s, t, fault, self._fault = self._state, self._arrival_s, self._fault, ""
        opening = s.gripper_opening_m if s.gripper_known else float("nan")
        return MeasuredState(np.array(s.joint_positions), np.array(s.joint_velocities), opening, t, fault,
                             age_s=max(0.0, time.monotonic() - t))

    def _send(self, **kw):
        self._seq += 1
        self.bus.publish(keys.joint_target(self.rig, self.arm_id),
                         ArmCommand(rig=self.rig, seq=self._seq, stamp_ns=time.time_ns(), arm_id=self.arm_id, **kw))

    def send_joint_target(self, q_rad) -> None:
        self._send(kind="joint_position", joint_positions=np.asarray(q_rad, dtype=np.float64))

    def send_gripper(self, opening_m: float) -> None:
        self._send(kind="gripper", gripper_opening_m=float(opening_m))


def make_backend(spec: dict, bus: Bus, cfg) -> ArmBackend:
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind == "sim":
        return BusSimArm(bus, cfg.rig, cfg.arm_id, limits=SafetyLimits(**cfg.limits), **spec)
    if kind in BACKENDS:
        return BACKENDS[kind](limits=SafetyLimits(**cfg.limits), **spec)
    raise ValueError(f"arm backend type {kind!r} unknown; available: sim, {', '.join(BACKENDS)}")



"""Arm backends: where joint targets go. `sim` drives the MuJoCo world (in process, or through the sim
service's keys over Zenoh); `kortex` drives a real Gen3 through Kinova's kortex_api (imported lazily)."""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass

import numpy as np


@dataclass
class MeasuredState:
    """q_rad (7,) rad, dq_rad_s (7,) rad/s, gripper_opening_m (m, NaN when unknown), t_s: when it was
    measured, on the backend's monotonic clock (seconds)."""

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    gripper_opening_m: float
    t_s: float
    fault: str = ""  # set by a backend that saw an implausible sample since the previous read


class ArmBackend(abc.ABC):
    """Interface. `advance(dt_s)` lets time pass: physics steps in simulation, a sleep on hardware."""

    @abc.abstractmethod
    def read(self) -> MeasuredState:
        """The measured joint positions, velocities and gripper opening."""

    @abc.abstractmethod
    def send_joint_target(self, q_rad: np.ndarray) -> None:
        """Track these 7 joint angles (already checked by the safety layer)."""

    @abc.abstractmethod
    def send_gripper(self, opening_m: float) -> None:
        """Open the fingers to this distance (m)."""

    def hold(self, q_rad: np.ndarray | None) -> None:
        """Stop moving. `q_rad` is a configuration the safety layer checked (None: there is none); position-
        controlled backends hold it, backends with a native stop use that instead."""
        if q_rad is not None:
            self.send_joint_target(q_rad)

    def advance(self, dt_s: float) -> None:
        time.sleep(dt_s)

    def reset_state_checks(self) -> None:
        """Forget the reference of any per-sample plausibility check (the operator re-armed the arm)."""

    def close(self) -> None:
        pass


class SimWorldArm(ArmBackend):
    """The arm of an in-process SimWorld; `advance` steps its physics."""

    def __init__(self, world):
        self.world = world

    def read(self) -> MeasuredState:
        s = self.world.arm_state()
        return MeasuredState(s.q_rad, s.dq_rad_s, s.gripper_opening_m, float(self.world.data.time))

    def send_joint_target(self, q_rad) -> None:
        self.world.set_arm_target(q_rad)

    def send_gripper(self, opening_m: float) -> None:
        self.world.set_gripper(opening_m)

    def advance(self, dt_s: float) -> None:
        self.world.step(dt_s)


class KortexArm(ArmBackend):
    """A real Gen3 over Kinova's Kortex API (TCP port 10000): joint targets are tracked with joint speed
    commands (proportional on the position error, within the velocity limits); the gripper takes position
    commands. Needs the `kortex_api` wheel from Kinova's releases."""

    def __init__(self, ip: str = "192.168.1.10", username: str = "admin", password: str = "admin",
                 gain_per_s: float = 4.0, port: int = 10000):
        try:
            from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
            from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
            from kortex_api.autogen.messages import Base_pb2, Session_pb2
            from kortex_api.RouterClient import RouterClient
            from kortex_api.SessionManager import SessionManager
            from kortex_api.TCPTransport import TCPTransport
        except ImportError as exc:
            raise RuntimeError("the kortex backend needs Kinova's kortex_api package (pip install the "
                               "kortex_api-*.whl from github.com/Kinovarobotics/kortex releases)") from exc
        from shared.robot.description import GRIPPER_STROKE_M, VELOCITY_LIMITS_RAD_S

        self._stroke_m = GRIPPER_STROKE_M

        self._base_pb2 = Base_pb2
        self.transport = TCPTransport()
        self.router = RouterClient(self.transport, lambda exc: None)
        self.transport.connect(ip, port)
        info = Session_pb2.CreateSessionInfo()
        info.username, info.password = username, password
        info.session_inactivity_timeout = 60000
        info.connection_inactivity_timeout = 2000
        self.session = SessionManager(self.router)
        self.session.CreateSession(info)
        self.base = BaseClient(self.router)
        self.cyclic = BaseCyclicClient(self.router)
        self.gain = gain_per_s
        self.vmax = np.asarray(VELOCITY_LIMITS_RAD_S)
        self._target: np.ndarray | None = None

    def read(self) -> MeasuredState:
        fb = self.cyclic.RefreshFeedback()
        q = np.radians([a.position for a in fb.actuators])
        dq = np.radians([a.velocity for a in fb.actuators])
        q = (q + np.pi) % (2 * np.pi) - np.pi  # Kortex reports 0…360°
        motors = fb.interconnect.gripper_feedback.motor
        grip = float(self._stroke_m * (1 - motors[0].position / 100.0)) if motors else float("nan")
        return MeasuredState(q, dq, grip, time.monotonic())

    def send_joint_target(self, q_rad) -> None:
        self._target = np.asarray(q_rad, float)
        q = self.read().q_rad
        err = (self._target - q + np.pi) % (2 * np.pi) - np.pi
        speeds = np.clip(self.gain * err, -self.vmax, self.vmax)
        cmd = self._base_pb2.JointSpeeds()
        for i, s in enumerate(speeds):
            js = cmd.joint_speeds.add()
            js.joint_identifier = i
            js.value = float(np.degrees(s))
            js.duration = 0
        self.base.SendJointSpeedsCommand(cmd)

    def send_gripper(self, opening_m: float) -> None:
        cmd = self._base_pb2.GripperCommand()
        cmd.mode = self._base_pb2.GRIPPER_POSITION
        finger = cmd.gripper.finger.add()
        finger.finger_identifier = 1
        finger.value = float(np.clip(1.0 - opening_m / self._stroke_m, 0.0, 1.0))
        self.base.SendGripperCommand(cmd)

    def hold(self, q_rad=None) -> None:
        self.base.Stop()  # the firmware decelerates and holds; no target needed

    def close(self) -> None:
        try:
            self.base.Stop()
            self.session.CloseSession()
        finally:
            self.transport.disconnect()


BACKENDS = {"kortex": KortexArm}

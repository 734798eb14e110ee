"""The Kinova Gen3 7-DoF description, generated from Kinova's published kinematics.

One URDF (`gen3.urdf`, written by `write_urdf`) serves Pinocchio (the controller's kinematics) and MuJoCo
(the simulator imports the same file), so the two cannot disagree about the arm. Geometry is simple:
cylinders along each link and spheres at the joints, no meshes; a parallel gripper of Robotiq 2F-85 size
(85 mm stroke as two 42.5 mm prismatic fingers) sits on the tool flange.

Frames: every joint turns about its local z. Joints 1, 3, 5, 7 turn without limit on the real arm; they are
modelled as revolute joints with ±UNLIMITED_RAD so that Pinocchio keeps one coordinate per joint.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

PI = math.pi
# parent → child origin (m) and fixed roll-pitch-yaw before each joint (Kinova Gen3 7-DoF).
JOINT_ORIGINS = [
    ((0.0, 0.0, 0.15643), (PI, 0.0, 0.0)),
    ((0.0, 0.005375, -0.12838), (PI / 2, 0.0, 0.0)),
    ((0.0, -0.21038, -0.006375), (-PI / 2, 0.0, 0.0)),
    ((0.0, 0.006375, -0.21038), (PI / 2, 0.0, 0.0)),
    ((0.0, -0.20843, -0.006375), (-PI / 2, 0.0, 0.0)),
    ((0.0, 0.00017505, -0.10593), (PI / 2, 0.0, 0.0)),
    ((0.0, -0.10593, -0.00017505), (-PI / 2, 0.0, 0.0)),
]
FLANGE_ORIGIN = ((0.0, 0.0, -0.061525), (PI, 0.0, 0.0))
UNLIMITED_RAD = 100.0
# Kinova's published limits, the one source for the URDF (hence IK and the simulator), the safety layer, the
# Kortex backend and its test double. Positions: the Gen3 user guide's ±2.24 / ±2.57 / ±2.09 rad for joints
# 2 / 4 / 6 (as ros_kortex's gen3_macro.xacro has them since "Fix joint limits pertaining to Gen3 Manuals";
# older descriptions said 2.41 / 2.66 / 2.23). Velocities: the URDF's 80°/s (joints 1-4) and 70°/s (5-7).
# Accelerations: the hard limits of Kinova's MoveIt configuration (hard_joint_limits.yaml).
POSITION_LIMITS_RAD = [None, 2.24, None, 2.57, None, 2.09, None]  # None: unlimited turns
VELOCITY_LIMITS_RAD_S = [1.3963] * 4 + [1.2218] * 3
ACCELERATION_LIMITS_RAD_S2 = [4.94] * 4 + [9.5] * 3
# What the arm accepts in a pre-computed joint trajectory (PlayPreComputedJointTrajectory), per joint: Kinova
# documents 50°/s as its hard velocity limit (matlab_kortex, precomputed_joint_trajectories.md).
PRECOMPUTED_SPEED_LIMIT_RAD_S = math.radians(50.0)
EFFORT_LIMITS_NM = [39.0] * 4 + [9.0] * 3
LINK_MASSES_KG = [1.377, 1.164, 1.164, 0.930, 0.678, 0.678, 0.500]  # shoulder … bracelet
BASE_MASS_KG = 1.697
LINK_NAMES = ["base_link", "shoulder_link", "half_arm_1_link", "half_arm_2_link", "forearm_link",
              "spherical_wrist_1_link", "spherical_wrist_2_link", "bracelet_link"]
JOINT_NAMES = [f"joint_{i}" for i in range(1, 8)]
FLANGE_LINK = "end_effector_link"
TCP_LINK = "tool_frame"
FINGER_JOINTS = ["left_finger_joint", "right_finger_joint"]
FINGER_STROKE_M = 0.0425  # per finger; 85 mm between fully open fingers
GRIPPER_STROKE_M = 2 * FINGER_STROKE_M  # distance between the fingers when fully open (m)
GRIPPER_BASE_LENGTH_M = 0.075
FINGER_LENGTH_M = 0.05
TCP_OFFSET_M = GRIPPER_BASE_LENGTH_M + FINGER_LENGTH_M * 0.6  # from the flange, along its z
LINK_RADII_M = [0.05, 0.045, 0.045, 0.04, 0.04, 0.035, 0.035, 0.035]

URDF_PATH = Path(__file__).with_name("gen3.urdf")

# Where the arm base stands in the world of the simulated rig (table top z = 0, workspace centred on the
# origin): position (m) and roll-pitch-yaw (rad). A real rig states its calibrated mount in deploy/services/arm.yaml.
DEFAULT_BASE_XYZ_M = (-0.55, 0.0, 0.0)
DEFAULT_BASE_RPY_RAD = (0.0, 0.0, 0.0)


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def _z_to(vec) -> tuple[float, float, float]:
    """Roll-pitch-yaw turning the local z axis onto `vec` (for cylinders along a link)."""
    v = np.asarray(vec, dtype=float)
    v = v / np.linalg.norm(v)
    pitch = math.atan2(math.hypot(v[0], v[1]), v[2])
    yaw = math.atan2(v[1], v[0])
    return 0.0, pitch, yaw


def _cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    ixx = mass * (3 * radius**2 + length**2) / 12
    return ixx, ixx, mass * radius**2 / 2


def _geometry(name: str, shapes: list[str]) -> str:
    out = []
    for s in shapes:
        out.append(f"    <visual>{s}</visual>\n    <collision>{s}</collision>")
    return "\n".join(out)


def _link(name: str, mass: float, com, inertia, shapes: list[str]) -> str:
    ixx, iyy, izz = inertia
    return (f'  <link name="{name}">\n'
            f'    <inertial><origin xyz="{_fmt(com)}" rpy="0 0 0"/><mass value="{mass:.9g}"/>'
            f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>\n'
            f"{_geometry(name, shapes)}\n  </link>\n")


def _cyl(center, rpy, radius: float, length: float) -> str:
    return (f'<origin xyz="{_fmt(center)}" rpy="{_fmt(rpy)}"/>'
            f'<geometry><cylinder radius="{radius:.6g}" length="{length:.6g}"/></geometry>')


def _sphere(center, radius: float) -> str:
    return f'<origin xyz="{_fmt(center)}" rpy="0 0 0"/><geometry><sphere radius="{radius:.6g}"/></geometry>'


def _box(center, size) -> str:
    return f'<origin xyz="{_fmt(center)}" rpy="0 0 0"/><geometry><box size="{_fmt(size)}"/></geometry>'


def build_urdf() -> str:
    parts = ['<?xml version="1.0"?>\n<robot name="kinova_gen3">\n',
             '  <mujoco><compiler discardvisual="true" fusestatic="false" balanceinertia="true"/></mujoco>\n']
    for i, name in enumerate(LINK_NAMES):
        # The segment from this link's origin to the next joint's (or the flange's) origin.
        nxt = JOINT_ORIGINS[i][0] if i < len(JOINT_ORIGINS) else FLANGE_ORIGIN[0]
        seg = np.asarray(nxt, dtype=float)
        length = float(np.linalg.norm(seg))
        radius = LINK_RADII_M[i]
        mass = BASE_MASS_KG if i == 0 else LINK_MASSES_KG[i - 1]
        com = seg / 2
        cyl_len = max(length - radius, 0.01)
        shapes = [_cyl(com, _z_to(seg), radius, cyl_len), _sphere((0, 0, 0), radius * 1.05)]
        parts.append(_link(name, mass, com, _cylinder_inertia(mass, radius, max(length, 0.02)), shapes))
    for i, (xyz, rpy) in enumerate(JOINT_ORIGINS):
        lim = POSITION_LIMITS_RAD[i] or UNLIMITED_RAD
        parts.append(f'  <joint name="{JOINT_NAMES[i]}" type="revolute">\n'
                     f'    <parent link="{LINK_NAMES[i]}"/><child link="{LINK_NAMES[i + 1]}"/>\n'
                     f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/><axis xyz="0 0 1"/>\n'
                     f'    <limit lower="{-lim:.9g}" upper="{lim:.9g}" effort="{EFFORT_LIMITS_NM[i]:.6g}" '
                     f'velocity="{VELOCITY_LIMITS_RAD_S[i]:.6g}"/>\n  </joint>\n')
    # Tool flange and gripper (flange z points out of the bracelet).
    parts.append(_link(FLANGE_LINK, 0.925, (0, 0, GRIPPER_BASE_LENGTH_M / 2),
                       _cylinder_inertia(0.925, 0.04, GRIPPER_BASE_LENGTH_M),
                       [_cyl((0, 0, 0.02), (0, 0, 0), 0.04, 0.04),
                        _box((0, 0, GRIPPER_BASE_LENGTH_M - 0.0125), (0.03, 0.115, 0.025))]))
    parts.append(f'  <joint name="flange_joint" type="fixed">\n    <parent link="{LINK_NAMES[-1]}"/>'
                 f'<child link="{FLANGE_LINK}"/>\n    <origin xyz="{_fmt(FLANGE_ORIGIN[0])}" '
                 f'rpy="{_fmt(FLANGE_ORIGIN[1])}"/>\n  </joint>\n')
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = f"{side}_finger_link"
        # Finger pads: the inner faces meet at y = 0 when closed.
        parts.append(_link(finger, 0.05, (0, sign * 0.01, FINGER_LENGTH_M / 2), (1e-5, 1e-5, 1e-5),
                           [_box((0, sign * 0.01, FINGER_LENGTH_M / 2), (0.022, 0.02, FINGER_LENGTH_M))]))
        parts.append(f'  <joint name="{side}_finger_joint" type="prismatic">\n'
                     f'    <parent link="{FLANGE_LINK}"/><child link="{finger}"/>\n'
                     f'    <origin xyz="0 0 {GRIPPER_BASE_LENGTH_M:.6g}" rpy="0 0 0"/>'
                     f'<axis xyz="0 {sign:.0f} 0"/>\n'
                     f'    <limit lower="0" upper="{FINGER_STROKE_M:.6g}" effort="100" velocity="0.15"/>\n'
                     f'  </joint>\n')
    parts.append(f'  <link name="{TCP_LINK}"/>\n  <joint name="tool_frame_joint" type="fixed">\n'
                 f'    <parent link="{FLANGE_LINK}"/><child link="{TCP_LINK}"/>\n'
                 f'    <origin xyz="0 0 {TCP_OFFSET_M:.6g}" rpy="0 0 0"/>\n  </joint>\n')
    parts.append("</robot>\n")
    return "".join(parts)


def write_urdf(path: str | Path = URDF_PATH) -> Path:
    path = Path(path)
    path.write_text(build_urdf())
    return path


if __name__ == "__main__":
    print(write_urdf())

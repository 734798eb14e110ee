"""Where the arm stands: the one place that converts between the world frame and the arm base frame.

The arm speaks Kinova's convention: Cartesian poses are the tool centre point (TCP, `tool_frame`) in the arm
base frame (`base_link`), like the Kortex Cartesian API. Cameras, the table and the workspace live in the world
frame (z up, table top at z = 0). `ArmMount.base_to_world` (4, 4) maps base-frame coordinates to the world;
every conversion in the project goes through the two methods below, built from the calibrated mount in the
configuration (`base_xyz_m`, `base_rpy_rad`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.robot import description as gen3


def rpy_to_matrix(rpy_rad) -> np.ndarray:
    """(3, 3) rotation of fixed-axis roll (x), pitch (y), yaw (z) applied in that order: Rz·Ry·Rx (URDF)."""
    r, p, y = (float(v) for v in rpy_rad)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass
class ArmMount:
    """The arm base pose in the world: position (m) and roll-pitch-yaw (rad) of base_link."""

    xyz_m: tuple = field(default_factory=lambda: tuple(gen3.DEFAULT_BASE_XYZ_M))
    rpy_rad: tuple = field(default_factory=lambda: tuple(gen3.DEFAULT_BASE_RPY_RAD))

    def __post_init__(self):
        xyz = np.asarray(self.xyz_m, dtype=float)
        rpy = np.asarray(self.rpy_rad, dtype=float)
        if xyz.shape != (3,) or rpy.shape != (3,) or not (np.isfinite(xyz).all() and np.isfinite(rpy).all()):
            raise ValueError(f"arm mount needs finite xyz (3,) m and rpy (3,) rad, got {self.xyz_m}, {self.rpy_rad}")
        self.xyz_m, self.rpy_rad = tuple(xyz.tolist()), tuple(rpy.tolist())
        self._b2w = np.eye(4)
        self._b2w[:3, :3] = rpy_to_matrix(rpy)
        self._b2w[:3, 3] = xyz
        self._w2b = np.eye(4)
        self._w2b[:3, :3] = self._b2w[:3, :3].T
        self._w2b[:3, 3] = -self._b2w[:3, :3].T @ xyz

    @classmethod
    def from_matrix(cls, base_to_world: np.ndarray) -> "ArmMount":
        """A mount from a (4, 4) rigid base→world transform."""
        m = np.asarray(base_to_world, dtype=float)
        if m.shape != (4, 4):
            raise ValueError("base_to_world must be 4×4")
        rot = m[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
            raise ValueError("base_to_world rotation is not orthonormal with determinant +1")
        pitch = float(np.arcsin(np.clip(-rot[2, 0], -1, 1)))
        if abs(np.cos(pitch)) > 1e-9:
            roll, yaw = float(np.arctan2(rot[2, 1], rot[2, 2])), float(np.arctan2(rot[1, 0], rot[0, 0]))
        else:  # gimbal lock: put everything into yaw
            roll, yaw = 0.0, float(np.arctan2(-rot[0, 1], rot[1, 1]))
        return cls(tuple(m[:3, 3]), (roll, pitch, yaw))

    @property
    def base_to_world(self) -> np.ndarray:
        """(4, 4) base→world (maps base-frame points to world points)."""
        return self._b2w.copy()

    @property
    def world_to_base(self) -> np.ndarray:
        """(4, 4) world→base."""
        return self._w2b.copy()

    def to_world(self, pose_base: np.ndarray) -> np.ndarray:
        """A (4, 4) pose or (..., 3) points in the base frame → the same in the world frame."""
        return _apply(self._b2w, pose_base)

    def to_base(self, pose_world: np.ndarray) -> np.ndarray:
        """A (4, 4) pose or (..., 3) points in the world frame → the same in the base frame."""
        return _apply(self._w2b, pose_world)


def _apply(tf: np.ndarray, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape == (4, 4):
        return tf @ x
    if x.shape[-1] == 3:
        return x @ tf[:3, :3].T + tf[:3, 3]
    raise ValueError(f"expected a (4, 4) pose or (..., 3) points, got shape {x.shape}")

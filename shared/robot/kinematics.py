"""Kinematics of the Gen3 with Pinocchio: forward kinematics, Jacobians and damped-least-squares IK.

`fk`, `all_frames`, `jacobian` and `ik` work in the world frame, through the model's `ArmMount` (the arm
base pose in the world; identity when none is given); `fk_base` gives the Kinova convention (the pose in the
arm base frame). Joint vectors are the 7 arm angles in radians (the fingers are locked out of the arm model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.robot import description as gen3
from shared.robot.mount import ArmMount


@dataclass
class IKResult:
    q: np.ndarray  # (7,) rad
    success: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    message: str = ""


def _log3(rot: np.ndarray) -> np.ndarray:
    import pinocchio as pin

    return np.asarray(pin.log3(rot))


class Gen3Kinematics:
    """FK/IK of the 7 arm joints. `tcp` is the frame IK targets: 'tool_frame' (between the fingertips) or
    'end_effector_link' (the tool flange)."""

    def __init__(self, urdf_path=None, tcp: str = gen3.TCP_LINK, base_to_world: np.ndarray | None = None,
                 mount: ArmMount | None = None):
        import pinocchio as pin

        full = pin.buildModelFromUrdf(str(urdf_path or gen3.URDF_PATH))
        lock = [full.getJointId(n) for n in gen3.FINGER_JOINTS]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full))
        self.data = self.model.createData()
        if self.model.nq != 7:
            raise ValueError(f"expected a 7-joint arm model, got nq = {self.model.nq}")
        self.frame_id = self.model.getFrameId(tcp)
        if self.frame_id >= len(self.model.frames):
            raise ValueError(f"frame {tcp!r} not in the URDF")
        self.tcp = tcp
        self.lower = np.array(self.model.lowerPositionLimit)
        self.upper = np.array(self.model.upperPositionLimit)
        self.velocity_limits = np.array(gen3.VELOCITY_LIMITS_RAD_S)
        if mount is None:
            mount = ArmMount((0, 0, 0), (0, 0, 0)) if base_to_world is None else ArmMount.from_matrix(base_to_world)
        self.mount = mount
        self.base_to_world = mount.base_to_world

    # -- forward --------------------------------------------------------------------------------------------
    def fk(self, q, frame: str | None = None) -> np.ndarray:
        """(4, 4) pose of `frame` (default the TCP) in the world."""
        return self.mount.to_world(self.fk_base(q, frame))

    def fk_base(self, q, frame: str | None = None) -> np.ndarray:
        """(4, 4) pose of `frame` (default the TCP) in the arm base frame, as the Kortex API reports it."""
        import pinocchio as pin

        q = np.asarray(q, dtype=float)
        pin.forwardKinematics(self.model, self.data, q)
        fid = self.frame_id if frame is None else self.model.getFrameId(frame)
        return np.array(pin.updateFramePlacement(self.model, self.data, fid).homogeneous)

    def all_frames(self, q) -> dict[str, np.ndarray]:
        """World poses of every link frame (for collision and workspace checks)."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return {f.name: self.mount.to_world(self.data.oMf[i].homogeneous)
                for i, f in enumerate(self.model.frames) if f.type == pin.FrameType.BODY}

    def jacobian(self, q) -> np.ndarray:
        """(6, 7) TCP Jacobian in the world-aligned frame at the TCP: rows vx, vy, vz, wx, wy, wz."""
        import pinocchio as pin

        q = np.asarray(q, dtype=float)
        j = pin.computeFrameJacobian(self.model, self.data, q, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        rot = self.base_to_world[:3, :3]
        out = np.empty((6, 7))
        out[:3] = rot @ j[:3]
        out[3:] = rot @ j[3:]
        return out

    def within_limits(self, q, tol: float = 1e-9) -> bool:
        q = np.asarray(q)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    # -- inverse --------------------------------------------------------------------------------------------
    def ik(self, target: np.ndarray, q0, *, q_posture=None, position_tol_m: float = 1e-4,
           rotation_tol_rad: float = 1e-3, max_iterations: int = 200, damping: float = 1e-3,
           posture_gain: float = 0.05, max_step_rad: float = 0.2, restarts: int = 10, seed: int = 0,
           orientation: bool = True) -> IKResult:
        """Damped least squares towards `target` (4, 4, world) from q0, with joint limits (projection after
        every step) and a null-space pull towards q_posture (default q0). Restarts from perturbed seeds when
        a run stalls; reports failure with the residual instead of returning a pose it did not reach."""
        target = np.asarray(target, dtype=float)
        if target.shape != (4, 4) or not np.isfinite(target).all():
            raise ValueError("IK target must be a finite 4×4 transform")
        q0 = np.clip(np.asarray(q0, dtype=float), self.lower, self.upper)
        posture = q0.copy() if q_posture is None else np.asarray(q_posture, dtype=float)
        rng = np.random.default_rng(seed)
        best: IKResult | None = None
        total = 0
        for attempt in range(restarts + 1):
            start = q0 if attempt == 0 else np.clip(q0 + rng.normal(0, 0.6, 7), self.lower, self.upper)
            res = self._dls(target, start, posture, position_tol_m, rotation_tol_rad, max_iterations, damping,
                            posture_gain, max_step_rad, orientation)
            total += res.iterations
            if best is None or (res.position_error_m + 0.1 * res.rotation_error_rad
                                < best.position_error_m + 0.1 * best.rotation_error_rad):
                best = res
            if res.success:
                break
        best.iterations = total
        if not best.success:
            best.message = (f"target not reached: residual {best.position_error_m * 1000:.1f} mm, "
                            f"{np.degrees(best.rotation_error_rad):.2f} deg")
        return best

    def _dls(self, target, q, posture, ptol, rtol, iters, lam, k_post, max_step, orientation) -> IKResult:
        q = q.copy()
        for it in range(1, iters + 1):
            pose = self.fk(q)
            e_pos = target[:3, 3] - pose[:3, 3]
            e_rot = pose[:3, :3] @ _log3(pose[:3, :3].T @ target[:3, :3])  # world-frame rotation error
            perr, rerr = float(np.linalg.norm(e_pos)), float(np.linalg.norm(e_rot))
            if perr < ptol and (rerr < rtol or not orientation):
                return IKResult(q, True, perr, rerr, it)
            j = self.jacobian(q)
            err = np.concatenate([e_pos, e_rot])
            if orientation:
                eye = np.eye(6)
            else:
                j, err, eye = j[:3], e_pos, np.eye(3)
            # Damping grows only near singularities, so that regular poses converge quadratically.
            sigma_min = float(np.linalg.svd(j, compute_uv=False)[-1])
            lam2 = lam ** 2 + 1e-3 * max(0.0, 1.0 - sigma_min / 0.05) ** 2
            pinv = j.T @ np.linalg.inv(j @ j.T + lam2 * eye)
            dq = pinv @ err
            # Posture in the null space of the task; faded out near the target, where the damped projector's
            # leak would otherwise hold the solution a fraction of a millimetre off.
            fade = min(1.0, perr / 0.01 + rerr / 0.1)
            dq += (np.eye(7) - pinv @ j) @ (k_post * fade * (posture - q))
            norm = np.abs(dq).max()
            if norm > max_step:
                dq *= max_step / norm
            q = np.clip(q + dq, self.lower, self.upper)
        pose = self.fk(q)
        perr = float(np.linalg.norm(target[:3, 3] - pose[:3, 3]))
        rerr = float(np.linalg.norm(_log3(pose[:3, :3].T @ target[:3, :3])))
        return IKResult(q, perr < ptol and (rerr < rtol or not orientation), perr, rerr, iters)

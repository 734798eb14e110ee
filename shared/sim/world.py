"""The simulated tabletop in MuJoCo: a table, the Kinova Gen3 (imported from the project's URDF), four RGB-D
cameras around the workspace and procedural objects.

World frame: z up, the table top is the plane z = 0, the arm base stands on it at `arm_base_xyz_m` turned by
`arm_base_rpy_rad` (one `ArmMount`, the same conversion the arm service uses). The arm follows joint targets
through `ArmFirmware`, which enforces the joint position and velocity limits and the protection zones itself.
Cameras follow OpenCV conventions outside this module: `world_to_camera` (4, 4) maps world points into
a frame with x right, y down, z forward; intrinsics are pixels with pixel centres at integer coordinates.
Rendering is offscreen: without a display, EGL is chosen before mujoco is first imported (`shared.sim.gl`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shared.sim.firmware import ArmFirmware, FirmwareConfig
from shared.sim.gl import choose_gl_backend, import_mujoco, renderer_error
from shared.sim.objects import ObjectSpec
from shared.robot import description as gen3
from shared.robot.mount import ArmMount

choose_gl_backend()  # before this module's functions first import mujoco: headless hosts render with EGL

ARM_PREFIX = "arm/"


@dataclass
class SimConfig:
    width: int = 640
    height: int = 480
    fovy_deg: float = 55.0  # OAK-D-Pro-like: about 69° × 55° at 640×480 (fx ≈ 461 px)
    camera_radius_m: float = 0.75
    camera_height_m: float = 0.6
    camera_target: tuple = (0.0, 0.0, 0.05)
    camera_azimuths_deg: tuple = (45.0, 135.0, 225.0, 315.0)
    # The goal image's reference camera: a view the rig does not have, looking down over the workspace.
    reference_eye_m: tuple = (0.4, -0.05, 0.7)
    reference_target_m: tuple = (0.02, 0.0, 0.0)
    depth_noise_std_m: float = 0.0  # Gaussian noise at 1 m, growing with the square of depth
    depth_hole_fraction: float = 0.0  # random pixels with no depth
    timestep_s: float = 0.002
    control_period_s: float = 0.01
    arm_base_xyz_m: tuple = gen3.DEFAULT_BASE_XYZ_M
    arm_base_rpy_rad: tuple = gen3.DEFAULT_BASE_RPY_RAD
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    table_half_extents_m: tuple = (0.65, 0.5)
    home_q_rad: tuple = (0.0, 0.35, math.pi, -2.2, 0.0, -1.0, math.pi / 2)
    seed: int = 0


def look_at_quat_mujoco(eye, target) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from eye to target (MuJoCo cameras look along −z)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    mat = np.stack([right, up, -fwd], axis=1)  # columns: camera x, y, z in world
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    return quat


def _texture(spec, name: str, obj: ObjectSpec):
    import mujoco

    builtin = {"flat": mujoco.mjtBuiltin.mjBUILTIN_FLAT, "checker": mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
               "gradient": mujoco.mjtBuiltin.mjBUILTIN_GRADIENT}[obj.texture]
    spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_CUBE, builtin=builtin, width=32, height=32,
                     rgb1=list(obj.rgba[:3]), rgb2=list(obj.rgba2[:3]))
    mat = spec.add_material(name=name)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    mat.rgba = [1, 1, 1, 1] if obj.texture != "flat" else list(obj.rgba)
    return name


GEOM_TYPES = {"sphere": "mjGEOM_SPHERE", "capsule": "mjGEOM_CAPSULE", "box": "mjGEOM_BOX",
              "cylinder": "mjGEOM_CYLINDER", "ellipsoid": "mjGEOM_ELLIPSOID"}


def build_spec(cfg: SimConfig, objects: list[ObjectSpec]):
    """The MjSpec of the whole world: table, arm, cameras, lights and the objects (free bodies)."""
    import mujoco

    spec = mujoco.MjSpec()
    spec.modelname = "d3f_tabletop"
    spec.option.timestep = cfg.timestep_s
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10
    # Soft contacts let a held part creep about the fingers' closing axis under its own weight: a mug
    # held off its centre of mass leaned 1° by the end of the lift and 4° by the end of the descent, and
    # landed 3 mm off as it righted itself on release. A few no-slip passes hold it as pads do (level
    # within 0.3°), for about 30% more physics time (31 → 41 µs a step, the arm and four objects on the table).
    spec.option.noslip_iterations = 3
    spec.visual.global_.offwidth = max(cfg.width, 640)
    spec.visual.global_.offheight = max(cfg.height, 480)
    spec.visual.map.znear = 0.01
    spec.visual.map.zfar = 10.0
    wb = spec.worldbody
    wb.add_light(pos=[0, 0, 2.5], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7], castshadow=False)
    wb.add_light(pos=[1.0, -1.0, 2.0], dir=[-0.5, 0.5, -1], diffuse=[0.3, 0.3, 0.3], castshadow=False)
    spec.add_texture(name="table_tex", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
                     rgb1=[0.55, 0.45, 0.35], rgb2=[0.5, 0.4, 0.3])
    tmat = spec.add_material(name="table_mat", texrepeat=[6, 6])
    tmat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table_tex"
    hx, hy = cfg.table_half_extents_m
    wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, 0.02], pos=[0, 0, -0.02],
                material="table_mat", friction=[0.8, 0.01, 0.001])
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0, 0, -0.75],
                rgba=[0.3, 0.3, 0.32, 1])
    for i, az in enumerate(cfg.camera_azimuths_deg):
        a = math.radians(az)
        eye = [cfg.camera_target[0] + cfg.camera_radius_m * math.cos(a),
               cfg.camera_target[1] + cfg.camera_radius_m * math.sin(a), cfg.camera_height_m]
        wb.add_camera(name=f"camera_{i}", pos=eye, quat=look_at_quat_mujoco(eye, cfg.camera_target),
                      fovy=cfg.fovy_deg)

    wb.add_camera(name="reference", pos=list(cfg.reference_eye_m),
                  quat=look_at_quat_mujoco(cfg.reference_eye_m, cfg.reference_target_m), fovy=cfg.fovy_deg)

    arm = mujoco.MjSpec.from_file(str(gen3.URDF_PATH))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, ArmMount(cfg.arm_base_xyz_m, cfg.arm_base_rpy_rad).base_to_world[:3, :3].reshape(-1))
    frame = wb.add_frame(pos=list(cfg.arm_base_xyz_m), quat=quat.tolist())
    frame.attach_body(arm.body("base_link"), ARM_PREFIX, "")
    for body in spec.bodies:
        if body.name.startswith(ARM_PREFIX):
            body.gravcomp = 1.0  # the real arm's controller compensates gravity too
    for j in spec.joints:
        if j.name.startswith(ARM_PREFIX):
            j.armature = 0.05
            j.damping = [1.0 if "finger" not in j.name else 5.0, 0.0, 0.0]
    for g in spec.geoms:
        if g.name.startswith(ARM_PREFIX) or (g.parent and g.parent.name.startswith(ARM_PREFIX)):
            if "finger" in (g.parent.name if g.parent else ""):
                g.friction = [1.5, 0.02, 0.002]
                g.condim = 4
                g.rgba = [0.15, 0.15, 0.15, 1]
            else:
                g.rgba = [0.75, 0.75, 0.78, 1]
    for i, name in enumerate(gen3.JOINT_NAMES):
        kp = 600.0 if i < 4 else 200.0
        act = spec.add_actuator(name=f"{ARM_PREFIX}{name}_pos", target=f"{ARM_PREFIX}{name}",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=2 * math.sqrt(kp) * 1.2)
        act.forcerange = [-gen3.EFFORT_LIMITS_NM[i] * 3, gen3.EFFORT_LIMITS_NM[i] * 3]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    for name in gen3.FINGER_JOINTS:
        act = spec.add_actuator(name=f"{ARM_PREFIX}{name}_pos", target=f"{ARM_PREFIX}{name}",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=400.0, kv=20.0)
        act.forcerange = [-20.0, 20.0]  # Robotiq 2F-85 grips with 20–235 N
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [0.0, gen3.FINGER_STROKE_M]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE

    for obj in objects:
        body = wb.add_body(name=f"obj/{obj.name}", pos=[0, 0, 0.5])
        body.add_freejoint(name=f"obj/{obj.name}/free")
        mat = _texture(spec, f"obj/{obj.name}/mat", obj)
        total = sum(max(np.prod(p.size), 1e-9) for p in obj.parts)
        for k, part in enumerate(obj.parts):
            g = body.add_geom(name=f"obj/{obj.name}/g{k}", type=getattr(mujoco.mjtGeom, GEOM_TYPES[part.type]),
                              size=list(part.size) + [0.0] * (3 - len(part.size)), pos=list(part.pos),
                              quat=list(part.quat), material=mat, friction=[1.0, 0.01, 0.001], condim=4,
                              priority=1)
            g.mass = obj.mass_kg * max(np.prod(part.size), 1e-9) / total
    return spec


@dataclass
class RenderedView:
    """color (H, W, 3) uint8 RGB; depth_m (H, W) float32 (0 = none); seg (H, W) int32 instance ids (0 =
    table, arm, background); intrinsics (3, 3); world_to_camera (4, 4)."""

    camera_id: str
    color: np.ndarray
    depth_m: np.ndarray
    seg: np.ndarray
    intrinsics: np.ndarray
    world_to_camera: np.ndarray


@dataclass
class ArmJointState:
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    gripper_opening_m: float
    target_q_rad: np.ndarray = field(default_factory=lambda: np.zeros(7))


class SimWorld:
    """Physics and rendering of one tabletop. Objects are placed with `set_object_pose`; the arm follows
    joint targets through position actuators; `step` advances physics by one control period."""

    def __init__(self, cfg: SimConfig | None = None, objects: list[ObjectSpec] | None = None):
        mujoco = import_mujoco()

        self.cfg = cfg or SimConfig()
        self.objects = list(objects or [])
        for k, obj in enumerate(self.objects):
            if obj.instance == 0:
                obj.instance = k + 1
        self.spec = build_spec(self.cfg, self.objects)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm_qpos = np.array([m.jnt_qposadr[m.joint(ARM_PREFIX + n).id] for n in gen3.JOINT_NAMES])
        self._arm_dof = np.array([m.jnt_dofadr[m.joint(ARM_PREFIX + n).id] for n in gen3.JOINT_NAMES])
        self._finger_qpos = np.array([m.jnt_qposadr[m.joint(ARM_PREFIX + n).id] for n in gen3.FINGER_JOINTS])
        self._arm_act = np.array([m.actuator(f"{ARM_PREFIX}{n}_pos").id for n in gen3.JOINT_NAMES])
        self._finger_act = np.array([m.actuator(f"{ARM_PREFIX}{n}_pos").id for n in gen3.FINGER_JOINTS])
        self._obj_qpos = {o.name: m.jnt_qposadr[m.joint(f"obj/{o.name}/free").id] for o in self.objects}
        self._obj_dof = {o.name: m.jnt_dofadr[m.joint(f"obj/{o.name}/free").id] for o in self.objects}
        self._obj_body = {o.name: m.body(f"obj/{o.name}").id for o in self.objects}
        # geom id → instance id for segmentation (objects only)
        self.geom_instance = np.zeros(m.ngeom + 1, dtype=np.int32)
        for o in self.objects:
            bid = self._obj_body[o.name]
            self.geom_instance[:-1][m.geom_bodyid == bid] = o.instance
        self.camera_ids = [f"camera_{i}" for i in range(len(self.cfg.camera_azimuths_deg))]
        self._renderer = None
        self._rng = np.random.default_rng(self.cfg.seed)
        from shared.robot.kinematics import Gen3Kinematics

        self.mount = ArmMount(self.cfg.arm_base_xyz_m, self.cfg.arm_base_rpy_rad)
        self.firmware = ArmFirmware(Gen3Kinematics(mount=self.mount), self.cfg.firmware)
        self.reset()

    # -- state ----------------------------------------------------------------------------------------------
    def reset(self, q_rad=None) -> None:
        import mujoco

        mujoco.mj_resetData(self.model, self.data)
        q = np.asarray(self.cfg.home_q_rad if q_rad is None else q_rad, dtype=float)
        self.data.qpos[self._arm_qpos] = q
        self.data.ctrl[self._arm_act] = q
        self.firmware.reset(q)
        self.data.ctrl[self._finger_act] = gen3.FINGER_STROKE_M
        self.data.qpos[self._finger_qpos] = gen3.FINGER_STROKE_M
        for k, o in enumerate(self.objects):
            # Parked off the table in a row until a task places them.
            self.set_object_pose(o.name, [2.0 + 0.3 * k, 2.0, 0.1], [1, 0, 0, 0])
        mujoco.mj_forward(self.model, self.data)

    def set_object_pose(self, name: str, pos, quat_wxyz) -> None:
        a = self._obj_qpos[name]
        self.data.qpos[a:a + 3] = pos
        self.data.qpos[a + 3:a + 7] = np.asarray(quat_wxyz, float) / np.linalg.norm(quat_wxyz)
        d = self._obj_dof[name]
        self.data.qvel[d:d + 6] = 0

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) m and quaternion (w, x, y, z) of an object's frame in the world."""
        a = self._obj_qpos[name]
        return self.data.qpos[a:a + 3].copy(), self.data.qpos[a + 3:a + 7].copy()

    def object_transform(self, name: str) -> np.ndarray:
        """(4, 4) object→world."""
        import mujoco

        pos, quat = self.object_pose(name)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat)
        out = np.eye(4)
        out[:3, :3] = mat.reshape(3, 3)
        out[:3, 3] = pos
        return out

    def forward(self) -> None:
        import mujoco

        mujoco.mj_forward(self.model, self.data)

    def arm_state(self) -> ArmJointState:
        opening = float(np.clip(self.data.qpos[self._finger_qpos].sum(), 0.0, gen3.GRIPPER_STROKE_M))
        return ArmJointState(self.data.qpos[self._arm_qpos].copy(), self.data.qvel[self._arm_dof].copy(),
                             opening, self.firmware.goal.copy())

    def set_arm_target(self, q_rad) -> None:
        """A joint target (7,) rad, as the firmware takes it: refused (FirmwareRefusal) outside the joint
        limits, then approached at most at the velocity limits, halted at a protection zone."""
        self.firmware.request(q_rad)

    def set_gripper(self, opening_m: float) -> None:
        """Distance between the fingers, 0 (closed) … GRIPPER_STROKE_M (open)."""
        if not np.isfinite(opening_m):
            raise ValueError("gripper opening must be finite")
        half = float(np.clip(opening_m / 2, 0.0, gen3.FINGER_STROKE_M))
        self.data.ctrl[self._finger_act] = half

    def step(self, seconds: float | None = None) -> None:
        import mujoco

        ts = self.model.opt.timestep
        n = max(1, int(round((seconds or self.cfg.control_period_s) / ts)))
        per = max(1, int(round(self.cfg.control_period_s / ts)))
        while n > 0:
            k = min(per, n)
            rows = self.firmware.advance(k * ts, k)
            if rows is None:
                mujoco.mj_step(self.model, self.data, nstep=k)
            else:
                for row in rows:
                    self.data.ctrl[self._arm_act] = row
                    mujoco.mj_step(self.model, self.data)
            n -= k

    def settle(self, seconds: float = 0.5) -> None:
        self.step(seconds)

    def body_pose(self, name: str) -> np.ndarray:
        """(4, 4) body→world of an arm body, e.g. 'end_effector_link'."""
        b = self.model.body(ARM_PREFIX + name).id
        out = np.eye(4)
        out[:3, :3] = self.data.xmat[b].reshape(3, 3)
        out[:3, 3] = self.data.xpos[b]
        return out

    @property
    def base_transform(self) -> np.ndarray:
        """(4, 4) arm base→world."""
        return self.mount.base_to_world

    # -- cameras --------------------------------------------------------------------------------------------
    def intrinsics(self, camera: str) -> np.ndarray:
        cid = self.model.camera(camera).id
        fovy = math.radians(self.model.cam_fovy[cid])
        f = (self.cfg.height / 2) / math.tan(fovy / 2)
        return np.array([[f, 0, (self.cfg.width - 1) / 2], [0, f, (self.cfg.height - 1) / 2], [0, 0, 1.0]])

    def world_to_camera(self, camera: str, data=None) -> np.ndarray:
        """(4, 4) world→camera in OpenCV axes (MuJoCo cameras look along −z with y up: flip y and z)."""
        data = self.data if data is None else data
        cid = self.model.camera(camera).id
        rot_mj = data.cam_xmat[cid].reshape(3, 3)  # camera → world, MuJoCo axes
        rot_cv = rot_mj @ np.diag([1.0, -1.0, -1.0])
        out = np.eye(4)
        out[:3, :3] = rot_cv.T
        out[:3, 3] = -rot_cv.T @ data.cam_xpos[cid]
        return out

    def snapshot(self):
        """A copy of the simulation state (MjData) to render from while physics goes on."""
        import copy

        return copy.copy(self.data)

    def _get_renderer(self):
        import mujoco

        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, self.cfg.height, self.cfg.width)
            except (ImportError, OSError, RuntimeError, AttributeError, mujoco.FatalError) as exc:
                raise renderer_error(exc) from exc
        return self._renderer

    def render(self, camera: str, noise: bool = True, data=None) -> RenderedView:
        """One camera's view of the current state, or of `data` (a `snapshot()`)."""
        import mujoco

        data = self.data if data is None else data
        r = self._get_renderer()
        r.update_scene(data, camera)
        color = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(data, camera)
        depth = r.render().astype(np.float32).copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        r.update_scene(data, camera)
        segraw = r.render().copy()
        r.disable_segmentation_rendering()
        is_geom = segraw[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        geom_ids = np.where(is_geom, segraw[..., 0], -1)
        depth[geom_ids < 0] = 0.0  # nothing hit: no depth
        seg = self.geom_instance[geom_ids]  # index −1 → the trailing 0
        if noise and self.cfg.depth_noise_std_m > 0:
            depth = depth + (self._rng.standard_normal(depth.shape) * self.cfg.depth_noise_std_m
                             * depth ** 2).astype(np.float32) * (depth > 0)
        if noise and self.cfg.depth_hole_fraction > 0:
            depth[self._rng.random(depth.shape) < self.cfg.depth_hole_fraction] = 0.0
        return RenderedView(camera, color, depth, seg.astype(np.int32), self.intrinsics(camera),
                            self.world_to_camera(camera, data))

    def render_all(self, noise: bool = True, data=None) -> list[RenderedView]:
        return [self.render(c, noise, data) for c in self.camera_ids]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

"""MuJoCo world: cameras, rendering, tasks and scoring, scripted manipulation, the safety layer."""

import numpy as np
import pytest

import mujoco  # a required dependency: a broken install fails here, it does not skip

from shared.drivers.arm import SimWorldArm  # noqa
from shared.robot.controller import ArmController  # noqa: E402
from shared.sim.objects import CATEGORIES, make_object  # noqa: E402
from shared.sim.tasks import (TASKS, apply_state, correspondence_accuracy, make_episode, pose_to_tf,  # noqa: E402
                                render_goal, score_final_state, stylise, true_goal_pixels)
from shared.sim.world import SimConfig, SimWorld  # noqa: E402
from shared.robot.kinematics import Gen3Kinematics  # noqa: E402
from shared.robot.primitives import grasp_and_place, push, top_down_pose  # noqa: E402
from shared.robot.safety import SafetyError, SafetyLimits  # noqa: E402
from shared.robot.trajectory import JointTrajectory, joint_move  # noqa: E402


@pytest.fixture(scope="module")
def scene_world():
    objs = [make_object("mug", 1), make_object("box", 2), make_object("fork", 3), make_object("shoe", 4)]
    world = SimWorld(SimConfig(), objs)
    for o, xy in zip(objs, [(0, 0), (0.15, 0.1), (-0.1, 0.15), (0.1, -0.15)]):
        world.set_object_pose(o.name, [xy[0], xy[1], 0.001], [1, 0, 0, 0])
    world.forward()
    world.step(0.3)
    yield world
    world.close()


def test_rendered_depth_back_projects_onto_geometry(scene_world):
    w = scene_world
    rng = np.random.default_rng(0)
    for cam in w.camera_ids:
        view = w.render(cam, noise=False)
        assert view.color.shape == (480, 640, 3) and view.depth_m.dtype == np.float32
        rows, cols = np.nonzero(view.depth_m > 0)
        pick = rng.choice(len(rows), 300, replace=False)
        k, w2c = view.intrinsics, view.world_to_camera
        c2w = np.linalg.inv(w2c)
        errs = []
        for r, c in zip(rows[pick], cols[pick]):
            z = view.depth_m[r, c]
            p_cam = np.array([(c - k[0, 2]) / k[0, 0] * z, (r - k[1, 2]) / k[1, 1] * z, z])
            p = c2w[:3, :3] @ p_cam + c2w[:3, 3]
            origin = c2w[:3, 3]
            direction = (p - origin) / np.linalg.norm(p - origin)
            geom = np.array([-1], dtype=np.int32)
            dist = mujoco.mj_ray(w.model, w.data, origin, direction, None, 1, -1, geom)
            errs.append(abs(dist - np.linalg.norm(p - origin)))
        assert np.max(errs) < 1e-3, cam
        # Segmentation names the object the pixel sees.
        assert set(np.unique(view.seg)) <= {0, 1, 2, 3, 4} and len(np.unique(view.seg)) >= 3


def test_renders_are_deterministic_for_a_seed():
    cfg = SimConfig(seed=5, depth_noise_std_m=0.002, depth_hole_fraction=0.01)
    renders = []
    for _ in range(2):
        ep = make_episode("rearrange", 4)
        world = SimWorld(cfg, ep.objects)
        apply_state(world, ep.start)
        renders.append(world.render("camera_0"))
        world.close()
    a, b = renders
    assert np.array_equal(a.color, b.color) and np.array_equal(a.depth_m, b.depth_m)
    assert np.array_equal(a.seg, b.seg)
    assert (a.depth_m == 0).mean() > 0.005  # holes were applied


def test_object_sets_vary_within_each_category():
    for cat in CATEGORIES:
        a, b = make_object(cat, 1), make_object(cat, 2)
        assert a.rgba != b.rgba
        assert [p.size for p in a.parts] != [p.size for p in b.parts]
    mug = make_object("mug", 3)
    assert len(mug.parts) >= 3  # body and handle


@pytest.mark.parametrize("task", TASKS)
def test_task_scorer_goal_and_start(task):
    ep = make_episode(task, 2)
    world = SimWorld(SimConfig(), ep.objects)
    goal = render_goal(world, ep)
    assert score_final_state(world, ep, goal) >= 0.95  # the goal state itself
    apply_state(world, ep.start)
    assert score_final_state(world, ep, goal) < 0.5  # the start state
    assert goal.image.shape == (480, 640, 3)
    assert np.abs(goal.approx_world_to_camera - goal.world_to_camera).max() < 0.05
    world.close()


def test_goal_styles_and_other_instances():
    ep = make_episode("rearrange", 6, "other-instances")
    world = SimWorld(SimConfig(), ep.objects)
    goal_world = SimWorld(SimConfig(), ep.goal_objects)
    goal = render_goal(world, ep, goal_world=goal_world)
    same = render_goal(world, make_episode("rearrange", 6, "same"))
    assert not np.array_equal(goal.image, same.image)  # other shapes and colours
    assert np.array_equal(goal.seg, same.seg)  # scored on the task's own objects
    for style in ("color-shift", "sketch", "painterly"):
        out = stylise(same.image, style, 1)
        assert out.shape == same.image.shape and out.dtype == np.uint8
        assert np.abs(out.astype(int) - same.image).mean() > 5
    world.close()
    goal_world.close()


def test_correspondence_accuracy_with_true_goal_pixels():
    ep = make_episode("push", 3)
    world = SimWorld(SimConfig(), ep.objects)
    goal = render_goal(world, ep)
    goal_tf = {n: pose_to_tf(*world.object_pose(n)) for n in ep.scored}
    apply_state(world, ep.start)
    start_tf = {n: pose_to_tf(*world.object_pose(n)) for n in ep.scored}
    name = ep.scored[0]
    # Points on the object's top at the start state land on its goal mask.
    top = start_tf[name] @ np.array([0, 0, 0.01, 1.0])
    pts = top[:3] + np.random.default_rng(0).normal(0, 0.005, (20, 3))
    uv = true_goal_pixels(pts, [name] * 20, start_tf, goal_tf, goal.intrinsics, goal.world_to_camera)
    inst = next(o.instance for o in world.objects if o.name == name)
    hits = goal.seg[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)] == inst
    assert hits.mean() > 0.8
    acc = correspondence_accuracy(uv + [3.0, 4.0], uv)  # every prediction 5 px off
    assert acc[5] == 1.0 and all(v == 1.0 for v in acc.values())
    acc = correspondence_accuracy(uv + [30.0, 0.0], uv)
    assert acc[5] == 0.0 and acc[30] == 1.0
    world.close()


@pytest.fixture
def arm_world():
    box = make_object("box", 2)
    world = SimWorld(SimConfig(), [box])
    world.set_object_pose(box.name, [0.05, -0.1, 0.0], [1, 0, 0, 0])
    world.forward()
    world.step(0.3)
    kin = Gen3Kinematics(base_to_world=world.base_transform)
    yield world, box, kin
    world.close()


def test_scripted_pick_and_place(arm_world):
    world, box, kin = arm_world
    ctl = ArmController(SimWorldArm(world), kin)
    p0 = world.object_pose(box.name)[0]
    h = box.extra["half_extents"][2]
    grasp = top_down_pose([p0[0], p0[1], max(2 * h - 0.02, 0.022)], 0.0)
    target = np.array([0.15, 0.15])
    place = top_down_pose([target[0], target[1], grasp[2, 3] + 0.003], 0.0)
    rep = ctl.run_segments(grasp_and_place(kin, world.arm_state().q_rad, grasp, place))
    assert rep.completed, rep.reason
    world.step(0.5)
    p1 = world.object_pose(box.name)[0]
    assert np.linalg.norm(p1[:2] - target) < 0.02


def test_a_part_held_off_its_centre_of_mass_stays_level_in_the_fingers():
    """A mug gripped through its body's axis, its handle (and so its centre of mass) to one side along the
    pads, is carried and set down where the place pose puts it: it neither leans in the fingers as it is
    carried (soft contacts let it creep about the closing axis: 4° by the end of the descent) nor lands
    millimetres off as it rights itself when released."""
    mug = make_object("mug", 5)
    world = SimWorld(SimConfig(), [mug])
    try:
        world.set_object_pose(mug.name, [0.05, -0.1, 0.0], [1, 0, 0, 0])  # handle along world +x
        world.forward()
        world.step(0.3)
        kin = Gen3Kinematics(base_to_world=world.base_transform)
        ctl = ArmController(SimWorldArm(world), kin)
        p0 = world.object_pose(mug.name)[0]
        top = 2 * mug.extra["half_height"]
        com = world.data.xipos[world.model.body(f"obj/{mug.name}").id]
        assert com[0] - p0[0] > 0.004  # the grasp below is well off the centre of mass
        grasp = top_down_pose([p0[0], p0[1], top - 0.02], 0.0)  # the fingers close along world y
        target = np.array([-0.05, 0.15])
        place = top_down_pose([target[0], target[1], top - 0.02 + 0.01], 0.0)
        segs = grasp_and_place(kin, world.arm_state().q_rad, grasp, place)
        lean = []
        for seg in segs:
            rep = ctl.run_segments([seg])
            assert rep.completed, rep.reason
            if seg.label == "descend_place":  # at the end of the descent, still held
                lean.append(np.degrees(np.arccos(np.clip(world.object_transform(mug.name)[2, 2], -1, 1))))
        world.step(0.5)
        p1 = world.object_pose(mug.name)[0]
        assert lean and lean[0] < 1.0, lean
        assert np.linalg.norm(p1[:2] - target) < 0.0015, p1[:2] - target
    finally:
        world.close()


def test_scripted_push_moves_the_object_along(arm_world):
    world, box, kin = arm_world
    ctl = ArmController(SimWorldArm(world), kin)
    p0 = world.object_pose(box.name)[0]
    direction = np.array([0.6, 0.8])
    start = p0[:2] - direction * 0.07
    end = p0[:2] + direction * 0.06
    assert ctl.run_segments(push(kin, world.arm_state().q_rad, start, end, height_m=0.025)).completed
    world.step(0.5)
    moved = world.object_pose(box.name)[0][:2] - p0[:2]
    assert moved @ direction > 0.04  # at least 4 cm along the push
    assert abs(moved @ np.array([-0.8, 0.6])) < moved @ direction


def _refuse(ctl, world, fn, why: str):
    q_before = world.arm_state().q_rad.copy()
    target_before = world.arm_state().target_q_rad.copy()
    with pytest.raises(SafetyError, match=why):
        fn()
    world.step(0.5)
    after = world.arm_state()
    assert np.array_equal(after.target_q_rad, target_before)  # nothing was sent
    assert np.abs(after.q_rad - q_before).max() < 1e-3


def test_refused_commands_never_move_the_arm(arm_world):
    world, _, kin = arm_world
    ctl = ArmController(SimWorldArm(world), kin)
    q = world.arm_state().q_rad
    bad_limit = q.copy()
    bad_limit[1] = 2.3  # beyond joint 2's ±2.24
    _refuse(ctl, world, lambda: ctl.move_joints(bad_limit), r"^joint 2 target 2\.300 rad outside \[-2\.240, 2\.240\]$")
    _refuse(ctl, world, lambda: ctl.move_joints(np.full(7, np.nan)), "^joint target contains NaN or inf$")
    too_fast = q.copy()
    too_fast[0] += 0.1  # 10 rad/s over 10 ms
    _refuse(ctl, world, lambda: ctl.execute(JointTrajectory(np.array([0.0, 0.01]), np.stack([q, too_fast]))),
            r"^joint 1 would move at 10\.00 rad/s at tick 1")
    # Velocity within the limits, but from rest to 1 rad/s in one 10 ms tick: the acceleration is refused.
    steps = q + np.outer(np.arange(40) * 0.01, np.eye(7)[0])
    _refuse(ctl, world, lambda: ctl.execute(JointTrajectory(np.arange(40) * 0.01, steps)),
            r"^joint 1 would accelerate at 100\.00 rad/s² at tick 0")
    # Both samples are the same safe configuration (joint 1 turned a full turn), but the straight line
    # between them swings the outstretched arm out of the workspace behind its base.
    res = kin.ik(top_down_pose([0.15, 0.0, 0.2]), q)
    assert res.success and ctl.move_joints(res.q).completed
    world.step(1.5)
    reach = world.arm_state().q_rad
    turn = reach.copy()
    turn[0] += 2 * np.pi
    _refuse(ctl, world, lambda: ctl.execute(JointTrajectory(np.array([0.0, 20.0]), np.stack([reach, turn]))),
            "would leave the workspace box at")
    assert ctl.move_joints(q).completed
    world.step(1.5)
    # Below the table: IK to a TCP pose 5 cm under the table top, then command it slowly.
    res = kin.ik(top_down_pose([0.1, 0.0, -0.05]), q)
    assert res.success
    _refuse(ctl, world, lambda: ctl.move_joints(res.q, speed_scale=0.2),
            r"would leave the workspace box at \[[^\]]*, -0\.\d+\]$")  # the workspace floor, under the table
    # Fingertips into the table while the TCP itself stays above it.
    res = kin.ik(top_down_pose([0.1, 0.0, 0.012]), q)
    assert res.success
    _refuse(ctl, world, lambda: ctl.execute(joint_move(q, res.q, kin.velocity_limits, 2 * kin.velocity_limits)),
            "^the fingertips would go below the table plane")
    # Outside the workspace box.
    narrow = ArmController(SimWorldArm(world), kin, SafetyLimits(workspace_max_m=(0.7, 0.75, 0.3)))
    up = q.copy()
    up[1] = 0.0  # arm straight up: the wrist far above 0.3 m
    _refuse(narrow, world, lambda: narrow.move_joints(up), "would leave the workspace box at")
    # A trajectory that does not start where the arm is.
    away = q.copy()
    away[0] += 0.3
    _refuse(ctl, world, lambda: ctl.execute(joint_move(away, q, kin.velocity_limits, 2 * kin.velocity_limits)),
            r"^trajectory starts 0\.300 rad from the measured joint position")
    with pytest.raises(SafetyError, match=r"^gripper opening 0\.5 m outside 0 … 0\.085 m$"):
        ctl.command_gripper(0.5)


def test_an_in_process_world_waits_for_a_held_up_controller(arm_world):
    """The in-process arm's clock is the world's: while the host holds the control loop up (here 0.3 s of
    wall time at tick 40, beyond the watchdog's timeout) the physics stands still too, so the motion goes on."""
    import time

    world, _, kin = arm_world
    ctl = ArmController(SimWorldArm(world), kin)
    assert ctl.watchdog.timeout_s < 0.3
    q1 = world.arm_state().q_rad.copy()
    q1[0] += 0.3
    ticks = [0]

    def held_up():
        ticks[0] += 1
        if ticks[0] == 40:
            time.sleep(0.3)
        return None

    rep = ctl.move_joints(q1, speed_scale=0.5, interrupt=held_up)
    assert rep.completed, rep.reason
    assert abs(world.arm_state().q_rad[0] - q1[0]) < 0.02


def test_a_stalled_control_loop_stops_the_motion(arm_world):
    world, _, kin = arm_world
    now = [0.0]
    ctl = ArmController(SimWorldArm(world), kin, clock=lambda: now[0])
    q0 = world.arm_state().q_rad
    q1 = q0.copy()
    q1[0] += 1.0
    ticks = [0]

    def clock_runs():
        ticks[0] += 1
        now[0] += 0.01 if ticks[0] != 40 else 0.3  # tick 40 comes 0.3 s late
        return None

    rep = ctl.move_joints(q1, speed_scale=0.5, interrupt=clock_runs)
    assert not rep.completed and "watchdog" in rep.reason and rep.ticks == 40
    world.step(1.0)
    s = world.arm_state()
    assert np.abs(s.dq_rad_s).max() < 0.05
    assert abs(s.q_rad[0] - q0[0]) < 0.75 and abs(s.q_rad[0] - q1[0]) > 0.2  # stopped midway
    # The hold went to a checked configuration: the measured one, not the plan's end.
    assert np.abs(s.target_q_rad - q1).max() > 0.2


def test_estop_holds_until_cleared_and_clearing_never_moves(arm_world):
    world, _, kin = arm_world
    ctl = ArmController(SimWorldArm(world), kin)
    events = []
    ctl.estop.listeners.append(events.append)
    q0 = world.arm_state().q_rad
    q1 = q0.copy()
    q1[0] += 0.5
    ticks = [0]

    def press_at_20():
        ticks[0] += 1
        if ticks[0] == 20:
            ctl.engage_estop("test button", "test")
        return None

    rep = ctl.move_joints(q1, interrupt=press_at_20)
    assert not rep.completed and "e-stop" in rep.reason
    with pytest.raises(SafetyError, match="e-stop"):
        ctl.move_joints(q1)
    world.step(0.5)
    before = world.arm_state()
    ctl.clear_estop("operator")
    world.step(0.5)
    after = world.arm_state()
    assert np.array_equal(after.target_q_rad, before.target_q_rad)  # clearing sent nothing
    assert np.abs(after.q_rad - before.q_rad).max() < 1e-3
    assert [(e.engaged, e.source) for e in events] == [(True, "test"), (False, "operator")]
    assert ctl.move_joints(q1).completed


class _FrozenAfter(SimWorldArm):
    """The arm's state stops updating after `n` reads (a dead feedback link), while the arm still moves."""

    def __init__(self, world, n):
        super().__init__(world)
        self.n, self.reads, self.frozen = n, 0, None

    def read(self):
        self.reads += 1
        if self.reads <= self.n:
            return super().read()
        if self.frozen is None:
            self.frozen = super().read()
        return self.frozen


def test_a_motion_stops_when_the_measured_state_stops_updating(arm_world):
    world, _, kin = arm_world
    now = [0.0]
    ctl = ArmController(_FrozenAfter(world, 30), kin, clock=lambda: now[0])
    q1 = world.arm_state().q_rad.copy()
    q1[0] += 1.0

    def tick():
        now[0] += 0.01
        return None

    rep = ctl.move_joints(q1, speed_scale=0.5, interrupt=tick)
    assert not rep.completed and "no new arm state" in rep.reason
    assert 70 < rep.ticks < 90  # 0.5 s after the last fresh reading


def test_a_goal_many_turns_away_is_refused(arm_world):
    world, _, kin = arm_world
    ctl = ArmController(SimWorldArm(world), kin)
    far = world.arm_state().q_rad.copy()
    far[0] += 95.0  # within joint 1's ±100 rad, but ~70 s of spinning
    _refuse(ctl, world, lambda: ctl.move_joints(far), r"^trajectory lasts \d+\.\d s, more than the 60 s allowed")
    with pytest.raises(SafetyError, match="lasts"):
        ctl.move_joints(far)


class _FailsOnSend(SimWorldArm):
    """A backend whose vendor call raises on the n-th joint target (a dropped link, a server exception)."""

    def __init__(self, world, n):
        super().__init__(world)
        self.n, self.sent, self.holds = n, 0, []

    def send_joint_target(self, q_rad):
        self.sent += 1
        if self.sent == self.n:
            raise ConnectionError("link lost")
        super().send_joint_target(q_rad)

    def hold(self, q_rad):
        self.holds.append(None if q_rad is None else np.array(q_rad))
        super().hold(q_rad)


class _RecordingBus:
    def __init__(self):
        self.published, self.errors = [], []

    def subscribe(self, key, cb, expected=None):
        self.callback = cb

    def publish(self, key, msg):
        self.published.append(msg)

    def report_error(self, key, message):
        self.errors.append(message)


def test_a_backend_failure_mid_motion_stops_the_arm_and_the_service_goes_on(arm_world, tmp_path):
    import time

    from shared.pipeline.arm import ArmService, ArmServiceConfig
    from shared.messages import ArmCommand

    world, _, kin = arm_world
    backend = _FailsOnSend(world, 30)
    bus = _RecordingBus()
    cfg = ArmServiceConfig(rig="r", speed_scale=1.0, operator_socket=str(tmp_path / "op" / "arm.sock"),
                           base_xyz_m=list(world.mount.xyz_m))
    service = ArmService(cfg, bus, backend=backend)
    try:
        q1 = world.arm_state().q_rad.copy()
        q1[0] += 0.8
        bus.callback("k", ArmCommand(rig="r", seq=1, stamp_ns=time.time_ns(), kind="joint_position",
                                     joint_positions=q1))
        service.step()
        assert any("joint_position failed: ConnectionError" in e for e in bus.errors), bus.errors
        assert backend.holds and backend.holds[-1] is not None  # stopped at a checked configuration
        world.step(1.0)
        s = world.arm_state()
        assert np.abs(s.dq_rad_s).max() < 0.05 and abs(s.q_rad[0] - q1[0]) > 0.3  # stopped midway
        service.step()  # the loop goes on and still serves
        assert bus.published[-1].TYPE == "arm_state" and bus.published[-1].mode == "ready"
    finally:
        service.close()


def test_a_shutdown_signal_ends_a_motion_with_the_arm_held(arm_world, tmp_path):
    import threading
    import time

    from shared.pipeline.arm import ArmService, ArmServiceConfig
    from shared.messages import ArmCommand

    world, _, kin = arm_world
    stopping = threading.Event()

    class SignalMidway(_FailsOnSend):
        def send_joint_target(self, q_rad):
            if self.sent == 25:
                stopping.set()  # SIGTERM arrives while the arm is moving
            super().send_joint_target(q_rad)

    backend = SignalMidway(world, 10**9)
    bus = _RecordingBus()
    cfg = ArmServiceConfig(rig="r", speed_scale=1.0, operator_socket=str(tmp_path / "op" / "arm.sock"),
                           base_xyz_m=list(world.mount.xyz_m))
    service = ArmService(cfg, bus, backend=backend, stopping=stopping)
    try:
        q1 = world.arm_state().q_rad.copy()
        q1[0] += 0.8
        bus.callback("k", ArmCommand(rig="r", seq=1, stamp_ns=time.time_ns(), kind="joint_position",
                                     joint_positions=q1))
        service.step()
        assert 25 <= backend.sent <= 27 and backend.holds and backend.holds[-1] is not None
        world.step(1.0)
        s = world.arm_state()
        assert np.abs(s.dq_rad_s).max() < 0.05 and abs(s.q_rad[0] - q1[0]) > 0.3
    finally:
        service.close()


def test_state_readings_that_arrive_in_a_burst_count_the_time_they_span():
    """A busy host holds states up and delivers them together: each is compared with a reading at least
    state_window_s older, so a burst of a real motion is believed, while a jump no arm could make over the
    time since that reading is a fault, in a burst or alone, and a fault never becomes the reference."""
    from shared.robot import description as gen3
    from shared.robot.safety import StateFault, StateMonitor

    limits = SafetyLimits()
    mon = StateMonitor(gen3.VELOCITY_LIMITS_RAD_S, limits)
    speed = 0.8 * np.asarray(gen3.VELOCITY_LIMITS_RAD_S)  # a real motion, below the limits
    q0 = np.zeros(7)
    for k in range(5):  # 100 Hz, arriving on time
        mon.check(q0 + speed * 0.01 * k, 0.01 * k)
    # 150 ms held up, then 15 readings of that time at once (10 µs apart).
    t_burst = 0.04 + 0.15
    for j in range(1, 16):
        mon.check(q0 + speed * (0.04 + 0.01 * j), t_burst + 1e-5 * j)
    # Compared with the reading before it (10 µs), the last step would have been a fault:
    step = float((speed * 0.01).max())
    assert step > limits.state_slack_rad + 1.3 * max(gen3.VELOCITY_LIMITS_RAD_S) * 1e-5
    # A forged jump inside the burst: no arm moves 0.5 rad in the 150 ms since the reading before the burst.
    with pytest.raises(StateFault, match="jumped"):
        mon.check(q0 + speed * 0.19 + 0.5, t_burst + 2e-4)
    mon.check(q0 + speed * 0.20, t_burst + 3e-4)  # the reference stayed the believed readings
    # A jump after a pause is bounded by the pause.
    with pytest.raises(StateFault, match="jumped"):
        mon.check(q0 + speed * 0.20 + 1.3 * np.asarray(gen3.VELOCITY_LIMITS_RAD_S) * 0.1 + 0.05, t_burst + 0.1)
    # state_window_s = 0 compares with the previous reading: the burst is then a fault.
    strict = StateMonitor(gen3.VELOCITY_LIMITS_RAD_S, SafetyLimits(state_window_s=0.0))
    strict.check(q0, 0.0)
    strict.check(q0 + speed * 0.01, 0.15)
    with pytest.raises(StateFault, match="jumped"):
        strict.check(q0 + speed * 0.02, 0.15 + 1e-5)
    with pytest.raises(ValueError, match="state_window_s"):
        SafetyLimits(state_window_s=-0.1).validate()

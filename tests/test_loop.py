"""The closed loop as services: the deployment's manifest, the tracker and planner stages, and the services
over real Zenoh sessions on loopback (random free ports, multicast off): staleness, malformed input, a
camera restarting its counter, a stopped sim; and the demo deployment run end to end by `d3f up`."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.apps.deployment import load_deployment, unproduced_inputs
from shared.messages import (ArmCommand, ArmState, ErrorReport, Goal, Heartbeat, KeypointSet, LoopStatus,
                             RgbdFrame, Track)
from shared.node import publish_frame
from tests.conftest import Lossless, free_port, wait_for, wait_subscribed

REPO = Path(__file__).resolve().parents[1]
SEC = 1_000_000_000


# -- the deployment ------------------------------------------------------------------------------------------
def test_every_input_of_the_default_deployment_has_a_producer():
    dep = load_deployment(REPO / "deploy" / "sim.yaml")
    assert {"router", "sim", "fusion", "tracker", "planner", "arm"} <= {p.name for p in dep.processes}
    assert unproduced_inputs(dep) == []
    # The check bites: without the tracker, the planner's tracks come from nowhere.
    partial = dataclasses.replace(dep, processes=tuple(p for p in dep.processes if p.name != "tracker"))
    missing = unproduced_inputs(partial)
    assert any(m.startswith("planner.tracks") for m in missing), missing
    # Kinds count, not only keys: without the workers, no token announces one, no reply answers a job, though
    # the dispatcher's own query is on the same key.
    partial = dataclasses.replace(dep, processes=tuple(p for p in dep.processes if p.name != "extractor"))
    missing = unproduced_inputs(partial)
    assert {m.split(" ")[0] for m in missing} == {"dispatcher.workers", "dispatcher.results",
                                                   "dispatcher.result_masks"}, missing


def test_manifest_ports_are_checked(tmp_path):
    """A port's kind fits its direction, tokens carry no type, every other port one (or `any`)."""
    from shared.apps.manifests import load_manifest

    head = "name: x\nentry: a:b\nconfig: c:d\n"
    for body, match in (("inputs: {t: {key: k, kind: token}}", "not one of"),
                        ("outputs: {t: {key: k, kind: token, type: Heartbeat}}", "carries no message"),
                        ("outputs: {t: {key: k}}", "needs `type`"),
                        ("outputs: {t: {key: k, type: Nope}}", "not a message type"),
                        ("outputs: {t: {key: k, type: Heartbeat, kinds: put}}", "unknown keys")):
        (tmp_path / "node.yaml").write_text(head + body + "\n")
        with pytest.raises(ValueError, match=match):
            load_manifest(tmp_path / "node.yaml")


def test_a_deployment_file_names_what_is_wrong(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nprocesses:\n  cam: {service: no-such-service}\n")
    with pytest.raises(ValueError, match="no-such-service"):
        load_deployment(bad)
    bad.write_text("name: x\nprocesses:\n  sim: {service: sim, config: deploy/services/missing.yaml}\n")
    with pytest.raises(ValueError, match="missing.yaml"):
        load_deployment(bad)
    for nice in ("-5", "20", "'5'"):  # only ever a lower priority, as an integer
        bad.write_text(f"name: x\nprocesses:\n  sim: {{service: sim, nice: {nice}}}\n")
        with pytest.raises(ValueError, match="nice must be an integer in 0…19"):
            load_deployment(bad)
    # The default deployment yields the cores to the physics and the arm: perception runs nicer.
    dep = load_deployment("deploy/sim.yaml")
    assert {p.name: p.nice for p in dep.processes if p.nice} == {"extractor": 5, "fusion": 5, "tracker": 5}


def test_make_demo_runs_the_default_deployment_over_zenoh():
    import shlex

    from tests.test_deploy_bench import _make_rules

    _, recipe = _make_rules((REPO / "Makefile").read_text())["demo"]
    tokens = shlex.split(recipe[-1])
    assert tokens[0:2] == [".venv/bin/d3f", "up"]  # headless without MUJOCO_GL: d3f picks EGL itself
    assert tokens[tokens.index("--config") + 1] == "deploy/sim.yaml" and "--episode" in tokens


# -- synthetic frame sets ------------------------------------------------------------------------------------
def _frames(views, stamp_ns: int, seq: int, rig: str, depth_scale: float = 1.0) -> dict:
    return {(v.camera_id, "rgbd"): RgbdFrame(rig=rig, seq=seq, stamp_ns=stamp_ns, camera_id=v.camera_id,
                                             color=v.color, depth=(v.depth_m * depth_scale).astype(np.float32),
                                             intrinsics=v.intrinsics, world_to_camera=v.world_to_camera)
            for v in views}


def _keypoints(views, segs, stamp_ns: int, rig: str, per_instance: int = 15) -> KeypointSet:
    """Surface points of each instance seen by the first camera (its depth back-projected to the world), with
    their colour as descriptors: what fusion would publish with colour features, without the field search."""
    v, seg = views[0], segs[0]
    c2w = np.linalg.inv(v.world_to_camera)
    ids = np.array(sorted(int(i) for i in np.unique(seg) if i > 0), np.int32)
    pts, inst, feats = [], [], []
    for k, i in enumerate(ids, start=1):
        rows, cols = np.nonzero((seg == i) & (v.depth_m > 0))
        pick = np.linspace(0, len(rows) - 1, per_instance).astype(int)
        r, c = rows[pick], cols[pick]
        z = v.depth_m[r, c]
        cam = np.stack([(c - v.intrinsics[0, 2]) / v.intrinsics[0, 0] * z,
                        (r - v.intrinsics[1, 2]) / v.intrinsics[1, 1] * z, z], 1)
        pts.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
        inst.append(np.full(per_instance, k, np.int32))
        feats.append(v.color[r, c].astype(np.float32) / 255.0)
    return KeypointSet(rig=rig, seq=7, stamp_ns=stamp_ns, labels=[f"obj{i}" for i in ids],
                       points=np.concatenate(pts).astype(np.float32), instance=np.concatenate(inst),
                       feats=np.concatenate(feats), instance_ids=ids * 10)


@pytest.fixture(scope="module")
def synth_keypoints(synth_scene):
    """The synthetic scene's keypoints."""
    scene, views, segs = synth_scene
    return _keypoints(views, segs, 0, "t")


def _restamp(ks: KeypointSet, stamp_ns: int, rig: str) -> KeypointSet:
    return dataclasses.replace(ks, stamp_ns=stamp_ns, rig=rig)


# -- the tracker stage ---------------------------------------------------------------------------------------
def test_tracker_stage_tracks_loses_and_reinitialises(synth_scene, synth_keypoints):
    from shared.pipeline.tracker import TrackerServiceConfig, TrackerStage

    scene, views, segs = synth_scene
    cams = [v.camera_id for v in views]
    stage = TrackerStage(TrackerServiceConfig(rig="t", cameras=cams, tracking={"max_iters": 4}))
    t0 = 100 * SEC
    ks = _restamp(synth_keypoints, t0, "t")
    assert stage.step(t0, _frames(views, t0, 1, "t")).track is None  # no keypoints yet
    stage.offer_keypoints(ks)
    first = stage.step(t0, _frames(views, t0, 1, "t"))
    assert first.reinitialised and first.track.source_seq == ks.seq
    np.testing.assert_allclose(first.track.points, ks.points)
    np.testing.assert_array_equal(first.track.source_instance_ids, ks.instance_ids)  # producer ids kept
    assert first.track.feats.shape == ks.feats.shape

    later = stage.step(t0 + SEC, _frames(views, t0 + SEC, 2, "t"))  # the same scene a second later
    assert later.track is not None and not later.lost and later.track.stamp_ns == t0 + SEC
    assert np.abs(later.track.points - ks.points).max() < 0.01  # nothing moved: the points stay (m)

    blind = stage.step(t0 + 2 * SEC, _frames(views, t0 + 2 * SEC, 3, "t", depth_scale=0.0))  # no depth anywhere
    assert blind.lost and blind.track is None and "seen" in blind.note
    # Keypoints captured before the loss would be lost the same way: wait for newer ones.
    assert stage.step(t0 + 3 * SEC, _frames(views, t0 + 3 * SEC, 4, "t")).track is None
    stage.offer_keypoints(dataclasses.replace(ks, seq=8, stamp_ns=t0 + 4 * SEC))
    again = stage.step(t0 + 4 * SEC, _frames(views, t0 + 4 * SEC, 5, "t"))
    assert again.reinitialised and again.track.source_seq == 8 and stage.losses == 1


def test_tracker_from_bus_features_equals_local_features(synth_scene, synth_keypoints):
    """features: bus (the pool's FeatureMaps, through the codec, filed with the frames) tracks exactly as the
    same backend computed inside the tracker; the set needs the maps, and maps of two backends are refused."""
    import torch

    from shared.codec import decode, encode
    from shared.core.fusion import DescriptorField
    from shared.messages import FeatureMap
    from shared.perception.features import DaisyFeatures
    from shared.pipeline.extraction import Extractor, ExtractorServiceConfig
    from shared.pipeline.tracker import TrackerServiceConfig, TrackerStage

    scene, views, segs = synth_scene
    cams = [v.camera_id for v in views]
    spec = {"type": "daisy", "stride": 8}
    ref = DescriptorField(views)
    ref.add_layer("feats", [DaisyFeatures(stride=8).extract(v.color).feats for v in views])
    t0 = 100 * SEC
    ks = _restamp(synth_keypoints, t0, "t")
    ks = dataclasses.replace(ks, feats=ref.evaluate(torch.as_tensor(ks.points), layers=["feats"]).layers["feats"].numpy())
    ex = Extractor(ExtractorServiceConfig(features=spec, feature_dtype="float32"))

    def with_maps(frames):
        out = dict(frames)
        for cam in cams:
            out[(cam, "features")] = decode(encode(ex(frames[(cam, "rgbd")])[0]))
        return out

    bus_cfg = TrackerServiceConfig(rig="t", cameras=cams, features="bus", tracking={"max_iters": 4})
    assert bus_cfg.parts() == ("rgbd", "features") and TrackerServiceConfig().parts() == ("rgbd",)
    with pytest.raises(ValueError, match="features must be"):
        TrackerServiceConfig(features="daisy").validate()
    stages = {"bus": TrackerStage(bus_cfg),
              "local": TrackerStage(TrackerServiceConfig(rig="t", cameras=cams, features=spec, tracking={"max_iters": 4}))}
    assert stages["bus"].backend is None
    tracks = {}
    for name, stage in stages.items():
        stage.offer_keypoints(ks)
        assert stage.step(t0, _frames(views, t0, 1, "t")).reinitialised
        frames = _frames(views, t0 + SEC, 2, "t")
        out = stage.step(t0 + SEC, with_maps(frames) if name == "bus" else frames)
        assert out.track is not None and not out.lost, out.note
        tracks[name] = out.track
    np.testing.assert_allclose(tracks["bus"].points, tracks["local"].points, atol=1e-6)
    np.testing.assert_allclose(tracks["bus"].transforms, tracks["local"].transforms, atol=1e-6)
    assert abs(tracks["bus"].loss - tracks["local"].loss) < 1e-6
    assert np.abs(tracks["bus"].points - ks.points).max() < 0.01  # nothing moved
    bad = with_maps(_frames(views, t0 + 2 * SEC, 3, "t"))
    m = bad[(cams[1], "features")]
    bad[(cams[1], "features")] = FeatureMap(camera_id=m.camera_id, backend="dinov2", scale=m.scale, feats=m.feats)
    with pytest.raises(ValueError, match="differ in backend"):
        stages["bus"].step(t0 + 2 * SEC, bad)


# -- the planner's loop with a scripted arm ------------------------------------------------------------------
class ScriptedIO:
    """A LoopIO whose arm executes every motion at once (or refuses the one labelled `refuse`), and whose
    scene yields a new track whenever the arm has come home."""

    def __init__(self, track: Track, goal: Goal, refuse: str = ""):
        self.sent: list[ArmCommand] = []
        self.statuses: list[LoopStatus] = []
        self.plans = []
        self.errors: list[ErrorReport] = []
        self.reported: list[str] = []
        self.refuse = refuse
        self._track, self._goal = track, goal
        self.executed = 0
        self.moved = False

    def _state(self):
        return ArmState(rig="p", stamp_ns=time.time_ns(), mode="ready", commands_executed=self.executed,
                        joint_positions=np.zeros(7), joint_velocities=np.zeros(7), tcp_pose=np.eye(4))

    def now_ns(self):
        return time.time_ns()

    def sleep(self, seconds):
        pass  # nothing here moves by itself

    def send(self, cmd):
        self.sent.append(cmd)
        if self.refuse and self.refuse in cmd.source:
            self.errors.append(ErrorReport(rig="p", source="arm", stamp_ns=time.time_ns(),
                                           message=f"{cmd.kind} refused: outside the box"))
            return
        if cmd.kind != "gripper":
            self.executed += 1
        if cmd.kind == "joint_position":  # home: the next capture shows the new scene
            self.moved = True

    def arm_state(self):
        return self._state()

    def frame_set(self, cameras, timeout_s):
        return None  # no cameras here: the goal camera is used as given

    def arm_errors_since(self, stamp_ns):
        return [e for e in self.errors if e.stamp_ns >= stamp_ns]

    def track_after(self, stamp_ns, timeout_s):
        if self.moved:
            self.moved = False
            self._track = dataclasses.replace(self._track, seq=self._track.seq + 1, stamp_ns=time.time_ns())
        return self._track if self._track.stamp_ns >= stamp_ns else None

    def goal(self):
        return self._goal

    def publish_plan(self, plan):
        self.plans.append(plan)

    def publish_status(self, status):
        self.statuses.append(status)

    def report_error(self, message):
        self.reported.append(message)


def _plan_and_inputs():
    from shared.core.planning import ACTION_PICK_PLACE, PlanResult
    from shared.robot.primitives import top_down_pose

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.05, 0.05, (12, 2)) + [0.1, 0.0], np.full(12, 0.03)]
    track = Track(rig="p", seq=1, stamp_ns=time.time_ns(), points=pts, instance=np.ones(12, np.int32),
                  transforms=np.eye(4)[None], instance_ids=np.array([1], np.int32),
                  feats=rng.uniform(0, 1, (12, 3)).astype(np.float32), source_instance_ids=np.array([5], np.int32))
    k = np.array([[500.0, 0, 31.5], [0, 500, 23.5], [0, 0, 1]])
    w2c = np.eye(4)
    w2c[:3, 3] = [0, 0, 1.0]
    goal = Goal(rig="p", labels=["box"], image=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), intrinsics=k,
                world_to_camera=w2c, label_map=np.full((48, 64), 5, np.int32))
    grasp, place = top_down_pose([0.1, 0.0, 0.03]), top_down_pose([0.0, 0.15, 0.03])
    return track, goal, grasp, place, lambda planner: PlanResult(
        "action", ACTION_PICK_PLACE, planner.encode(1, grasp, place)[None], np.stack([grasp, place])[None],
        pts[None], 100.0, np.array([10.0]))


def _two_instances():
    """_plan_and_inputs with a second instance 12 cm beside the first (producer ids 5 and 7, each the goal
    id of one half of the goal image)."""
    track, goal, grasp, place, make_plan = _plan_and_inputs()
    pts = np.concatenate([track.points, track.points + [0.0, 0.12, 0.0]])
    track = dataclasses.replace(track, points=pts, instance=np.repeat(np.array([1, 2], np.int32), 12),
                                transforms=np.stack([np.eye(4)] * 2), instance_ids=np.array([1, 2], np.int32),
                                feats=np.concatenate([track.feats] * 2), source_instance_ids=np.array([5, 7], np.int32))
    label_map = np.full((48, 64), 5, np.int32)
    label_map[:, 32:] = 7
    return track, dataclasses.replace(goal, label_map=label_map), grasp, place, make_plan


def _l_shape(n_per_side: int) -> np.ndarray:
    """Points (N, 3) world metres on an L-shaped plate 3 cm above the table (no symmetry to confuse a fit)."""
    xs, ys = np.meshgrid(np.linspace(-0.05, 0.05, 2 * n_per_side), np.linspace(-0.03, 0.03, n_per_side))
    pts = np.c_[xs.ravel(), ys.ravel()]
    pts = pts[(pts[:, 0] < 0.0) | (pts[:, 1] < 0.0)]
    return np.c_[pts, np.full(len(pts), 0.03)]


def test_planner_goal_pixels_come_from_the_registration_against_the_goal_mask():
    """An L-shaped object turned by 40° and moved 6 cm: the goal mask is its silhouette at the goal pose and
    the goal image colours its two arms differently. With the registration, every keypoint's goal pixel is
    where that keypoint appears in the goal image; Eq. 9 alone with colour descriptors cannot tell the
    points of one arm apart, so its goal pixels are far worse."""
    import cv2

    from shared.core.objective import project
    from shared.pipeline.planner import GoalModel, PlannerServiceConfig

    k = np.array([[400.0, 0, 159.5], [0, 400, 119.5], [0, 0, 1]])
    w2c = np.diag([1.0, -1.0, -1.0, 1.0])  # looking straight down from 0.8 m
    w2c[:3, 3] = [0, 0, 0.8]
    theta, shift = np.radians(40), np.array([0.06, -0.02, 0.0])
    rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    dense = _l_shape(60)
    at_goal = dense @ rot.T + shift
    uv_dense = np.round(project(at_goal, k, w2c)[0]).astype(int)
    label_map = np.zeros((240, 320), np.int32)
    label_map[uv_dense[:, 1], uv_dense[:, 0]] = 5
    label_map = 5 * cv2.morphologyEx((label_map > 0).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(np.int32)
    image = np.full((240, 320, 3), 40, np.uint8)
    long_arm = dense[:, 1] < 0.0
    image[uv_dense[long_arm, 1], uv_dense[long_arm, 0]] = (220, 40, 40)
    image[uv_dense[~long_arm, 1], uv_dense[~long_arm, 0]] = (40, 40, 220)
    goal = Goal(rig="p", labels=["plate"], image=image, intrinsics=k, world_to_camera=w2c, label_map=label_map)

    pts = _l_shape(8)
    colour = np.where((pts[:, 1] < 0.0)[:, None], [220, 40, 40], [40, 40, 220]).astype(np.float32) / 255.0
    track = Track(rig="p", seq=1, stamp_ns=1, points=pts, instance=np.ones(len(pts), np.int32),
                  transforms=np.eye(4)[None], instance_ids=np.array([1], np.int32), feats=colour,
                  source_instance_ids=np.array([5], np.int32))
    truth = project(pts @ rot.T + shift, k, w2c)[0]
    errors = {}
    for registration in (True, False):
        cfg = PlannerServiceConfig(rig="p", registration=registration, goal_stride=1)
        cost = GoalModel(cfg, goal).cost(track)
        assert cost.num_points == len(pts)
        errors[registration] = np.linalg.norm(cost.goal_uv - truth, axis=1)
    assert np.median(errors[True]) < 2.0 and errors[True].max() < 5.0, errors[True]
    assert np.median(errors[False]) > 3 * np.median(errors[True]), (np.median(errors[False]), np.median(errors[True]))


def test_planner_loop_sends_each_action_as_arm_commands_and_replans_from_fresh_tracks():
    from shared.pipeline.planner import ClosedLoop, PlannerServiceConfig

    track, goal, grasp, place, make_plan = _plan_and_inputs()
    io = ScriptedIO(track, goal)
    loop = ClosedLoop(PlannerServiceConfig(rig="p", max_actions=2, settle_s=0.0, gripper_wait_s=0.01), io)
    seen = []

    def plan(points, instance, cost, q, push_only=()):
        seen.append(io._track.seq)
        assert cost.num_points == len(points)  # the Eq. 10 cost over the track's keypoints
        return make_plan(loop.planner)

    loop.planner.plan = plan  # the loop is under test here, not the optimiser
    final = loop.run()
    assert final.state == "limit" and final.actions_executed == 2
    assert seen == [1, 2, 3]  # replanned each time from the track captured after the arm came home
    kinds = [c.kind for c in io.sent[:10]]
    assert kinds == ["gripper", "cartesian_pose", "cartesian_pose", "gripper", "cartesian_pose", "cartesian_pose",
                     "cartesian_pose", "gripper", "cartesian_pose", "joint_position"]
    descend = io.sent[2]
    np.testing.assert_allclose(loop.mount.to_world(descend.pose), grasp, atol=1e-9)  # sent in the base frame
    np.testing.assert_allclose(loop.mount.to_world(io.sent[6].pose), place, atol=1e-9)
    assert io.sent[3].gripper_opening_m == 0.0 and io.sent[7].gripper_opening_m > 0.0
    # Descend, lift, descend to the place and retreat with the part at contact speed; approach and transfer not.
    scales = [c.max_velocity_scale for c in io.sent[:9] if c.kind == "cartesian_pose"]
    assert scales == [1.0, 0.35, 0.35, 1.0, 0.35, 0.35], scales
    np.testing.assert_array_equal(io.sent[9].joint_positions, np.zeros(7))  # home: where the arm started
    assert [s.state for s in io.statuses][-1] == "limit" and len(io.plans) == 3


@pytest.mark.parametrize("off_px, left", [(6.0, True), (12.0, False)])
def test_planner_loop_leaves_an_instance_its_corrections_do_not_improve(monkeypatch, off_px, left):
    """Instance 1 stays off_px from its goal whatever the arm does. Near its goal (within correction_px, 8 px)
    it is left where it is after two corrections that do not lower its error (its keypoints weigh nothing in
    the cost), instance 2 still counts; 12 px off it is corrected until the budget is spent."""
    from shared.core.objective import ReprojectionCost, project
    from shared.pipeline.planner import ClosedLoop, GoalModel, PlannerServiceConfig

    track, goal, grasp, place, make_plan = _two_instances()

    def px_off(self, tr, priors=None):
        uv = project(np.asarray(tr.points, float), self.intrinsics, self.world_to_camera)[0] + [off_px, 0.0]
        return ReprojectionCost(self.intrinsics, self.world_to_camera, uv, np.ones(len(uv)), self.goal.image.shape[:2])

    monkeypatch.setattr(GoalModel, "cost", px_off)
    io = ScriptedIO(track, goal)
    # The deployment's 3 px goal tolerance (the planner's default is 6): 6 px off is not at the goal.
    loop = ClosedLoop(PlannerServiceConfig(rig="p", max_actions=4, settle_s=0.0, gripper_wait_s=0.01,
                                           planning={"tolerance_px": 3.0}), io)
    weights = []

    def plan(points, instance, cost, q, push_only=()):
        weights.append((cost.weights[instance == 1].max(), cost.weights[instance == 2].min()))
        return make_plan(loop.planner)  # always instance 1

    loop.planner.plan = plan
    final = loop.run()
    assert final.state == "limit" and len(weights) == 5, weights
    assert weights[:2] == [(1.0, 1.0), (1.0, 1.0)]  # one correction that did not help: still counted
    if left:
        assert all(w == (0.0, 1.0) for w in weights[2:]), weights
        assert loop.set_aside == {5}  # by its goal id (here the producers' id), which survives re-initialisations
    else:
        assert all(w == (1.0, 1.0) for w in weights), weights
        assert loop.set_aside == set()


def test_an_instance_seen_at_its_goal_stays_settled_until_it_moves_or_reads_far_off(monkeypatch):
    """Instance 1 reads 2 px from its goal at the first look (within the 3 px tolerance: settled), then 5 and
    5.5 px without moving (look-to-look noise under settled_px, 6 px: it stays settled and weighs nothing),
    then 7 px (unsettled: it counts again). Settled at 2 px, then moved by 1 cm, it counts again whatever its
    error reads; and so it does when the instance an action moved lands 1 cm beside it. Instance 2, 10 px
    off throughout (every action is on it), always counts."""
    from shared.core.objective import ReprojectionCost, project
    from shared.pipeline.planner import ClosedLoop, GoalModel, PlannerServiceConfig

    track, goal, grasp, place, make_plan = _two_instances()

    def run(first_px: list, move_at: int | None = None, settled_px: float = 6.0, land_beside_at: int | None = None):
        reads = iter(first_px)

        def px_off(self, tr, priors=None):
            uv = project(np.asarray(tr.points, float), self.intrinsics, self.world_to_camera)[0]
            inst = np.asarray(tr.instance)
            uv[inst == 1] += [next(reads), 0.0]
            uv[inst == 2] += [10.0, 0.0]
            return ReprojectionCost(self.intrinsics, self.world_to_camera, uv, np.ones(len(uv)),
                                    self.goal.image.shape[:2])

        monkeypatch.setattr(GoalModel, "cost", px_off)
        io = ScriptedIO(track, goal)
        loop = ClosedLoop(PlannerServiceConfig(rig="p", max_actions=len(first_px) - 1, settle_s=0.0,
                                               gripper_wait_s=0.01, set_aside_after=0, settled_px=settled_px,
                                               planning={"tolerance_px": 3.0}), io)
        counted = []

        def plan(points, instance, cost, q, push_only=()):
            counted.append((cost.weights[instance == 1].max() > 0, cost.weights[instance == 2].min() > 0))
            if move_at is not None and len(counted) == move_at:  # the next look sees instance 1 moved
                moved = np.array(io._track.points, copy=True)
                moved[np.asarray(io._track.instance) == 1] += [0.01, 0.0, 0.0]
                io._track = dataclasses.replace(io._track, points=moved)
            if land_beside_at is not None and len(counted) == land_beside_at:  # instance 2 set down 1 cm beside it
                moved = np.array(io._track.points, copy=True)
                one, two = np.asarray(io._track.instance) == 1, np.asarray(io._track.instance) == 2
                moved[two, 1] += moved[one, 1].max() + 0.01 - moved[two, 1].min()
                io._track = dataclasses.replace(io._track, points=moved)
            # The action is on instance 2 (the one far off): instance 1 is left alone.
            return dataclasses.replace(make_plan(loop.planner), actions=loop.planner.encode(2, grasp, place)[None])

        loop.planner.plan = plan
        loop.run()
        return counted

    assert run([2.0, 5.0, 5.5, 7.0, 2.5]) == [(False, True), (False, True), (False, True), (True, True),
                                               (False, True)]
    assert run([2.0, 2.0, 2.0], move_at=1) == [(False, True), (True, True), (False, True)]
    # Instance 2 (the one acted on) set down within settled_contact_m (2 cm) of it: it may have been touched.
    assert run([2.0, 5.0, 5.0], land_beside_at=1) == [(False, True), (True, True), (True, True)]
    # Off (settled_px 0): what it reads is what counts, every time.
    assert run([2.0, 5.0, 5.5], settled_px=0.0) == [(True, True)] * 3


def test_planner_loop_pushes_an_instance_its_picks_do_not_move():
    """Every pick is carried out but the object stays where it was (the track does not move): after
    grasp_retries such picks the planner is asked to push that instance instead."""
    from shared.core.planning import ACTION_PICK_PLACE, PlanResult
    from shared.pipeline.planner import ClosedLoop, PlannerServiceConfig

    track, goal, grasp, place, _ = _plan_and_inputs()
    io = ScriptedIO(track, goal)
    loop = ClosedLoop(PlannerServiceConfig(rig="p", max_actions=4, grasp_retries=2, settle_s=0.0,
                                           gripper_wait_s=0.01, refine_goal_camera=False), io)
    asked = []

    def plan(points, instance, cost, q, push_only=()):
        asked.append(set(push_only))
        moved = np.asarray(points) + [0.0, 0.15, 0.0]  # the plan means to carry it 15 cm
        return PlanResult("action", ACTION_PICK_PLACE, loop.planner.encode(1, grasp, place)[None],
                          np.stack([grasp, place])[None], moved[None], 100.0, np.array([10.0]))

    loop.planner.plan = plan
    final = loop.run()
    assert final.state == "limit"
    assert asked == [set(), set(), {1}, {1}, {1}], asked  # two missed picks, then pushes of instance 1
    assert loop.push_only == {5}  # known by its goal id


class FingersIO(ScriptedIO):
    """ScriptedIO whose fingers, after a gripper command, close by 2 mm per 0.1 s of `sleep` for `moving_s`
    (then they rest on the part), and whose arm is e-stopped once `estop_after_s` of sleep have passed."""

    def __init__(self, track, goal, moving_s: float, estop_after_s: float = float("inf"), known: bool = True):
        super().__init__(track, goal)
        self.moving_s, self.estop_after_s, self.known = moving_s, estop_after_s, known
        self.slept_s, self.opening_m = 0.0, 0.08

    def sleep(self, seconds):
        moving = max(0.0, min(seconds, self.moving_s - self.slept_s))
        self.opening_m = max(0.0, self.opening_m - 0.02 * moving)
        self.slept_s += seconds

    def _state(self):
        estop = self.slept_s >= self.estop_after_s
        return dataclasses.replace(super()._state(), gripper_opening_m=self.opening_m, estop=estop,
                                   mode="estop" if estop else "ready", gripper_known=self.known)


@pytest.mark.parametrize("moving_s, waited_s", [(0.5, 0.8), (1.5, 1.6), (9.0, 2.8)])
def test_a_gripper_step_waits_until_the_fingers_have_stopped(moving_s, waited_s):
    """At least gripper_wait_s (0.8 s); fingers still closing then are waited for until they stop (one still
    0.1 s look after they do), at most gripper_timeout_s (2 s) more; an e-stop during the wait fails it; with
    no gripper reporting, the wait is gripper_wait_s."""
    from shared.pipeline.planner import ActionFailed, ClosedLoop, PlannerServiceConfig, Step

    track, goal, *_ = _plan_and_inputs()
    io = FingersIO(track, goal, moving_s)
    loop = ClosedLoop(PlannerServiceConfig(rig="p", gripper_wait_s=0.8, gripper_timeout_s=2.0), io)
    loop.execute(Step("gripper", "close", opening_m=0.0))
    assert io.slept_s == pytest.approx(waited_s, abs=1e-6)
    assert io.sent[-1].kind == "gripper" and io.sent[-1].gripper_opening_m == 0.0
    io = FingersIO(track, goal, moving_s=9.0, estop_after_s=1.15)
    loop = ClosedLoop(PlannerServiceConfig(rig="p", gripper_wait_s=0.8, gripper_timeout_s=2.0), io)
    with pytest.raises(ActionFailed, match="e-stop"):
        loop.execute(Step("gripper", "close", opening_m=0.0))
    assert io.slept_s == pytest.approx(1.2, abs=1e-6)
    io = FingersIO(track, goal, moving_s, known=False)
    ClosedLoop(PlannerServiceConfig(rig="p", gripper_wait_s=0.8), io).execute(Step("gripper", "open", opening_m=0.08))
    assert io.slept_s == pytest.approx(0.8, abs=1e-6)


def test_goal_instances_are_matched_by_descriptor_when_the_producers_ids_are_not_the_goals():
    """Masks from a segmenter number instances their own way (1, 2); the goal's label map uses 5 and 7. Each
    instance is the goal instance whose mean colour in the goal image is nearest to its keypoints' mean."""
    from shared.pipeline.planner import GoalModel, PlannerServiceConfig

    track, goal, *_ = _plan_and_inputs()
    pts = np.concatenate([track.points, track.points + [0.0, 0.1, 0.0]])
    blue, red = np.array([0.1, 0.1, 0.9], np.float32), np.array([0.9, 0.1, 0.1], np.float32)
    track = dataclasses.replace(track, points=pts, instance=np.repeat(np.array([1, 2], np.int32), 12),
                                transforms=np.stack([np.eye(4)] * 2), instance_ids=np.array([1, 2], np.int32),
                                feats=np.repeat(np.stack([blue, red]), 12, axis=0),
                                source_instance_ids=np.array([1, 2], np.int32))
    image = np.zeros((48, 64, 3), np.uint8)
    label_map = np.zeros((48, 64), np.int32)
    image[:, :32], label_map[:, :32] = (230, 25, 25), 5
    image[:, 32:], label_map[:, 32:] = (25, 25, 230), 7
    model = GoalModel(PlannerServiceConfig(rig="p", goal_stride=1), dataclasses.replace(goal, image=image,
                                                                                        label_map=label_map))
    assert model.goal_ids(track) == {1: 7, 2: 5}
    masks = model.instance_masks(track)
    assert masks[1][:, 32:].all() and not masks[1][:, :32].any()
    # Producer ids that are the goal's own are kept as they are.
    own = dataclasses.replace(track, source_instance_ids=np.array([5, 7], np.int32))
    assert model.goal_ids(own) == {1: 5, 2: 7}


def test_planner_loop_looks_again_after_a_refused_action_and_ends_failed_when_refusals_go_on():
    """The arm refuses one command of every action: each time the loop sends the arm home, reports it and
    plans again from a fresh look; after max_failed_actions refusals in a row it ends `failed`."""
    from shared.pipeline.planner import ClosedLoop, PlannerServiceConfig

    track, goal, grasp, place, make_plan = _plan_and_inputs()
    io = ScriptedIO(track, goal, refuse="descend_place")
    loop = ClosedLoop(PlannerServiceConfig(rig="p", max_actions=5, max_failed_actions=2, settle_s=0.0,
                                           gripper_wait_s=0.01), io)
    loop.planner.plan = lambda *a, **kw: make_plan(loop.planner)
    final = loop.run()
    assert final.state == "failed" and "descend_place" in final.reason and "refused" in final.reason
    assert final.actions_executed == 1 and len(io.plans) == 2  # one refused attempt counted, the second ended it
    homes = [i for i, c in enumerate(io.sent) if c.kind == "joint_position"]
    refused = [i for i, c in enumerate(io.sent) if "descend_place" in c.source]
    assert len(refused) == 2 and all(any(h > r for h in homes) for r in refused)  # home after each refusal
    assert sum("not carried out" in m for m in io.reported) == 1  # the first: reported, then looked again


# -- services over Zenoh -------------------------------------------------------------------------------------
class Hub:
    """A test's own session: the others connect to it; it records heartbeats, errors and chosen keys."""

    def __init__(self, rig: str, connect: int | None = None):
        self.port = free_port()
        self.rig = rig
        self.bus = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{self.port}"],
                                 connect=[] if connect is None else [f"tcp/127.0.0.1:{connect}"]), rig, "test")
        self.beats: list[tuple[float, Heartbeat]] = []
        self.errors: list[ErrorReport] = []
        self.got: dict[str, list] = {}
        self.bus.subscribe(keys.all_heartbeats(rig), lambda k, m: self.beats.append((time.monotonic(), m)),
                           expected=Heartbeat)
        self.bus.subscribe(keys.all_errors(rig), lambda k, m: self.errors.append(m), expected=ErrorReport)

    def record(self, key: str, cls, history: bool = False) -> list:
        out = self.got.setdefault(key, [])
        self.bus.subscribe(key, lambda k, m: out.append(m), expected=cls, history=history)
        return out

    def peer(self) -> BusConfig:
        return BusConfig(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{self.port}"])

    def beat(self, service: str, since: float = 0.0, pred=lambda m: True):
        for t, m in list(self.beats):
            if m.service == service and t >= since and pred(m):
                return t, m
        return None

    def errors_from(self, service: str) -> list[str]:
        return [e.message for e in self.errors if e.source == service]


class Services:
    """Service `run` functions in threads, each with its own stop event."""

    def __init__(self):
        self.threads: dict[str, tuple[threading.Thread, threading.Event]] = {}

    def start(self, name: str, run, cfg):
        stop = threading.Event()
        t = threading.Thread(target=run, args=(cfg, stop), name=name, daemon=True)
        t.start()
        self.threads[name] = (t, stop)

    def stop(self, name: str) -> None:
        t, stop = self.threads.pop(name)
        stop.set()
        t.join(10)
        assert not t.is_alive(), f"{name} did not stop"

    def stop_all(self) -> None:
        for name in list(self.threads):
            self.stop(name)


@pytest.fixture
def services():
    s = Services()
    yield s
    s.stop_all()


def test_fusion_and_tracker_turn_degraded_naming_the_stale_camera(services):
    from shared.drivers.camera import CameraServiceConfig
    from services.camera.service import run as run_camera
    from services.fusion.service import run as run_fusion
    from services.tracker.service import run as run_tracker
    from shared.pipeline.fusion import FusionServiceConfig
    from shared.pipeline.tracker import TrackerServiceConfig

    hub = Hub("stale")
    try:
        services.start("camera", run_camera, CameraServiceConfig(rig="stale", rate_hz=5.0, bus=hub.peer()))
        services.start("fusion", run_fusion, FusionServiceConfig(rig="stale", per_instance=5, stale_after_s=0.5,
                                                                 bus=hub.peer()))
        services.start("tracker", run_tracker, TrackerServiceConfig(rig="stale", stale_after_s=0.5,
                                                                    tracking={"max_iters": 2}, bus=hub.peer()))
        assert wait_for(lambda: hub.beat("fusion", pred=lambda m: m.status == "ok") and
                        hub.beat("tracker", pred=lambda m: m.status == "ok"), 30), hub.beats[-6:]
        services.stop("camera")
        stopped = time.monotonic()

        def degraded(service):
            return hub.beat(service, stopped, lambda m: m.status == "degraded" and "rgbd stale" in m.detail)

        assert wait_for(lambda: degraded("fusion") and degraded("tracker"), 10), hub.beats[-6:]
        for service in ("fusion", "tracker"):
            t, beat = degraded(service)
            assert t - stopped <= 2.0, (service, t - stopped, beat.detail)
    finally:
        hub.bus.close()


def test_fusion_goes_on_when_a_camera_restarts_its_counter(services, synth_scene):
    from services.fusion.service import run as run_fusion
    from shared.pipeline.fusion import FusionServiceConfig

    scene, views, segs = synth_scene
    hub = Hub("restart")
    sets = hub.record(keys.keypoints("restart"), KeypointSet)
    try:
        services.start("fusion", run_fusion, FusionServiceConfig(rig="restart", cameras=[v.camera_id for v in views],
                                                                 per_instance=5, bus=hub.peer()))
        assert wait_for(lambda: hub.beat("fusion"), 15)
        # It beats while it starts: the subscriptions its one-off frame sets need are waited for themselves.
        assert wait_subscribed(hub.bus.session, keys.rgbd("restart", views[0].camera_id),
                               keys.masks("restart", views[0].camera_id))

        def send(seq):
            stamp = time.time_ns()
            for v, s in zip(views, segs):
                publish_frame(Lossless(hub.bus), "restart", seq, stamp, v.camera_id, v.color, v.depth_m,
                              v.intrinsics, v.world_to_camera, s)
            return stamp

        first = send(500)
        assert wait_for(lambda: len(sets) >= 1, 30)
        restarted = send(1)  # the cameras restarted: seq 1 again, far below 500
        assert wait_for(lambda: len(sets) >= 2, 30), hub.errors_from("fusion")
        assert [s.stamp_ns for s in sets[:2]] == [first, restarted]
    finally:
        hub.bus.close()


def test_tracker_and_planner_report_malformed_input_and_keep_going(services, synth_scene, synth_keypoints):
    from services.planner.service import run as run_planner
    from services.tracker.service import run as run_tracker
    from shared.pipeline.planner import PlannerServiceConfig
    from shared.pipeline.tracker import TrackerServiceConfig

    scene, views, segs = synth_scene
    rig = "bad"
    hub = Hub(rig)
    tracks = hub.record(keys.tracks(rig), Track)
    statuses = hub.record(keys.loop_status(rig), LoopStatus, history=True)
    try:
        services.start("tracker", run_tracker, TrackerServiceConfig(rig=rig, cameras=[v.camera_id for v in views],
                                                                    tracking={"max_iters": 2}, bus=hub.peer()))
        services.start("planner", run_planner, PlannerServiceConfig(rig=rig, bus=hub.peer()))
        assert wait_for(lambda: hub.beat("tracker") and hub.beat("planner"), 15)
        # One-off puts follow: every key they go to has its subscriber first (a heartbeat may come before).
        assert wait_subscribed(hub.bus.session, keys.keypoints(rig), keys.rgbd(rig, views[0].camera_id),
                               keys.goal(rig), keys.tracks(rig), keys.arm_state(rig))
        put = hub.bus.session.put
        for key in (keys.keypoints(rig), keys.rgbd(rig, views[0].camera_id), keys.goal(rig), keys.tracks(rig),
                    keys.arm_state(rig)):
            put(key, b"D3FM not a message")
        stamp = time.time_ns()
        no_feats = dataclasses.replace(_restamp(synth_keypoints, stamp, rig), feats=None)
        hub.bus.publish(keys.keypoints(rig), no_feats)

        def reported(service, *words):
            return any(all(w in m for w in words) for m in hub.errors_from(service))

        assert wait_for(lambda: reported("tracker", "malformed", "keypoints") or reported("tracker", "malformed"), 10)
        assert wait_for(lambda: reported("tracker", "no feats"), 10), hub.errors_from("tracker")
        assert wait_for(lambda: sum("malformed" in m for m in hub.errors_from("planner")) >= 3, 10), \
            hub.errors_from("planner")
        # Both go on: the tracker tracks good keypoints, the planner takes a good goal.
        hub.bus.publish(keys.keypoints(rig), _restamp(synth_keypoints, stamp, rig))
        time.sleep(0.3)
        for msg in _frames(views, stamp, 1, rig).values():
            hub.bus.publish(keys.rgbd(rig, msg.camera_id), msg)
        assert wait_for(lambda: len(tracks) >= 1, 20), hub.errors_from("tracker")
        k = views[0].intrinsics
        hub.bus.publish(keys.goal(rig), Goal(rig=rig, stamp_ns=time.time_ns(), labels=["a"], image=views[0].color,
                                             intrinsics=k, world_to_camera=views[0].world_to_camera))
        assert wait_for(lambda: any(s.state == "waiting" for s in statuses), 10)
        beat = hub.beat("tracker", time.monotonic())
        assert wait_for(lambda: hub.beat("tracker", time.monotonic() - 1.5), 5)  # still beating
        assert beat is None or beat[1].status in ("ok", "degraded")
    finally:
        hub.bus.close()


def test_the_arm_reports_stale_sim_state_and_holds(services, tmp_path):
    from services.arm.service import run as run_arm
    from shared.sim.service_config import SimServiceConfig
    from services.sim.service import run as run_sim
    from shared.pipeline.arm import ArmServiceConfig

    rig = "held"
    hub = Hub(rig)
    hardware = hub.record(keys.hardware_state(rig), ArmState)
    states = hub.record(keys.arm_state(rig), ArmState)
    targets = hub.record(keys.joint_target(rig), ArmCommand)
    try:
        services.start("sim", run_sim, SimServiceConfig(rig=rig, task="push", seed=1, camera_rate_hz=0,
                                                        score_period_s=0, bus=hub.peer()))
        services.start("arm", run_arm, ArmServiceConfig(rig=rig, bus=hub.peer(),
                                                        operator_socket=str(tmp_path / "arm.sock")))
        assert wait_for(lambda: hub.beat("arm", pred=lambda m: m.status == "ok"), 30), hub.beats[-4:]
        services.stop("sim")
        stopped = time.monotonic()
        held = hardware[-1].joint_positions.copy()

        def stale():
            return hub.beat("arm", stopped, lambda m: m.status == "degraded" and "hardware_state stale" in m.detail)

        assert wait_for(stale, 10), hub.beats[-4:]
        assert stale()[0] - stopped <= 2.0
        assert wait_for(lambda: any("feedback" in m and "old" in m for m in hub.errors_from("arm")), 5)
        n_targets = len(targets)
        q = held.copy()
        q[0] += 0.3
        hub.bus.publish(keys.arm_command(rig), ArmCommand(rig=rig, seq=1, stamp_ns=time.time_ns(), source="test",
                                                          kind="joint_position", joint_positions=q))
        assert wait_for(lambda: any("refused" in m and "stale" in m for m in hub.errors_from("arm")), 5), \
            hub.errors_from("arm")
        time.sleep(0.5)
        for cmd in targets[n_targets:]:  # whatever reaches the joints now holds where the arm was
            if cmd.kind == "joint_position":
                assert np.abs(cmd.joint_positions - held).max() < 0.01
        assert all(s.mode != "moving" for s in states[-5:])
    finally:
        hub.bus.close()


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


# -- the new services as processes: found, heartbeating, gone within a second of a signal ----------------------
@pytest.mark.parametrize("service,sig", [("router", "SIGINT"), ("tracker", "SIGTERM"), ("planner", "SIGINT")])
def test_new_services_heartbeat_and_stop_within_a_second(service, sig, tmp_path):
    import signal as signals

    port = free_port()
    hub = None if service == "router" else Hub("proc")
    sets = [f'listen=["tcp/127.0.0.1:{port}"]'] if hub is None else [f'bus.connect=["tcp/127.0.0.1:{hub.port}"]']
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    args = [sys.executable, "-m", "shared.cli", "service", service, "--config", f"deploy/services/{service}.yaml",
            "--set", "rig=proc"] + [a for s in sets for a in ("--set", s)]
    log = open(tmp_path / "service.log", "w")
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    if hub is None:  # a client of the router, once it listens
        assert wait_for(lambda: _listening(port), 30), "the router does not listen"
        hub = Hub("proc", connect=port)
    try:
        assert wait_for(lambda: hub.beat(service), 30), f"no heartbeat from {service}"
        t0 = time.monotonic()
        proc.send_signal(getattr(signals, sig))
        proc.wait(10)
        took = time.monotonic() - t0
        # 1 s promised (0.8 s grace, then the process exits at once); the slack is for a loaded 2-core host,
        # where the signal itself may wait for the scheduler.
        assert took < 2.5, (took, (tmp_path / "service.log").read_text()[-3000:])
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        hub.bus.close()


def test_a_node_alone_says_it_found_no_peer():
    from shared.node import Node

    node = Node("lonely", "alone", BusConfig(listen=["tcp/127.0.0.1:0"]), peer_wait_s=0.3)
    try:
        assert node.status()[0] == "starting"
        node.ready()
        assert node.status() == ("ok", "")
        time.sleep(0.4)
        assert node.status() == ("degraded", "no peer or router")
    finally:
        node.close()


def test_the_supervisor_restarts_a_crashing_process_and_stops_everything(tmp_path):
    from shared.apps.deployment import Supervisor

    dep_file = tmp_path / "crash.yaml"
    dep_file.write_text(f"""
name: crash
rig: crash
processes:
  router: {{service: router, config: {REPO}/deploy/services/router.yaml}}
  camera:
    service: camera
    config: {REPO}/deploy/services/camera.yaml
    set: ["backend={{type: dataset, path: {tmp_path}/no-such-dataset}}"]
""")
    sup = Supervisor(load_deployment(dep_file), log_dir=tmp_path / "logs")
    sup.start()
    try:
        lines: list[str] = []
        assert wait_for(lambda: lines.extend(sup.poll()) or sum("restarted" in ln for ln in lines) >= 2, 60), lines
        camera = next(p for p in sup.procs if p.name == "camera")
        assert camera.restarts >= 2 and camera.last_exit not in (None, 0)
        assert any("exited with status" in ln and "restarting in 2 s" in ln for ln in lines), lines  # back-off
        assert "no-such-dataset" in (tmp_path / "logs" / "camera.log").read_text()  # its own log says why
        assert wait_for(lambda: dict((r[0], r[2]) for r in sup.status_rows()).get("router") == "ok", 15), \
            sup.format_status()
        router = next(p for p in sup.procs if p.name == "router").proc
    finally:
        t0 = time.monotonic()
        sup.stop()
    assert router.poll() is not None and time.monotonic() - t0 < 5
    assert all(p.proc is None or p.proc.poll() is not None for p in sup.procs)


def test_a_goal_reaches_a_planner_that_starts_later(services, synth_scene):
    from services.planner.service import run as run_planner
    from shared.pipeline.planner import PlannerServiceConfig

    scene, views, segs = synth_scene
    rig = "late"
    hub = Hub(rig)
    statuses = hub.record(keys.loop_status(rig), LoopStatus, history=True)
    try:
        v = views[0]
        hub.bus.publish_latched(keys.goal(rig), Goal(rig=rig, stamp_ns=time.time_ns(), labels=["a"], image=v.color,
                                                     intrinsics=v.intrinsics, world_to_camera=v.world_to_camera))
        time.sleep(0.5)  # published, and nobody listening yet
        services.start("planner", run_planner, PlannerServiceConfig(rig=rig, bus=hub.peer()))
        # The loop starts only once it has a goal: its first status says so.
        assert wait_for(lambda: any(s.state == "waiting" for s in statuses), 20), statuses
        assert "arm state" in statuses[0].reason
    finally:
        hub.bus.close()


def test_ctrl_c_on_d3f_up_stops_every_process(tmp_path):
    import signal as signals

    dep_file = tmp_path / "small.yaml"
    dep_file.write_text(f"""
name: small
rig: small
processes:
  router: {{service: router, config: {REPO}/deploy/services/router.yaml}}
  camera: {{service: camera, config: {REPO}/deploy/services/camera.yaml, set: [rate_hz=2]}}
""")
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    up = subprocess.Popen([sys.executable, "-m", "shared.cli", "up", "--config", str(dep_file), "--logs",
                           str(tmp_path / "logs")], cwd=REPO, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    children_file = Path(f"/proc/{up.pid}/task/{up.pid}/children")
    try:
        assert wait_for(lambda: len(children_file.read_text().split()) == 2, 30)
        children = [int(p) for p in children_file.read_text().split()]
        assert wait_for(lambda: "camera.log" in os.listdir(tmp_path / "logs") and
                        "config CameraServiceConfig" in (tmp_path / "logs" / "camera.log").read_text(), 30)
        up.send_signal(signals.SIGINT)
        out, _ = up.communicate(timeout=15)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 0 and "stopped; logs:" in out, out
    for pid in children:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()


def test_a_supervised_process_runs_in_its_folder_and_stops_with_term_then_kill(tmp_path):
    """The one launcher (`d3f up`'s, the benchmark's): the child runs in `cwd` at its niceness (here 3 more
    than ours) with its output in its log; `stop` ends a process that obeys SIGTERM at once and kills one that
    ignores it after `kill_after_s`."""
    from shared.apps.deployment import Supervised

    obeys = Supervised("obeys", [sys.executable, "-c", "import os, time; print(os.getcwd(), flush=True); "
                                 "print('niceness', os.nice(0), flush=True); time.sleep(60)"],
                       tmp_path / "logs" / "obeys.log", dict(os.environ), cwd=tmp_path, nice=3)
    ignores = Supervised("ignores", [sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, "
                                     "signal.SIG_IGN); print('ign' + 'oring', flush=True); time.sleep(60)"],
                         tmp_path / "logs" / "ignores.log", dict(os.environ))
    assert obeys.pid is None and not obeys.exited()
    for p in (obeys, ignores):
        p.start()
    try:
        assert wait_for(lambda: f"\n{tmp_path}\n" in obeys.log_path.read_text(), 20), obeys.log_path.read_text()
        assert wait_for(lambda: f"niceness {os.nice(0) + 3}" in obeys.log_path.read_text(), 20)
        assert wait_for(lambda: "ignoring" in ignores.log_path.read_text(), 20)  # (the log's header has the code)
        assert obeys.pid > 0 and not obeys.exited()
        t0 = time.monotonic()
        obeys.stop(kill_after_s=10.0)
        assert obeys.exited() and obeys.proc.returncode == -15 and time.monotonic() - t0 < 5.0
        ignores.stop(kill_after_s=0.5)
        assert ignores.exited() and ignores.proc.returncode == -9
    finally:
        for p in (obeys, ignores):
            if p.proc is not None and p.proc.poll() is None:
                p.proc.kill()

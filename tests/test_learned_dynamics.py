"""The learned push dynamics: graph construction, invariances, the rigid fit, the planner interface, and an
end-to-end run (simulated pushes → training → checkpoint and loss curve → rollouts on held-out episodes
against the constant-position baseline), kept small."""

import math

import numpy as np
import pytest
import torch

from shared.core.gnn import GnnConfig, LearnedPush, ParticleGnn, rigid_fit, rollout


def scene(seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform([-0.03, -0.02, 0.0], [0.03, 0.02, 0.04], (30, 3))
    b = rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.03], (20, 3)) + [0.1, 0.05, 0.0]
    return np.vstack([a, b]), np.repeat([1, 2], [30, 20])


def test_graph_links_neighbours_roots_and_the_pusher():
    torch.manual_seed(0)
    model = ParticleGnn(GnnConfig(hidden=16, layers=2))
    pts, inst = scene()
    p = torch.as_tensor(pts, dtype=torch.float32)[None]
    a0 = torch.tensor([[-0.06, 0.0, 0.025]])
    a1 = a0 + torch.tensor([[0.01, 0.0, 0.0]])
    node, edge, snd, rcv, etype = model.build_graph(p, torch.as_tensor(inst), a0, a1)
    n, m = 50, 2
    assert node.shape == (n + m + 1, ParticleGnn.NODE_IN) and edge.shape == (len(snd), ParticleGnn.EDGE_IN)
    kp = (snd < n) & (rcv < n)
    d = np.linalg.norm(pts[snd[kp]] - pts[rcv[kp]], axis=1)
    assert (d <= model.cfg.radius_m + 1e-6).all() and not (snd[kp] == rcv[kp]).any()
    # Every keypoint talks to its own root both ways; the pusher reaches the near keypoints and both roots.
    to_root = (snd < n) & (rcv >= n) & (rcv < n + m)
    assert sorted(zip(snd[to_root].tolist(), (rcv[to_root] - n + 1).tolist())) == sorted(enumerate(inst.tolist()))
    from_pusher = snd == n + m
    reached = rcv[from_pusher]
    near = np.nonzero(np.linalg.norm(pts[:, :2] - a1[0, :2].numpy(), axis=1) <= model.cfg.pusher_radius_m)[0]
    assert sorted(reached[reached < n].tolist()) == near.tolist()
    assert sorted(reached[reached >= n].tolist()) == [n, n + 1]


def test_predictions_do_not_depend_on_where_or_which_way_the_push_happens():
    torch.manual_seed(0)
    model = ParticleGnn(GnnConfig(hidden=16, layers=2))
    pts, inst = scene()
    a0 = np.array([-0.06, 0.0, 0.025])
    a1 = a0 + [0.01, 0.003, 0.0]

    def run(tf):
        p = pts @ tf[:3, :3].T + tf[:3, 3]
        b0, b1 = (x @ tf[:3, :3].T + tf[:3, 3] for x in (a0, a1))
        with torch.no_grad():
            out = model(torch.as_tensor(p, dtype=torch.float64)[None].float(), torch.as_tensor(inst),
                        torch.as_tensor(b0).float()[None], torch.as_tensor(b1).float()[None])[0].numpy()
        return out @ tf[:3, :3]  # back into the original frame

    th = 1.1
    tf = np.eye(4)
    tf[:3, :3] = [[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]]
    tf[:3, 3] = [0.3, -0.2, 0.0]
    ref = run(np.eye(4))
    assert np.abs(ref).max() > 0
    np.testing.assert_allclose(run(tf), ref, atol=1e-5)


def test_rigid_fit_recovers_a_rigid_motion_from_noisy_displacements():
    pts, inst = scene(1)
    th = 0.2
    rot = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    moved = pts @ rot.T + [0.01, 0.02, 0.0]
    moved[inst == 2] = pts[inst == 2] + [0.0, -0.01, 0.0]
    noisy = moved + np.random.default_rng(0).normal(0, 0.002, pts.shape)
    fit = rigid_fit(torch.as_tensor(pts)[None], torch.as_tensor(noisy)[None], torch.as_tensor(inst))[0].numpy()
    assert np.abs(fit - moved).max() < 0.002 < np.abs(noisy - moved).max()


def test_learned_push_plugs_into_the_planner():
    from shared.core.planning import Planner, PlannerConfig

    torch.manual_seed(0)
    model = LearnedPush(ParticleGnn(GnnConfig(hidden=16, layers=2)))
    pts, inst = scene()
    starts = np.array([[-0.08, 0.0], [0.0, 0.0]])
    out = model.predict(pts, inst, starts, starts + [0.05, 0.0])
    assert out.shape == (2, 50, 3) and np.isfinite(out).all()
    assert model.landed.tolist() == [False, True]  # the second stroke starts on top of instance 1
    path = np.c_[np.linspace(-0.08, -0.03, 6), np.zeros(6), np.full(6, 0.025)]
    assert rollout(model.model, pts, inst, path).shape == (6, 50, 3)
    # The planner takes it in place of the rigid model; whatever it emits passed the safety layer.
    from shared.core.dynamics import planar_matrix
    from shared.robot.kinematics import Gen3Kinematics
    from shared.robot.mount import ArmMount
    from shared.robot.safety import SafetyMonitor
    from tests.test_planning import HOME_Q, assert_safe, box_keypoints, goal_cost

    kin = Gen3Kinematics(mount=ArmMount())
    monitor = SafetyMonitor(kin)
    box = box_keypoints((0.0, 0.1), (0.03, 0.02, 0.025), 40)
    goal = goal_cost(box, planar_matrix(np.array([0.0]), np.array([[0.06, 0.0]]), np.zeros((1, 2)))[0])
    planner = Planner(kin, monitor, PlannerConfig(mode="push", samples=8, iterations=1, push_horizon=1),
                      push_model=model)
    res = planner.plan(box, np.ones(len(box), int), goal, HOME_Q)
    assert res.status in ("action", "refused")
    assert_safe(kin, monitor, res, planner)


@pytest.mark.slow
def test_trained_dynamics_beat_the_constant_position_baseline_on_held_out_episodes(tmp_path):
    """A few simulated pushes, a tiny GNN, a short training: its rollouts on held-out episodes must already
    be much closer to the simulated keypoints than leaving every keypoint where it was (measured with three
    training episodes and 250 steps: 0.39 of the baseline's error over three training seeds, mean over the
    steps; 0.25–0.26 at the end; five episodes and 500 steps gave 0.35 and 0.24)."""
    from shared.apps.training import evaluate, load_checkpoint, loss_curve_png, save_checkpoint, simulate_pushes, train

    # (The suite's workers keep both cores busy: a second process here would only add its start-up.)
    train_rec = simulate_pushes("push", 3, seed=0, pushes_per_episode=2, progress=False)
    test_rec = simulate_pushes("push", 2, seed=502, pushes_per_episode=2, progress=False)  # in reach
    assert len(train_rec) >= 4 and len(test_rec) >= 2
    moved = [np.linalg.norm(r.points[-1] - r.points[0], axis=1).max() for r in train_rec]
    assert max(moved) > 0.03  # the data holds real pushes
    model, losses = train(train_rec, steps=250, config=GnnConfig(hidden=32, layers=3), progress=False)
    assert np.isfinite(losses).all() and losses[-20:].mean() < losses[:20].mean()
    m = evaluate(model, test_rec)
    assert m["gnn_mean_error_m"] < 0.6 * m["constant_mean_error_m"]
    assert m["gnn_final_error_m"] < 0.6 * m["constant_final_error_m"]
    ck = save_checkpoint(model, tmp_path / "dynamics.pt", {"task": "push"})
    png = loss_curve_png(losses, tmp_path / "loss.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dynamics.pt", "loss.png"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    again, meta = load_checkpoint(ck)
    r = test_rec[0]
    np.testing.assert_allclose(rollout(again, r.points[0], r.instance, r.pusher),
                               rollout(model, r.points[0], r.instance, r.pusher), atol=1e-6)
    assert meta == {"task": "push"}

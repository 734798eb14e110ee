"""The `d3f` command line end to end on a synthetic scene."""

import numpy as np
import pytest

from shared.cli import main
from shared.core.mesh import read_ply
from shared.core.synth import SynthScene


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene")
    assert main(["synth", "--out", str(out), "--seed", "4"]) == 0
    return out


def test_synth_writes_layout_and_ground_truth(scene_dir):
    for i in range(4):
        for sub in ("color/0.png", "depth/0.png", "seg/0.png", "camera_extrinsics.npy", "camera_params.npy"):
            assert (scene_dir / f"camera_{i}" / sub).is_file()
    scene = SynthScene.from_json((scene_dir / "scene.json").read_text())
    assert scene.num_instances == 3


def test_query(scene_dir, tmp_path):
    scene = SynthScene.from_json((scene_dir / "scene.json").read_text())
    obj = next(p for p in scene.primitives if p.instance == 1)
    top = np.array(obj.center) + [0, 0, obj.size[0] if obj.kind == "sphere" else obj.size[2]]
    pts = np.array([top, top + [0, 0, 0.01], [0, 0, 5.0]], np.float32)
    np.save(tmp_path / "p.npy", pts)
    out = tmp_path / "o.npz"
    assert main(["query", "--data", str(scene_dir), "--time", "0", "--points", str(tmp_path / "p.npy"),
                 "--out", str(out), "--features", "rgb"]) == 0
    res = np.load(out)
    assert res["dist"].shape == (3,) and res["feats"].shape == (3, 3)
    assert abs(res["dist"][0]) < 2e-3 and 0.005 < res["dist"][1] <= 0.02
    assert list(res["valid"]) == [True, True, False]


def test_query_bad_points_file(scene_dir, tmp_path, capsys):
    np.save(tmp_path / "p.npy", np.zeros((4, 2)))
    assert main(["query", "--data", str(scene_dir), "--time", "0", "--points", str(tmp_path / "p.npy"),
                 "--out", str(tmp_path / "o.npz")]) == 2
    assert "(N, 3)" in capsys.readouterr().err
    assert main(["query", "--data", str(tmp_path / "none"), "--time", "0", "--points", str(tmp_path / "p.npy"),
                 "--out", str(tmp_path / "o.npz")]) == 2
    assert "not found" in capsys.readouterr().err


def test_keypoints_and_mesh(scene_dir, tmp_path):
    scene = SynthScene.from_json((scene_dir / "scene.json").read_text())
    out = tmp_path / "k.npz"
    bounds = ["-0.4", "0.4", "-0.35", "0.35", "0", "0.2"]
    assert main(["keypoints", "--data", str(scene_dir), "--time", "0", "--bounds", *bounds,
                 "--per-instance", "50", "--out", str(out)]) == 0
    k = np.load(out)
    assert np.bincount(k["instance"]).tolist() == [0, 50, 50, 50]
    assert np.abs(scene.sdf(k["points"])).max() < 3e-3
    ply = tmp_path / "m.ply"
    assert main(["mesh", "--data", str(scene_dir), "--time", "0", "--bounds", *bounds, "--voxel", "0.008",
                 "--out", str(ply)]) == 0
    verts, faces, cols = read_ply(ply)
    assert len(faces) > 100 and cols is not None
    assert np.median(np.abs(scene.sdf(verts))) < 3e-3


def test_bad_bounds(scene_dir, tmp_path, capsys):
    assert main(["keypoints", "--data", str(scene_dir), "--time", "0", "--bounds", "1", "0", "0", "1", "0", "1",
                 "--out", str(tmp_path / "k.npz")]) == 2
    assert "X0 < X1" in capsys.readouterr().err


def test_demo_writes_every_output(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    for name in ("keypoints.npz", "mesh_instance.ply", "mesh_color.ply", "demo.rrd"):
        assert (out / name).stat().st_size > 1000, name
    assert (out / "demo.rrd").read_bytes()[:4] == b"RRF2"


def test_demo_on_the_synthetic_scene(tmp_path):
    out = tmp_path / "demo_synth"
    assert main(["demo", "--scene", "synth", "--out", str(out)]) == 0
    k = np.load(out / "keypoints.npz")
    assert np.bincount(k["instance"]).tolist() == [0, 100, 100, 100]


def test_sim_render_writes_frames_and_goal(tmp_path):
    import json

    from shared.core.datasets import load_d3fields_frame

    out = tmp_path / "ep"
    assert main(["sim", "render", "--task", "push", "--seed", "2", "--steps", "2", "--style", "sketch",
                 "--out", str(out)]) == 0
    views, segs = load_d3fields_frame(out, 1, with_seg=True)
    assert len(views) == 4 and all(s is not None and s.max() >= 1 for s in segs)
    meta = json.loads((out / "task.json").read_text())
    assert meta["task"] == "push" and meta["style"] == "sketch" and len(meta["objects"]) == 1
    for name in ("color.png", "seg.png", "camera_params.npy", "camera_extrinsics.npy"):
        assert (out / "goal" / name).is_file()
    # The fusion tools work on simulated episodes as they are.
    assert main(["keypoints", "--data", str(out), "--time", "0", "--bounds", "-0.3", "0.35", "-0.35", "0.35",
                 "0", "0.25", "--per-instance", "20", "--out", str(tmp_path / "k.npz")]) == 0
    assert np.bincount(np.load(tmp_path / "k.npz")["instance"]).tolist() == [0, 20]


def test_mesh_coloured_by_a_reusable_pca(scene_dir, tmp_path):
    from shared.core.pca import FeaturePCA

    images = [str(scene_dir / f"camera_{i}" / "color" / "0.png") for i in range(4)]
    assert main(["pca", "fit", "--images", *images, "--out", str(tmp_path / "p.npz")]) == 0
    pca = FeaturePCA.load(tmp_path / "p.npz")
    assert pca.components.shape == (3, 202)  # the default descriptor, daisy
    bounds = ["-0.4", "0.4", "-0.35", "0.35", "0", "0.2"]
    for extra, name in ((["--pca", str(tmp_path / "p.npz")], "a.ply"), ([], "b.ply")):
        ply = tmp_path / name
        assert main(["mesh", "--data", str(scene_dir), "--time", "0", "--bounds", *bounds, "--voxel", "0.01",
                     "--color", "pca", *extra, "--out", str(ply)]) == 0
        _, _, cols = read_ply(ply)
        assert cols.std() > 5
    assert (tmp_path / "b.ply.pca.npz").is_file()  # fitted on the mesh and saved for reuse
    # The saved PCA colours the same way every time it is reused.
    again = tmp_path / "c.ply"
    assert main(["mesh", "--data", str(scene_dir), "--time", "0", "--bounds", *bounds, "--voxel", "0.01",
                 "--color", "pca", "--pca", str(tmp_path / "p.npz"), "--out", str(again)]) == 0
    assert np.array_equal(read_ply(again)[2], read_ply(tmp_path / "a.ply")[2])


def test_keypoints_with_geometry_masks(scene_dir, tmp_path):
    scene = SynthScene.from_json((scene_dir / "scene.json").read_text())
    out = tmp_path / "kg.npz"
    assert main(["keypoints", "--data", str(scene_dir), "--time", "0", "--bounds", "-0.4", "0.4", "-0.35", "0.35",
                 "0", "0.2", "--per-instance", "20", "--masks", "geometry", "--out", str(out)]) == 0
    k = np.load(out)
    assert np.bincount(k["instance"]).tolist() == [0, 20, 20, 20]
    assert np.abs(scene.sdf(k["points"])).max() < 3e-3

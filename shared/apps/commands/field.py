"""The one-process commands on recorded or simulated frames: query, keypoints, mesh, pca, features, masks,
synth, demo, sim (`shared/apps/workflows.py` does their work; imported per command, as it loads torch)."""

from __future__ import annotations

import argparse

from shared.core.constants import DEFAULT_MU_M


def _add_frame_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder in the D³Fields layout (camera_<i>/...)")
    p.add_argument("--time", type=int, required=True, help="time index t of the frame files <t>.png")
    p.add_argument("--mu", type=float, default=DEFAULT_MU_M, help="truncation μ in metres (default 0.02)")


def register(sub) -> None:
    """Add this group's subcommands to `sub` (argparse subparsers), each with its handler."""
    p = sub.add_parser("query", help="evaluate the fused field of one frame at given world points")
    _add_frame_args(p)
    p.add_argument("--points", required=True, help=".npy file with (N, 3) world points in metres")
    p.add_argument("--out", required=True, help="output .npz with dist (N,), valid (N,) [, feats (N, C)]")
    p.add_argument("--features", choices=["rgb"], default=None, help="also fuse these features")

    p = sub.add_parser("keypoints", help="per-instance surface keypoints inside a box")
    _add_frame_args(p)
    p.add_argument("--bounds", type=float, nargs=6, required=True, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"))
    p.add_argument("--per-instance", type=int, default=100)
    p.add_argument("--masks", choices=["seg", "geometry"], default="seg",
                   help="instance masks: the dataset's seg/ maps (simulated data) or the geometry backend")
    p.add_argument("--out", required=True, help="output .npz with points (n, 3), instance (n,), feats (n, 3)")

    p = sub.add_parser("mesh", help="marching-cubes mesh of the fused distance, as PLY")
    _add_frame_args(p)
    p.add_argument("--bounds", type=float, nargs=6, required=True, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"))
    p.add_argument("--voxel", type=float, default=0.004, help="grid spacing in metres")
    p.add_argument("--color", choices=["instance", "color", "pca"], default="instance",
                   help="vertex colours: instance masks, fused colour, or a PCA of fused features")
    p.add_argument("--features", choices=["daisy", "classical", "dinov2"], default="daisy", help="for --color pca")
    p.add_argument("--weights", default=None, help="model directory for --features dinov2")
    p.add_argument("--pca", default=None, help="a saved PCA (d3f pca fit) to colour with; else fitted and saved "
                                               "next to the mesh as <out>.pca.npz")
    p.add_argument("--out", required=True)

    p = sub.add_parser("pca", help="fit a feature-to-RGB PCA on images, to reuse across meshes and views")
    pcasub = p.add_subparsers(dest="pca_command", required=True)
    f = pcasub.add_parser("fit")
    f.add_argument("--images", nargs="+", required=True)
    f.add_argument("--features", choices=["daisy", "classical", "dinov2"], default="daisy")
    f.add_argument("--weights", default=None)
    f.add_argument("--out", required=True, help="output .npz")

    p = sub.add_parser("features", help="dense descriptors of one image")
    p.add_argument("--backend", choices=["daisy", "classical", "dinov2"], default="daisy")
    p.add_argument("--weights", default=None, help="local Hugging Face-format model directory (dinov2)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--image", required=True)
    p.add_argument("--out", required=True, help="output .npz with feats (h, w, C) and scale")

    p = sub.add_parser("masks", help="instance masks of one frame, consistent across views")
    p.add_argument("--backend", choices=["geometry", "grounded-sam", "sim-oracle"], default="geometry")
    p.add_argument("--weights", default=None,
                   help="grounded-sam: DIR holding grounding-dino/ and sam/ model directories")
    p.add_argument("--queries", default="", help="comma-separated text queries, e.g. mug,fork")
    p.add_argument("--device", default="cpu")
    p.add_argument("--data", required=True)
    p.add_argument("--time", type=int, required=True)
    p.add_argument("--out", required=True, help="output .npz: label_maps (K, H, W), labels, scores")

    p = sub.add_parser("synth", help="write a synthetic 4-camera tabletop scene in the D³Fields layout")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", type=int, default=3)

    p = sub.add_parser("demo", help="the whole pipeline on the built-in scene")
    p.add_argument("--out", default="outputs/demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", choices=["sim", "synth"], default="sim",
                   help="sim: a MuJoCo task episode (default); synth: the ray-cast synthetic scene")
    p.add_argument("--task", default="rearrange", choices=["rearrange", "push", "debris", "mug-upright"])

    p = sub.add_parser("sim", help="simulated tabletop: render task episodes")
    simsub = p.add_subparsers(dest="sim_command", required=True)
    r = simsub.add_parser("render", help="write an episode's frames (D³Fields layout) and its goal")
    r.add_argument("--task", required=True, choices=["rearrange", "push", "debris", "mug-upright"])
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--steps", type=int, default=1, help="frames to write, one per --step-s of physics")
    r.add_argument("--step-s", type=float, default=0.1)
    r.add_argument("--style", default="same", choices=["same", "other-instances", "color-shift", "sketch",
                                                       "painterly"])
    r.add_argument("--depth-noise", type=float, default=0.0, help="depth noise std at 1 m (metres)")
    r.add_argument("--holes", type=float, default=0.0, help="fraction of pixels without depth")
    r.add_argument("--out", required=True)

    for name, handler in HANDLERS.items():
        sub.choices[name].set_defaults(handler=handler)


def _query(args) -> int:
    """`d3f query`: the fused field of one frame at given points."""
    from shared.apps import workflows

    out = workflows.query(args.data, args.time, args.points, args.out, args.mu, args.features)
    print(f"{args.out}: {len(out['dist'])} points, {int(out['valid'].sum())} valid")
    return 0


def _keypoints(args) -> int:
    """`d3f keypoints`: per-instance surface keypoints of one frame."""
    from shared.apps import workflows

    res = workflows.keypoints(args.data, args.time, args.bounds, args.per_instance, args.out, args.mu,
                              args.masks)
    counts = {int(k): int((res.instance == k).sum()) for k in res.candidates_per_instance}
    print(f"{args.out}: {len(res.points)} keypoints, per instance {counts}")
    return 0


def _mesh(args) -> int:
    """`d3f mesh`: a marching-cubes mesh of the fused distance."""
    from shared.apps import workflows

    verts, faces = workflows.mesh(args.data, args.time, args.bounds, args.out, args.voxel, args.color,
                                  args.mu, args.features, args.weights, args.pca)
    print(f"{args.out}: {len(verts)} vertices, {len(faces)} faces")
    return 0


def _features(args) -> int:
    """`d3f features`: dense descriptors of one image."""
    from shared.apps import workflows

    out = workflows.features(args.backend, args.image, args.out, args.weights, args.device)
    print(f"{args.out}: feats {out['feats'].shape} {out['feats'].dtype}, scale {out['scale']:.3f}")
    return 0


def _masks(args) -> int:
    """`d3f masks`: instance masks of one frame."""
    from shared.apps import workflows

    out = workflows.masks(args.backend, args.data, args.time, args.out, args.queries, args.weights,
                          args.device)
    print(f"{args.out}: {len(out['labels'])} instances {[str(x) for x in out['labels']]} over "
          f"{out['label_maps'].shape[0]} cameras")
    return 0


def _pca(args) -> int:
    """`d3f pca fit`: a feature-to-RGB PCA."""
    from shared.apps import workflows

    pca = workflows.fit_pca(args.images, args.out, args.features, args.weights)
    print(f"{args.out}: PCA of {pca.mean.shape[0]}-channel {args.features} features over "
          f"{len(args.images)} images")
    return 0


def _synth(args) -> int:
    """`d3f synth`: a synthetic four-camera scene."""
    from shared.core.synth import SynthScene

    scene = SynthScene.random(args.seed, args.objects)
    scene.write(args.out)
    print(f"{args.out}: {len(scene.cameras)} cameras, {scene.num_instances} objects, "
          f"ground truth in {args.out}/scene.json")
    return 0


def _demo(args) -> int:
    """`d3f demo`: the one-process pipeline on the built-in scene."""
    from shared.apps import workflows

    res = workflows.demo(args.out, args.seed, args.scene, args.task)
    print("demo outputs:")
    for k, v in res.items():
        print(f"  {k}: {v}")
    return 0


def _sim(args) -> int:
    """`d3f sim render`: a simulated episode's frames and goal."""
    from shared.sim.episode import render_episode
    from shared.sim.world import SimConfig

    cfg = SimConfig(seed=args.seed, depth_noise_std_m=args.depth_noise, depth_hole_fraction=args.holes)
    out = render_episode(args.task, args.seed, args.steps, args.out, args.style, args.step_s, cfg)
    print(f"{out}: {args.steps} frame sets of task {args.task} (seed {args.seed}), goal in {out}/goal")
    return 0


HANDLERS = {"query": _query, "keypoints": _keypoints, "mesh": _mesh, "pca": _pca, "features": _features,
            "masks": _masks, "synth": _synth, "demo": _demo, "sim": _sim}

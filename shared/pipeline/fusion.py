"""The fusion stage: a complete frame set (rgbd, masks per camera) → fused field → keypoints per instance.

Zenoh callbacks only file messages into the assembler; the fusion itself runs in this service's worker
thread on the newest complete frame set, so a slow fusion never stalls the session.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

from shared.config import BusConfig
from shared.core.constants import DEFAULT_MU_M
from shared.core.fusion import DescriptorField, View, labels_to_probs
from shared.core.keypoints import KeypointResult, extract_keypoints, extract_keypoints_box, single_view_features
from shared.messages import FeatureMap, InstanceMasks, KeypointSet, RgbdFrame
from shared.pipeline.extraction import PER_VIEW

log = logging.getLogger("d3f.fusion")


@dataclasses.dataclass
class FusionServiceConfig:
    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    cameras: list = dataclasses.field(default_factory=lambda: ["0", "1", "2", "3"])
    bounds: list = dataclasses.field(default_factory=lambda: [-0.4, 0.4, -0.35, 0.35, 0.0, 0.2])  # x0 x1 y0 y1 z0 z1, world m
    per_instance: int = 100  # keypoints per instance (farthest point sampling)
    mu: float = DEFAULT_MU_M
    device: str = "cpu"  # torch device of the field's evaluation: cpu or cuda
    # Where instance masks come from: "bus" (InstanceMasks messages: extraction workers or the sim), or a
    # mask backend computed here from the frames, e.g. {"type": "geometry"}.
    masks: object = "bus"
    # Keypoint descriptors: "color" (fused RGB), "bus" (FeatureMap messages of the extraction pool, one per
    # camera and frame), or a feature backend computed here, e.g. {"type": "daisy"}.
    features: object = "color"
    # How keypoints are found: "surface" (from the cells the depth pixels of each instance name) or "box"
    # (coarse-to-fine over the whole bounds; ~7× the CPU, the same accepted points: the reference it is checked
    # and benchmarked against, and a frame set whose work grows with the bounds).
    keypoints: str = "surface"
    # The keypoints' descriptors: "fused" over the views (the method), or "single_view": each read from the one
    # camera that sees the keypoint nearest (the 2D baseline of the paper's comparison, no fusion).
    descriptors: str = "fused"
    # Distinct instances one frame set may hold (union over cameras). Per-view probability maps cost
    # H·W·(max_instances + 1)·4 bytes each, so this, not what a message claims, bounds fusion memory.
    max_instances: int = 64
    # Depth beyond this range (metres along the optical axis) is treated as no depth.
    max_depth_m: float = 3.0
    # Largest image (H·W pixels) a frame or mask may have; larger ones are refused before they are stored,
    # so cameras × pending sets × this bounds what the service holds (default: 1080p).
    max_image_pixels: int = 1920 * 1080
    max_sets: int = 0  # 0 = run until stopped
    # Messages captured within this many seconds of a set's first one belong to that set (capture time,
    # not per-camera counters, identifies a set).
    set_tolerance_s: float = 0.05
    stale_after_s: float = 2.0  # an input silent this long makes the heartbeat `degraded`
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

    def validate(self):
        b = np.asarray(self.bounds, dtype=float)
        if b.shape != (6,) or not (b[1::2] > b[0::2]).all():
            raise ValueError(f"bounds must be [x0, x1, y0, y1, z0, z1] with x0 < x1 etc., got {self.bounds}")
        if self.per_instance < 1:
            raise ValueError("per_instance must be at least 1")
        if self.max_instances < 1:
            raise ValueError(f"max_instances must be at least 1, got {self.max_instances}")
        if not (np.isfinite(self.max_depth_m) and self.max_depth_m > 0):
            raise ValueError(f"max_depth_m must be positive and finite, got {self.max_depth_m}")
        if self.max_image_pixels < 1:
            raise ValueError(f"max_image_pixels must be at least 1, got {self.max_image_pixels}")
        if self.keypoints not in ("surface", "box"):
            raise ValueError(f"keypoints must be 'surface' or 'box', got {self.keypoints!r}")
        if self.descriptors not in ("fused", "single_view"):
            raise ValueError(f"descriptors must be 'fused' or 'single_view', got {self.descriptors!r}")
        if isinstance(self.features, str) and self.features not in ("color", "bus"):
            raise ValueError(f"features must be 'color', 'bus' or a feature backend mapping {{type: ...}}, "
                             f"got {self.features!r}")


def assembly_parts(cfg: FusionServiceConfig) -> tuple[str, ...]:
    """What a complete frame set holds per camera: always "rgbd"; "masks" and "features" when they come
    from the bus."""
    return ("rgbd",) + (("masks",) if cfg.masks == "bus" else ()) + (("features",) if cfg.features == "bus" else ())


@dataclasses.dataclass
class FusedSet:
    """What one frame set gives: keypoints (instance k = 1..M), the name and producer id of each instance
    index (labels (M,), instance_ids (M,) int32)."""

    keypoints: KeypointResult
    labels: list
    instance_ids: np.ndarray


def _dense_ids(cfg: FusionServiceConfig, msgs: list[InstanceMasks]) -> np.ndarray:
    """The instance ids of a frame set, sorted (M,) int64: the union of every camera's `instance_ids`, so
    index k = 1..M names the same instance in every view. More than `max_instances` is an error."""
    ids = np.unique(np.concatenate([np.asarray(m.instance_ids, dtype=np.int64) for m in msgs]))
    if len(ids) > cfg.max_instances:
        raise ValueError(f"instance_ids: {len(ids)} distinct instances across cameras {cfg.cameras} exceed "
                         f"max_instances={cfg.max_instances} (ids {ids[:8].tolist()}…)")
    if len(ids) and ids[0] <= 0:
        raise ValueError(f"instance_ids: must be positive, got {ids[:8].tolist()}")
    return ids


def _bus_masks(cfg: FusionServiceConfig, entry: dict, shapes: list) -> tuple[list[np.ndarray], list, np.ndarray]:
    """Per-view probabilities (H, W, M+1) from InstanceMasks messages over the frame set's dense instance
    indices; returns them, the labels (M,) and the producer ids (M,) of indices 1..M."""
    msgs: list[InstanceMasks] = [entry[(cam, "masks")] for cam in cfg.cameras]
    ids = _dense_ids(cfg, msgs)
    table = np.concatenate([[0], ids])  # dense index → id; sorted, so searchsorted inverts it
    names: dict[int, str] = {}
    for m in msgs:
        for i, name in zip(m.instance_ids.tolist(), m.labels):
            names.setdefault(int(i), name)
    out = []
    for cam, m, shape in zip(cfg.cameras, msgs, shapes):
        if m.label_map is not None:
            if m.label_map.shape != shape:
                raise ValueError(f"camera {cam}: mask {m.label_map.shape} and depth {shape} differ")
            lm = np.asarray(m.label_map, dtype=np.int64)
            dense = np.minimum(np.searchsorted(table, lm), len(table) - 1)
            unknown = table[dense] != lm
            if unknown.any():  # decode checks this too; fuse_frame_set may be handed unchecked messages
                raise ValueError(f"camera {cam}: label_map holds labels without an instance: "
                                 f"{np.unique(lm[unknown])[:8].tolist()}")
            out.append(labels_to_probs(dense, len(ids)))
        else:
            if m.probs.shape[1:] != shape:
                raise ValueError(f"camera {cam}: mask {m.probs.shape[1:]} and depth {shape} differ")
            if m.probs.shape[0] != len(m.instance_ids) + 1:
                raise ValueError(f"camera {cam}: {m.probs.shape[0] - 1} probability channels for "
                                 f"{len(m.instance_ids)} instance_ids")
            probs = np.zeros((*shape, len(ids) + 1), np.float32)
            probs[..., 0] = m.probs[0]
            probs[..., np.searchsorted(table, np.asarray(m.instance_ids, np.int64))] = \
                np.moveaxis(np.asarray(m.probs[1:], dtype=np.float32), 0, -1)
            out.append(probs)
    labels = [names.get(int(i), f"instance_{i}") for i in ids]
    return out, labels, ids.astype(np.int32)


def bus_features(cameras: list, entry: dict) -> list[np.ndarray]:
    """Per-view feature maps (h, w, C) of a frame set from FeatureMap messages: one backend and one channel
    count for the whole set (a pool mixing backends would otherwise fuse unrelated descriptors)."""
    msgs: list[FeatureMap] = [entry[(cam, "features")] for cam in cameras]
    kinds = {(m.backend, m.feats.shape[2]) for m in msgs}
    if len(kinds) > 1:
        raise ValueError("features: the cameras' maps differ in backend or channels: "
                         + ", ".join(f"camera {c}: {m.backend} × {m.feats.shape[2]}" for c, m in zip(cameras, msgs)))
    return [m.feats for m in msgs]


def _consensus_masks(cfg: FusionServiceConfig, entry: dict, views: list) -> tuple[list[np.ndarray], list, np.ndarray]:
    """Per-view masks whose ids are per image (extraction workers, backend ending in PER_VIEW) made consistent
    across the set's views by cross-view consensus, as fusion's own per-image backends are; returns what
    `_bus_masks` does."""
    from shared.perception.consensus import merge_views
    from shared.perception.views import MaskResult

    msgs: list[InstanceMasks] = [entry[(cam, "masks")] for cam in cfg.cameras]
    if not all(m.backend.endswith(PER_VIEW) for m in msgs):
        raise ValueError("masks: a frame set mixes per-image masks (ids of one image) with masks whose ids hold "
                         "across views: " + ", ".join(f"camera {c}: {m.backend}" for c, m in zip(cfg.cameras, msgs)))
    results = []
    for cam, m, v in zip(cfg.cameras, msgs, views):
        lm = m.label_map if m.label_map is not None else np.asarray(m.probs).argmax(0)
        if lm.shape != v.depth_m.shape:
            raise ValueError(f"camera {cam}: mask {lm.shape} and depth {v.depth_m.shape} differ")
        if len(m.instance_ids) > cfg.max_instances:
            raise ValueError(f"camera {cam}: {len(m.instance_ids)} instances exceed max_instances={cfg.max_instances}")
        if m.label_map is not None:  # ids → 1..M in sorted order (decode checked every label has an id)
            order = np.argsort(np.asarray(m.instance_ids, np.int64))
            table = np.concatenate([[0], np.asarray(m.instance_ids, np.int64)[order]])
            dense = np.searchsorted(table, np.asarray(lm, np.int64)).astype(np.int32)
        else:  # channel k is instance_ids[k - 1] already
            order, dense = np.arange(len(m.instance_ids)), np.asarray(lm, np.int32)
        results.append(MaskResult(dense, [m.labels[i] for i in order], np.asarray(m.scores, np.float32)[order]))
    merged = merge_views(views, results)
    num = merged[0].num_instances if merged else 0
    if num > cfg.max_instances:
        raise ValueError(f"masks: consensus found {num} instances, more than max_instances={cfg.max_instances}")
    return ([labels_to_probs(r.label_map, num) for r in merged], list(merged[0].labels) if merged else [],
            np.arange(1, num + 1, dtype=np.int32))


class FrameSetFuser:
    """The core work of the service for one complete frame set, with the configured backends and keypoint path
    (`cfg.keypoints`: "surface", `extract_keypoints`; "box", `extract_keypoints_box` with every per-view map copied
    into a table as before)."""

    def __init__(self, cfg: FusionServiceConfig):
        from shared.perception.features import make_feature_backend
        from shared.perception.masks import make_mask_backend

        if cfg.keypoints not in ("surface", "box"):
            raise ValueError(f"keypoints must be 'surface' or 'box', got {cfg.keypoints!r}")
        self.cfg = cfg
        self.mask_backend = None if cfg.masks == "bus" else make_mask_backend(cfg.masks)
        self.feature_backend = None if cfg.features in ("color", "bus") else make_feature_backend(cfg.features)

    def __call__(self, entry: dict, warn=None, should_stop=None, profile: dict | None = None,
                 keep_accepted: bool = False) -> FusedSet:
        """Fuse one complete frame set {(camera, part): message}. Raises ValueError naming what is wrong with
        a set that cannot be fused; `warn(text)` hears about problems that still leave a usable set.
        `should_stop()` returning True aborts the work with Cancelled within one chunk of points. `profile`: a
        dict that gains the CPU seconds (time.process_time) of "assembly" (views, masks, the field and its
        layers) and of each keypoint stage (shared.core.keypoints.STAGES). `keep_accepted`: the keypoints also
        hold every point the filter accepted (`KeypointResult.accepted`)."""
        cfg = self.cfg
        t0 = time.process_time()
        views, blind = [], []
        for cam in cfg.cameras:
            f: RgbdFrame = entry[(cam, "rgbd")]
            depth = f.depth_m()
            depth = np.where(depth <= cfg.max_depth_m, depth, np.float32(0))  # out of range = no depth
            if not (depth > 0).any():
                blind.append(cam)
            views.append(View(depth, f.intrinsics, f.world_to_camera, np.asarray(f.color), camera_id=cam))
        if blind:
            what = (f"cameras {blind}: no depth in (0, {cfg.max_depth_m}] m (all zero or beyond max_depth_m)")
            if len(blind) == len(cfg.cameras):
                raise ValueError(what)
            if warn is not None:
                warn(f"{what}; fusing the other cameras")
        if self.mask_backend is None and any(entry[(c, "masks")].backend.endswith(PER_VIEW) for c in cfg.cameras):
            masks, labels, ids = _consensus_masks(cfg, entry, views)
        elif self.mask_backend is None:
            masks, labels, ids = _bus_masks(cfg, entry, [v.depth_m.shape for v in views])
        else:
            results = self.mask_backend.segment_views(views)
            num = results[0].num_instances if results else 0
            if num > cfg.max_instances:
                raise ValueError(f"masks: the mask backend found {num} instances, more than "
                                 f"max_instances={cfg.max_instances}")
            masks = [labels_to_probs(r.label_map, num) for r in results]
            names = list(results[0].labels) if results else []
            labels = [names[i] if i < len(names) else f"instance_{i + 1}" for i in range(num)]
            ids = np.arange(1, num + 1, dtype=np.int32)
        box = cfg.keypoints == "box"
        # The colour layer only when colour is the descriptor (the mask backends above still see the colour).
        field = DescriptorField(views if (box and cfg.features == "color") else
                                [dataclasses.replace(v, color=None) for v in views], mu=cfg.mu, device=cfg.device)
        field.should_stop = should_stop
        field.check_stop()
        layer = "feats"
        maps = [v.color.astype(np.float32) / 255.0 for v in views] if cfg.features == "color" else None
        if cfg.features == "color":
            layer = "color"
            if not box:  # descriptors are sampled at the keypoints only: no per-set table of every image
                field.add_window_layer("color", [v.color for v in views], dtype=torch.float32, tabled=False,
                                       scale=1 / 255)
        else:
            if cfg.features == "bus":
                feats = bus_features(cfg.cameras, entry)
            else:
                feats = []
                for v in views:  # a backend may take seconds per image: check for a stop between them
                    field.check_stop()
                    feats.append(self.feature_backend.extract(v.color).feats)
            maps = feats
            if box:
                field.add_layer("feats", feats)
            else:
                field.add_window_layer("feats", feats, tabled=False)
        if profile is not None:
            profile["assembly"] = profile.get("assembly", 0.0) + time.process_time() - t0
        extract = extract_keypoints_box if box else extract_keypoints
        res = extract(field, np.asarray(cfg.bounds).reshape(3, 2), cfg.per_instance, masks=masks,
                      feature_layer=layer, keep_accepted=keep_accepted, profile=profile)
        if cfg.descriptors == "single_view" and len(res.points):
            res = dataclasses.replace(res, feats=single_view_features(res.points, views, maps))
        return FusedSet(res, labels, ids)


def keypoint_message(rig: str, seq: int, stamp_ns: int, fused: FusedSet) -> KeypointSet:
    """The KeypointSet fusion publishes for a frame set captured at stamp_ns (ns): points (N, 3) world m,
    instance (N,) 1..M, feats (N, C), the instances' labels and producer ids."""
    res = fused.keypoints
    return KeypointSet(rig=rig, seq=seq, stamp_ns=int(stamp_ns), labels=fused.labels,
                       points=res.points.astype(np.float32), instance=res.instance.astype(np.int32),
                       feats=None if res.feats is None else res.feats.astype(np.float32),
                       instance_ids=fused.instance_ids)


def fuse_frame_set(cfg: FusionServiceConfig, entry: dict) -> FusedSet:
    """Views (and masks) of every camera → keypoints, instance labels and ids."""
    return FrameSetFuser(cfg)(entry)



# Fusion: complete frame sets (colour + depth, masks) → fused field → keypoints per instance.
name: fusion
entry: services.fusion.service:main
config: shared.pipeline.fusion:FusionServiceConfig
inputs:
  rgbd: {key: "d3f/{rig}/camera/*/rgbd", type: RgbdFrame}
  masks: {key: "d3f/{rig}/masks/*/instances", type: InstanceMasks}
  features: {key: "d3f/{rig}/features/*/map", type: FeatureMap, when: "features: bus"}
outputs:
  keypoints: {key: "d3f/{rig}/fusion/main/keypoints", type: KeypointSet}
  heartbeat: {key: "d3f/{rig}/health/fusion/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/fusion/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/fusion/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  cameras:
    type: list
    default: ['0', '1', '2', '3']
    about: the camera ids that make a frame set
  bounds:
    type: list
    default: [-0.4, 0.4, -0.35, 0.35, 0.0, 0.2]
    about: x0 x1 y0 y1 z0 z1, world m
  per_instance: {type: int, default: 100, about: keypoints per instance (farthest point sampling)}
  mu: {type: float, default: 0.02, about: 'truncation μ of the signed distance, metres (the paper''s 0.02)'}
  device: {type: str, default: cpu, about: 'torch device of the field''s evaluation: cpu or cuda'}
  masks: {type: object, default: bus, about: 'Where instance masks come from: "bus" (InstanceMasks messages: extraction
      workers or the sim), or a mask backend computed here from the frames, e.g. {"type": "geometry"}.'}
  features: {type: object, default: color, about: 'Keypoint descriptors: "color" (fused RGB), "bus" (FeatureMap messages
      of the extraction pool, one per camera and frame), or a feature backend computed here, e.g. {"type": "daisy"}.'}
  keypoints: {type: str, default: surface, about: 'How keypoints are found: "surface" (from the cells the depth pixels
      of each instance name) or "box" (coarse-to-fine over the whole bounds; ~7× the CPU, the same accepted points: the
      reference it is checked and benchmarked against, and a frame set whose work grows with the bounds).'}
  descriptors: {type: str, default: fused, about: 'The keypoints'' descriptors: "fused" over the views (the method), or
      "single_view": each read from the one camera that sees the keypoint nearest (the 2D baseline of the paper''s comparison,
      no fusion).'}
  max_instances: {type: int, default: 64, about: 'Distinct instances one frame set may hold (union over cameras). Per-view
      probability maps cost H·W·(max_instances + 1)·4 bytes each, so this, not what a message claims, bounds fusion memory.'}
  max_depth_m: {type: float, default: 3.0, about: Depth beyond this range (metres along the optical axis) is treated as
      no depth.}
  max_image_pixels: {type: int, default: 2073600, about: 'Largest image (H·W pixels) a frame or mask may have; larger
      ones are refused before they are stored, so cameras × pending sets × this bounds what the service holds (default:
      1080p).'}
  max_sets: {type: int, default: 0, about: 0 = run until stopped}
  set_tolerance_s: {type: float, default: 0.05, about: 'Messages captured within this many seconds of a set''s first one
      belong to that set (capture time, not per-camera counters, identifies a set).'}
  stale_after_s: {type: float, default: 2.0, about: an input silent this long makes the heartbeat `degraded`}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

# Tracker: the keypoints fusion publishes, followed through every later frame set (paper Eq. 8).
name: tracker
entry: services.tracker.service:main
config: shared.pipeline.tracker:TrackerServiceConfig
inputs:
  keypoints: {key: "d3f/{rig}/fusion/main/keypoints", type: KeypointSet}
  rgbd: {key: "d3f/{rig}/camera/*/rgbd", type: RgbdFrame}
  features: {key: "d3f/{rig}/features/*/map", type: FeatureMap, when: "features: bus"}
outputs:
  tracks: {key: "d3f/{rig}/tracker/main/tracks", type: Track}
  heartbeat: {key: "d3f/{rig}/health/tracker/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/tracker/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/tracker/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  cameras:
    type: list
    default: ['0', '1', '2', '3']
    about: the camera ids that make a frame set
  mu: {type: float, default: 0.02, about: 'truncation μ of the signed distance, metres (the paper''s 0.02)'}
  features: {type: object, default: color, about: 'The descriptors tracked: "color" (the fused RGB, what fusion publishes
      with features: color), "bus" (the extraction pool''s FeatureMaps, what fusion fuses with features: bus: the same
      maps, computed once), or a feature backend computed here from the frames, e.g. {"type": "daisy"}: it must match
      fusion''s.'}
  tracking:
    type: dict
    default: {}
    about: TrackerConfig fields (feature_layer is set here)
  min_valid_fraction: {type: float, default: 0.5, about: A track is lost when fewer than this fraction of its points are
      seen by a camera ...}
  max_feature_dist: {type: float, default: 0.25, about: '... or the median descriptor distance ‖F_f(x) − f⁰‖ exceeds this
      (the layer''s units; colour: RGB in 0..1)'}
  max_instance_cost: {type: float, default: 0.5, about: '... or an instance''s cost E_m exceeds this.'}
  reinit_after_s: {type: float, default: 0.0, about: '> 0: also adopt a KeypointSet this much newer than the reference'}
  set_tolerance_s: {type: float, default: 0.05, about: frames within this of a set's first one are the same capture}
  stale_after_s: {type: float, default: 2.0, about: an input silent this long makes the heartbeat `degraded`}
  max_image_pixels: {type: int, default: 2073600, about: 'largest image (H·W) a frame, mask or feature grid may have;
      larger ones are refused'}
  max_keypoints: {type: int, default: 20000, about: a KeypointSet with more points is refused (the solver's memory)}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

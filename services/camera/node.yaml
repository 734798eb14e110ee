# A camera service: one per rig of cameras (backends dataset, synth; oak and realsense at the robot).
name: camera
entry: services.camera.service:main
config: shared.drivers.camera:CameraServiceConfig
inputs: {}
outputs:
  rgbd: {key: "d3f/{rig}/camera/{camera}/rgbd", type: RgbdFrame}
  masks: {key: "d3f/{rig}/masks/{camera}/instances", type: InstanceMasks, when: "simulated sources with publish_masks"}
  heartbeat: {key: "d3f/{rig}/health/camera/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/camera/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/camera/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  backend:
    type: dict
    default: {type: synth}
    about: realsense, oak, dataset, synth
  rate_hz: {type: float, default: 2.0, about: frame sets per second}
  max_frame_sets: {type: int, default: 0, about: 0 = run until stopped}
  publish_masks: {type: bool, default: true, about: 'ground-truth segmentation of simulated sources, labelled sim-oracle'}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

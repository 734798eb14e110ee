# The viewer: everything on its keys (default d3f/{rig}/**, `keys`) streamed to rerun (a running viewer, or an
# .rrd file), or with `foxglove: true` served to Foxglove over its WebSocket protocol (read-only, loopback by
# default). It shows what is there, whatever its type; malformed samples go to its errors key.
name: viewer
entry: services.viewer.service:main
config: shared.apps.viewer:ViewerServiceConfig
inputs:
  samples: {key: "d3f/{rig}/**", type: any, when: "every message on its keys"}
outputs:
  heartbeat: {key: "d3f/{rig}/health/viewer/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/viewer/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/viewer/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  keys: {type: str, default: 'd3f/{rig}/**', about: what it subscribes to}
  url: {type: str, default: '', about: 'a rerun viewer to stream to, e.g. rerun+http://127.0.0.1:9876/proxy'}
  rrd: {type: str, default: recordings/live.rrd, about: 'without url: the file it writes'}
  cameras:
    type: list
    default: ['0', '1', '2', '3']
    about: the camera ids that make a frame set
  capacity: {type: int, default: 64, about: samples waiting for the logging thread; older ones drop when it falls behind}
  foxglove: {type: bool, default: false, about: serve Foxglove's WebSocket protocol instead of rerun (read-only)}
  foxglove_host: {type: str, default: 127.0.0.1, about: the address the Foxglove server listens on (loopback)}
  foxglove_port: {type: int, default: 8765, about: its port}
  arm_base_xyz_m:
    type: list
    default: [-0.55, 0.0, 0.0]
    about: the arm's base position in the world frame, metres (the simulated rig's mount)
  arm_base_rpy_rad:
    type: list
    default: [0.0, 0.0, 0.0]
    about: 'the arm''s base orientation in the world frame: roll, pitch, yaw (rad)'
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

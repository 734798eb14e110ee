# The recorder: persists every sample on its keys (default d3f/{rig}/**, `keys`) to MCAP and answers storage
# queries on them (latest value per key, or `_time=[a..b]` ranges), from people and tools (`external`).
name: recorder
entry: services.recorder.service:main
config: shared.recording.stage:RecorderServiceConfig
inputs:
  samples: {key: "d3f/{rig}/**", type: any, when: "every sample on its keys, recorded undecoded"}
  storage_queries: {key: "d3f/{rig}/**", type: any, kind: queryable, external: true, when: "queryable: true"}
outputs:
  storage_replies: {key: "d3f/{rig}/**", type: any, kind: reply, when: "the recorded samples a query selects"}
  heartbeat: {key: "d3f/{rig}/health/recorder/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/recorder/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/recorder/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  keys:
    type: list
    default: ['d3f/{rig}/**']
    about: key expressions to record
  out: {type: str, default: recordings/session.mcap, about: 'the first file; rotation adds .1, .2, … before the suffix'}
  duration_s: {type: float, default: 0.0, about: 'stop after this long; 0: until stopped'}
  queryable: {type: bool, default: true, about: answer storage queries on the recorded keys}
  max_queue_mb: {type: float, default: 512.0, about: 'samples waiting for the writer; beyond, new ones are dropped (counted)'}
  foxglove: {type: bool, default: false, about: 'Also write Foxglove''s well-known schemas (shared.recording.foxglove_view)
      beside the project''s channels, so Foxglove shows the file as it is; the arm''s links are drawn on the mount below.'}
  arm_base_xyz_m:
    type: list
    default: [-0.55, 0.0, 0.0]
    about: the arm's base position in the world frame, metres (the simulated rig's mount)
  arm_base_rpy_rad:
    type: list
    default: [0.0, 0.0, 0.0]
    about: 'the arm''s base orientation in the world frame: roll, pitch, yaw (rad)'
  writer: {type: WriterConfig, default: WriterConfig() (shared.recording.mcapio.WriterConfig), about: 'flushing, rotation,
      quota of the files'}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

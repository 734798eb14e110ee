# The extraction pool's dispatcher: camera frames in, each to one live worker, results out once.
name: dispatcher
entry: services.dispatcher.service:main
config: shared.pipeline.dispatch:DispatcherServiceConfig
inputs:
  rgbd: {key: "d3f/{rig}/camera/*/rgbd", type: RgbdFrame}
  workers: {key: "d3f/{rig}/workers/{pool}/*", kind: liveliness, when: "the pool's workers joining and leaving"}
  results: {key: "d3f/{rig}/jobs/{pool}/*", type: FeatureMap, kind: replies, when: "the workers' answers to its jobs"}
  result_masks: {key: "d3f/{rig}/jobs/{pool}/*", type: InstanceMasks, kind: replies, when: "results include masks"}
outputs:
  jobs: {key: "d3f/{rig}/jobs/{pool}/{worker}", type: RgbdFrame, kind: query, when: "one job to one worker"}
  features: {key: "d3f/{rig}/features/{camera}/map", type: FeatureMap}
  masks: {key: "d3f/{rig}/masks/{camera}/instances", type: InstanceMasks, when: "results include masks"}
  stats: {key: "d3f/{rig}/pool/{pool}/stats", type: PoolStats}
  heartbeat: {key: "d3f/{rig}/health/dispatcher/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/dispatcher/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/dispatcher/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  pool: {type: str, default: features, about: 'the pool''s name: its workers join it under d3f/<rig>/jobs/<pool>/…'}
  cameras:
    type: list
    default: []
    about: 'empty: every camera of the rig'
  results:
    type: list
    default: [features]
    about: 'What every job''s replies must hold, one message each: "features" (FeatureMap), "masks" (InstanceMasks).'
  job_timeout_s: {type: float, default: 5.0, about: 'no answer by then: the worker is stalled and the job goes to another'}
  max_attempts: {type: int, default: 3, about: workers a frame is tried on before it is given up (and reported)}
  max_pending_per_camera: {type: int, default: 1, about: frames waiting for a worker per camera; 1 = latest wins}
  busy_backoff_s: {type: float, default: 0.2, about: a worker that answered busy is not asked again for this long}
  max_image_pixels: {type: int, default: 2073600, about: larger frames are refused before they are held}
  stats_period_s: {type: float, default: 1.0, about: PoolStats every this many seconds}
  rgbd_stale_after_s: {type: float, default: 2.0, about: no camera frame for this long makes the heartbeat `degraded`}
  latency_window: {type: int, default: 200, about: jobs the PoolStats latency percentiles are taken over}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

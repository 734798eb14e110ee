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

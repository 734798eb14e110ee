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

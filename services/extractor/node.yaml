# A worker of the extraction pool: takes frames from the dispatcher as queries on its jobs key and answers
# with their feature maps. Run as many as the cameras need, anywhere on the bus.
name: extractor
entry: services.extractor.service:main
config: shared.pipeline.extraction:ExtractorServiceConfig
inputs:
  jobs: {key: "d3f/{rig}/jobs/{pool}/{worker}", type: RgbdFrame, kind: queryable, when: "jobs from the dispatcher"}
outputs:
  worker: {key: "d3f/{rig}/workers/{pool}/{worker}", kind: token, when: "while it takes jobs"}
  features: {key: "d3f/{rig}/jobs/{pool}/{worker}", type: FeatureMap, kind: reply, when: "the answer to each job"}
  masks: {key: "d3f/{rig}/jobs/{pool}/{worker}", type: InstanceMasks, kind: reply, when: "masks configured"}
  heartbeat: {key: "d3f/{rig}/health/extractor/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/extractor/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/extractor/error", type: ErrorReport}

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

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  pool: {type: str, default: features, about: which dispatcher's pool it joins}
  features:
    type: object
    default: {type: daisy}
    about: the feature backend spec
  feature_dtype: {type: str, default: float32, about: 'of the published maps: float32 or float16 (half the bytes)'}
  masks: {type: object, default: null, about: 'Instance masks too (optional): a per-image mask backend, e.g. {type: grounded-sam,
      grounding_dino: DIR, sam: DIR, device: cuda}, asked for the text `queries`. Its ids are per image (see PER_VIEW);
      the dispatcher of such a pool takes `results: [features, masks]`.'}
  queries:
    type: list
    default: []
    about: 'Instance masks too (optional): a per-image mask backend, e.g. {type: grounded-sam, grounding_dino: DIR, sam:
      DIR, device: cuda}, asked for the text `queries`. Its ids are per image (see PER_VIEW); the dispatcher of such a
      pool takes `results: [features, masks]`.'
  max_image_pixels: {type: int, default: 2073600, about: Largest frame (H·W pixels) a job may carry; larger ones are refused
      before any work (default 1080p).}
  worker_id: {type: str, default: '', about: 'its name in the pool; "": pid + random'}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

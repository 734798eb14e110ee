# An extraction pool worker (run several: `d3f service extractor --config deploy/services/extractor.yaml`).
# features: daisy needs no weights; on a GPU host use
#   features: {type: dinov2, weights: /models/dinov2-large, device: cuda, dtype: float16}
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
pool: features          # joins the dispatcher of this pool
features:
  type: daisy
feature_dtype: float16  # what the FeatureMap carries: float16 halves the bytes on the wire and in fusion
masks: null             # or a per-image backend, e.g. {type: grounded-sam, grounding_dino: DIR, sam: DIR, device: cuda};
queries: []             #   its text queries; the dispatcher then takes results: [features, masks]
max_image_pixels: 2073600   # frames above H·W = 1920×1080 are refused
worker_id: ""           # "" = this process's id; set it to name a worker in logs and stats
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

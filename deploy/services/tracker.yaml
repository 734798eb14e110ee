# Tracker service: follows fusion's keypoints through every frame set; re-initialises when a track is lost.
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
cameras: ["0", "1", "2", "3"]
features: color          # must match fusion's `features` (color, or the same backend spec)
tracking:
  max_iters: 10          # LM iterations per frame
min_valid_fraction: 0.5
max_feature_dist: 0.25   # colour descriptors: RGB distance in 0..1
max_instance_cost: 0.5
stale_after_s: 2.0
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

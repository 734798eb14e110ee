# Camera service. backend.type: synth (built-in scene), dataset (a D³Fields-layout folder), realsense or oak
# (real cameras: see camera-realsense.yaml and camera-oak.yaml).
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
backend:
  type: synth
  seed: 0
  objects: 3
rate_hz: 2.0
publish_masks: true   # simulated sources only: ground-truth segmentation, labelled sim-oracle
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

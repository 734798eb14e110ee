# Fusion service: fuses the frame sets of these cameras and publishes keypoints.
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
cameras: ["0", "1", "2", "3"]
bounds: [-0.4, 0.4, -0.35, 0.35, 0.0, 0.2]   # workspace box, world metres: x0 x1 y0 y1 z0 z1
per_instance: 100
mu: 0.02
device: cpu
masks: bus            # bus: InstanceMasks messages (sim-oracle, extraction workers); or {type: geometry}
features: color       # color: fused RGB; bus: FeatureMaps of the extraction pool; or {type: daisy} here
max_instances: 64     # distinct instance ids per frame set (union over cameras); more is reported, not fused
max_depth_m: 3.0      # depth beyond this (metres) counts as none; a set with no depth left is reported
max_image_pixels: 2073600   # frames and masks above H·W = 1920×1080 are refused before they are stored
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

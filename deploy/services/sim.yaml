# Sim service: physics and rendering of one task episode; stands in for the cameras and the arm hardware.
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
arm_id: gen3
task: rearrange        # rearrange | push | debris | mug-upright
seed: 0
goal_style: same       # same | other-instances | color-shift | sketch | painterly
camera_rate_hz: 1.0
state_rate_hz: 50.0
depth_noise_std_m: 0.001   # at 1 m, growing with depth squared
depth_hole_fraction: 0.002
publish_masks: true        # ground-truth segmentation, labelled sim-oracle
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  multicast_scouting: false

# Planner service: goal + tracks → pick-and-place (or push) actions → the arm service, replanning after each.
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
arm_id: gen3
mode: pick_place          # pick_place | push
planning:
  samples: 48             # CEM samples per action
  tolerance_px: 3.0       # an instance is at its goal at this RMS reprojection error
max_actions: 0            # 0: two per object in the goal plus two (push: six)
registration: true        # goal pixels from the planar registration against the goal's instance masks
refine_goal_camera: true  # correct the goal camera once per goal against the table the cameras see
cameras: ["0", "1", "2", "3"]
features: color           # must match fusion's `features`
goal_stride: 4
# The arm mount, as the arm service's (left out: the simulated rig's):
# base_xyz_m: [x, y, z]
# base_rpy_rad: [roll, pitch, yaw]
limits:                   # the arm service's safety limits (deploy/services/arm.yaml), checked here before sending
  workspace_min_m: [-0.95, -0.75, -0.01]
  workspace_max_m: [0.7, 0.75, 1.3]
  table_z_m: 0.0
  table_clearance_m: 0.005
velocity_scale: 1.0       # of the arm service's own speed_scale and limits
contact_velocity_scale: 0.35  # ... times this where the fingers touch or hold the part (descend, lift, push)
motion_timeout_s: 60
track_timeout_s: 60
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

# Arm service: every command passes the safety layer before it reaches the arm.
rig: default
arm_id: gen3
backend:
  type: sim            # sim (the sim service, over the bus) | kortex (a real Gen3: ip, username, password)
base_xyz_m: [-0.55, 0.0, 0.0]
rate_hz: 100.0
speed_scale: 0.5
limits:
  workspace_min_m: [-0.95, -0.75, -0.01]
  workspace_max_m: [0.7, 0.75, 1.3]
  table_z_m: 0.0
  table_clearance_m: 0.005
  watchdog_timeout_s: 0.25
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  multicast_scouting: false

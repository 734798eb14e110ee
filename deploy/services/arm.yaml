# Arm service: every command passes the safety layer before it reaches the arm.
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
arm_id: gen3
backend:
  type: sim            # sim (the sim service, over the bus) | kortex (a real Gen3: see deploy/services/arm-kortex.yaml)
# The calibrated mount of the arm base in the world (base_link position in m, roll-pitch-yaw in rad).
# Left out, it is the simulated rig's mount (shared/robot/description.py DEFAULT_BASE_*); a real rig sets it:
# base_xyz_m: [x, y, z]
# base_rpy_rad: [roll, pitch, yaw]
rate_hz: 100.0
speed_scale: 0.5
max_command_age_s: 0.2     # older commands are dropped (counted, reported), never executed late
future_tolerance_s: 0.05   # commands stamped further in the future are dropped (clocks: run NTP/PTP)
command_queue: 8
operator_socket: ""        # "" = $XDG_RUNTIME_DIR/d3f/arm-<rig>-<arm_id>.sock (or /tmp/d3f-<uid>/...)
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

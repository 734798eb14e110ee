# Arm service on a real Kinova Gen3 through the Kortex API (README: "Running on a real Gen3").
# No credentials here, and none on the command line: the service reads D3F_KORTEX_USERNAME and
# D3F_KORTEX_PASSWORD from its environment, or the secret file named in backend.credentials_file.
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
arm_id: gen3
backend:
  type: kortex
  ip: 192.168.1.10                 # the arm's address (Kinova's factory default on the base's Ethernet port)
  # credentials_file: /etc/d3f/kortex.secret   # one line username:password, chmod 600 (else the env variables)
  execution: trajectory            # trajectory: the arm plays the checked trajectory (PlayPreComputedJointTrajectory)
                                   # speeds: bounded joint-speed streaming (feed-forward + P, deadman)
  feedback_rate_hz: 200            # cyclic feedback over UDP 10001, its own thread and session (≥ 100)
  control_timeout_ms: 50           # stop, e-stop, speeds, feedback
  setup_timeout_ms: 3000           # sessions, start-up checks, trajectory upload
  connection_inactivity_timeout_ms: 2000   # the arm stops this session's motions when the link is silent this long
  deadman_s: 0.1                   # speeds mode: zero speeds + Stop without a fresh command for this long
  gripper: auto                    # auto (from the arm's product configuration) | none | robotiq_2f_85
# The calibrated mount of the arm base in the world (base_link position in m, roll-pitch-yaw in rad). A real
# rig must set it; left out, it is the simulated rig's mount:
# base_xyz_m: [x, y, z]
# base_rpy_rad: [roll, pitch, yaw]
rate_hz: 100.0
# First runs at reduced speed: every motion at most speed_scale × limits.velocity_scale × the joint velocity
# limits (here 0.5 × 0.25: about 10 %, 8°/s on the big joints). Raise speed_scale, then velocity_scale, once
# the rig is validated. The arm plays pre-computed trajectories at most 50°/s: velocity_scale ≤ 0.62 keeps
# every motion within it (faster ones are refused). Accelerations are refused above Kinova's hard limits ×
# velocity_scale (here 1.24 rad/s² on joints 1-4), and resampling a short move at 1 ms adds up to ~80 % to its
# planned peak: acceleration_rad_s2 ≤ 4.94 × velocity_scale / 1.8.
speed_scale: 0.5
max_command_age_s: 0.2
future_tolerance_s: 0.05
command_queue: 8
operator_socket: ""
limits:
  velocity_scale: 0.25             # hard cap of the safety layer, whatever a command asks
  acceleration_rad_s2: 0.65        # per joint, planned; what is sent stays within 4.94 × velocity_scale rad/s²
  workspace_min_m: [-0.95, -0.75, -0.01]
  workspace_max_m: [0.7, 0.75, 1.3]
  table_z_m: 0.0
  table_clearance_m: 0.005
  watchdog_timeout_s: 0.25
  state_timeout_s: 0.2             # a motion stops when the feedback is older than this
  max_motion_duration_s: 29.9      # the arm plays pre-computed trajectories of at most 30 000 samples (29.999 s)
  position_tolerance_rad: 0.05     # a motion stops when the arm is further than this from its plan
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  multicast_scouting: false

# The arm service: runs at the robot; every command passes the safety layer before the joints.
name: arm
entry: services.arm.service:main
config: shared.pipeline.arm:ArmServiceConfig
inputs:
  arm_command: {key: "d3f/{rig}/arm/{arm_id}/command", type: ArmCommand}
  arm_estop: {key: "d3f/{rig}/arm/{arm_id}/estop", type: ArmCommand, external: true, when: "e-stops from any identity (d3f estop)"}
  hardware_state: {key: "d3f/{rig}/arm/{arm_id}/hardware_state", type: ArmState, backend: sim}
outputs:
  arm_state: {key: "d3f/{rig}/arm/{arm_id}/state", type: ArmState}
  arm_safety: {key: "d3f/{rig}/arm/{arm_id}/safety", type: SafetyEvent}
  joint_target: {key: "d3f/{rig}/arm/{arm_id}/joint_target", type: ArmCommand, backend: sim}
  heartbeat: {key: "d3f/{rig}/health/arm/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/arm/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/arm/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  arm_id: {type: str, default: gen3, about: which arm of the rig (the <id> of the arm's keys)}
  backend:
    type: dict
    default: {type: sim}
    about: sim, or kortex and its settings
  base_xyz_m:
    type: list
    default: [-0.55, 0.0, 0.0]
    about: 'The calibrated arm mount: base_link in the world, position (m) and roll-pitch-yaw (rad).'
  base_rpy_rad:
    type: list
    default: [0.0, 0.0, 0.0]
    about: 'the arm''s base orientation in the world frame: roll, pitch, yaw (rad)'
  rate_hz: {type: float, default: 100.0, about: control period of the command loop and the state it publishes}
  speed_scale: {type: float, default: 0.5, about: fraction of the joint speed limits a motion may use at most}
  max_command_age_s: {type: float, default: 0.2, about: 'older commands are dropped, never executed late'}
  future_tolerance_s: {type: float, default: 0.05, about: commands stamped further ahead than this (a wrong clock) are
      dropped}
  command_queue: {type: int, default: 8, about: commands waiting behind the motion in progress; more are dropped}
  operator_socket: {type: str, default: '', about: 'the operator''s local channel; "" = default_socket_path(rig, arm_id)'}
  limits:
    type: dict
    default: {}
    about: SafetyLimits fields
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

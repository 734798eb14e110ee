# The simulator as a process: physics and rendering of a task episode. It publishes what real cameras and a
# real arm would, and takes the joint targets the arm service sends.
name: sim
entry: services.sim.service:main
config: shared.sim.service_config:SimServiceConfig
inputs:
  joint_target: {key: "d3f/{rig}/arm/{arm_id}/joint_target", type: ArmCommand}
  loop_status: {key: "d3f/{rig}/planner/main/status", type: LoopStatus}
outputs:
  rgbd: {key: "d3f/{rig}/camera/{camera}/rgbd", type: RgbdFrame}
  masks: {key: "d3f/{rig}/masks/{camera}/instances", type: InstanceMasks, when: publish_masks}
  hardware_state: {key: "d3f/{rig}/arm/{arm_id}/hardware_state", type: ArmState}
  goal: {key: "d3f/{rig}/goal/main/goal", type: Goal}
  episode: {key: "d3f/{rig}/sim/main/episode", type: EpisodeOutcome}
  heartbeat: {key: "d3f/{rig}/health/sim/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/sim/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/sim/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  arm_id: {type: str, default: gen3, about: which arm of the rig (the <id> of the arm's keys)}
  task: {type: str, default: rearrange, about: 'rearrange, push, debris or mug-upright (shared.sim.tasks)'}
  seed: {type: int, default: 0, about: 'the episode: its objects, layout and goal'}
  goal_style: {type: str, default: same, about: 'same, other-instances, color-shift, sketch or painterly'}
  camera_rate_hz: {type: float, default: 1.0, about: '0: no cameras (an arm-only simulation)'}
  max_target_age_s: {type: float, default: 0.2, about: 'older joint targets are dropped, like a real arm''s command timeout'}
  state_rate_hz: {type: float, default: 50.0, about: the simulated arm's state messages per second}
  depth_noise_std_m: {type: float, default: 0.0, about: depth noise at 1 m (grows with the square of the distance)}
  depth_hole_fraction: {type: float, default: 0.0, about: fraction of pixels without depth}
  publish_masks: {type: bool, default: true, about: the simulator's segmentation as InstanceMasks labelled sim-oracle}
  arm_base_xyz_m:
    type: list
    default: [-0.55, 0.0, 0.0]
    about: Where the simulated arm really stands (the arm service's config holds its calibration of this).
  arm_base_rpy_rad:
    type: list
    default: [0.0, 0.0, 0.0]
    about: 'the arm''s base orientation in the world frame: roll, pitch, yaw (rad)'
  max_frame_sets: {type: int, default: 0, about: 0 = until stopped}
  score_period_s: {type: float, default: 5.0, about: 'how often the episode''s ground-truth IoU is published (0: only
      at the end)'}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

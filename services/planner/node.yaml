# Planner: the goal image and freshly tracked keypoints → MPC (CEM, safety-checked) → arm commands, one action
# at a time, replanning after each.
name: planner
entry: services.planner.service:main
config: shared.pipeline.planner:PlannerServiceConfig
inputs:
  goal: {key: "d3f/{rig}/goal/main/goal", type: Goal}
  tracks: {key: "d3f/{rig}/tracker/main/tracks", type: Track}
  arm_state: {key: "d3f/{rig}/arm/{arm_id}/state", type: ArmState}
  arm_errors: {key: "d3f/{rig}/errors/arm/error", type: ErrorReport}
  rgbd: {key: "d3f/{rig}/camera/*/rgbd", type: RgbdFrame, when: "refine_goal_camera: the newest frame of each camera, read once per goal"}
outputs:
  arm_command: {key: "d3f/{rig}/arm/{arm_id}/command", type: ArmCommand}
  plan: {key: "d3f/{rig}/planner/main/plan", type: Plan}
  loop_status: {key: "d3f/{rig}/planner/main/status", type: LoopStatus}
  heartbeat: {key: "d3f/{rig}/health/planner/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/planner/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/planner/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  threads: {type: int, default: 1, about: 'CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget'}
  arm_id: {type: str, default: gen3, about: which arm of the rig (the <id> of the arm's keys)}
  mode: {type: str, default: pick_place, about: 'pick_place | push | upright (stand lying instances up first, then pick_place)'}
  planning:
    type: dict
    default: {}
    about: PlannerConfig fields (mode is set above)
  max_actions: {type: int, default: 0, about: '0: two per labelled object of the goal plus two (pushes: six)'}
  features: {type: object, default: color, about: 'Goal descriptors: "color" (the goal image at 1/goal_stride, RGB in
      0..1, like fusion''s colour descriptors), or a feature backend spec; must match what the keypoints carry.'}
  goal_stride: {type: int, default: 4, about: 'Goal descriptors: "color" (the goal image at 1/goal_stride, RGB in 0..1,
      like fusion''s colour descriptors), or a feature backend spec; must match what the keypoints carry.'}
  s: {type: float, default: 0.0, about: 'Eq. 9 temperature; 0: 0.5 for DINOv2 tokens, 30 for colour / unit-norm descriptors'}
  registration: {type: bool, default: true, about: 'Goal pixels from a planar rigid registration of each instance against
      its goal mask (the goal''s label_map), the descriptors choosing between poses the silhouette cannot tell apart;
      false, or a goal without masks: Eq. 9 per keypoint alone.'}
  feature_weight: {type: float, default: 100.0, about: px² per unit of descriptor distance in the registration's score}
  turn_descriptors: {type: bool, default: true, about: 'Each pose the registration compares turns the keypoints'' descriptors
      as it turns the part in the goal image, where the feature backend knows how (DAISY: not rotation invariant, but
      it turns by a rule).'}
  objective: {type: str, default: keypoints, about: 'What the goal asks of the keypoints: "keypoints", a goal pixel each
      (Eq. 9 and the registration), or "region": the goal image''s instances as one region to bring every keypoint into
      (granular material such as debris, where no piece has a goal of its own; push mode only; shared.core.objective.RegionCost).'}
  dynamics: {type: str, default: rigid, about: 'The push model the MPC rolls out: "rigid" (shared.core.dynamics.RigidPush)
      or "learned": the GNN of `d3f train-dynamics` (shared.core.gnn.LearnedPush) from dynamics_checkpoint (its dynamics.pt).'}
  dynamics_checkpoint: {type: str, default: '', about: 'The push model the MPC rolls out: "rigid" (shared.core.dynamics.RigidPush)
      or "learned": the GNN of `d3f train-dynamics` (shared.core.gnn.LearnedPush) from dynamics_checkpoint (its dynamics.pt).'}
  refine_goal_camera: {type: bool, default: true, about: 'The goal camera as given (a user''s approximate calibration)
      corrected once per goal against the static scene the rig''s cameras see (shared.core.correspondence.refine_goal_camera):
      one frame set of `cameras`, waited for at most frames_timeout_s (without one the camera is used as given).'}
  cameras:
    type: list
    default: ['0', '1', '2', '3']
    about: the camera ids that make a frame set
  frames_timeout_s: {type: float, default: 10.0, about: 'The goal camera as given (a user''s approximate calibration)
      corrected once per goal against the static scene the rig''s cameras see (shared.core.correspondence.refine_goal_camera):
      one frame set of `cameras`, waited for at most frames_timeout_s (without one the camera is used as given).'}
  mu: {type: float, default: 0.02, about: truncation (m) of the field the refinement reads the table's colour from (as
      fusion's)}
  set_aside_after: {type: int, default: 2, about: 'An instance near its goal (RMS at most correction_px before and after
      a correction) whose corrections do not lower its error by a fifth set_aside_after times is left where it is (its
      error no longer counts); 0: never. Farther off it is corrected again, whatever the last correction did: an object
      a centimetre off its goal overlaps its goal mask by well under 0.8.'}
  correction_px: {type: float, default: 8.0, about: 'An instance near its goal (RMS at most correction_px before and after
      a correction) whose corrections do not lower its error by a fifth set_aside_after times is left where it is (its
      error no longer counts); 0: never. Farther off it is corrected again, whatever the last correction did: an object
      a centimetre off its goal overlaps its goal mask by well under 0.8.'}
  settled_px: {type: float, default: 6.0, about: 'An instance seen at its goal (RMS within planning''s tolerance_px) counts
      as settled: its error no longer counts until it moves (its keypoints'' centroid settled_move_m from where it settled:
      another action knocked it) or reads above settled_px. Fresh keypoints give a resting instance an error that wanders
      by a few pixels from look to look; without this a good placement is "corrected" on noise, and a correction moves
      it by the placement''s own error. 0: off. An action also unsettles every instance within settled_contact_m (xy)
      of where the instance it acted on now is: it may have touched them (a mug set on the pad of its goal shifts the
      pad by millimetres).'}
  settled_move_m: {type: float, default: 0.006, about: 'An instance seen at its goal (RMS within planning''s tolerance_px)
      counts as settled: its error no longer counts until it moves (its keypoints'' centroid settled_move_m from where
      it settled: another action knocked it) or reads above settled_px. Fresh keypoints give a resting instance an error
      that wanders by a few pixels from look to look; without this a good placement is "corrected" on noise, and a correction
      moves it by the placement''s own error. 0: off. An action also unsettles every instance within settled_contact_m
      (xy) of where the instance it acted on now is: it may have touched them (a mug set on the pad of its goal shifts
      the pad by millimetres).'}
  settled_contact_m: {type: float, default: 0.02, about: 'An instance seen at its goal (RMS within planning''s tolerance_px)
      counts as settled: its error no longer counts until it moves (its keypoints'' centroid settled_move_m from where
      it settled: another action knocked it) or reads above settled_px. Fresh keypoints give a resting instance an error
      that wanders by a few pixels from look to look; without this a good placement is "corrected" on noise, and a correction
      moves it by the placement''s own error. 0: off. An action also unsettles every instance within settled_contact_m
      (xy) of where the instance it acted on now is: it may have touched them (a mug set on the pad of its goal shifts
      the pad by millimetres).'}
  grasp_retries: {type: int, default: 2, about: 'Picks of an instance that do not move it (its tracked centroid moves
      less than a third of what the plan meant) before it is pushed instead; pushes of it that keep failing as often:
      it is set aside.'}
  max_failed_actions: {type: int, default: 3, about: 'Actions the arm refused or interrupted in a row (each followed by
      a return home and a fresh look) before the loop ends `failed`; an e-stop, a fault or a motion timeout ends it at
      once.'}
  base_xyz_m:
    type: list
    default: [-0.55, 0.0, 0.0]
    about: 'The calibrated arm mount (as the arm service''s): plans are checked and sent in its base frame.'
  base_rpy_rad:
    type: list
    default: [0.0, 0.0, 0.0]
    about: 'the arm''s base orientation in the world frame: roll, pitch, yaw (rad)'
  limits:
    type: dict
    default: {}
    about: SafetyLimits fields (as the arm service's)
  home_joints_rad:
    type: list
    default: []
    about: '[]: where the arm was at the start'
  velocity_scale: {type: float, default: 1.0, about: 'ArmCommand.max_velocity_scale of the free motions (approach, transfer,
      home)'}
  contact_velocity_scale: {type: float, default: 0.35, about: '... and this fraction of it where the fingers touch or
      hold a part (descents, lifts, pushes, retreats): a part lifted or pushed fast slips and turns in the fingers and
      lands centimetres off.'}
  gripper_wait_s: {type: float, default: 0.8, about: 'After a gripper command: at least gripper_wait_s (the fingers''
      travel), then until the measured opening moves less than gripper_still_m over 0.1 s (the fingers have stopped, on
      the part or at the target), for at most gripper_timeout_s more. A fixed wait alone lifts a part the fingers are
      still closing on when the arm runs late (a loaded host, a slow gripper): it slips, or stays behind.'}
  gripper_still_m: {type: float, default: 0.0005, about: 'After a gripper command: at least gripper_wait_s (the fingers''
      travel), then until the measured opening moves less than gripper_still_m over 0.1 s (the fingers have stopped, on
      the part or at the target), for at most gripper_timeout_s more. A fixed wait alone lifts a part the fingers are
      still closing on when the arm runs late (a loaded host, a slow gripper): it slips, or stays behind.'}
  gripper_timeout_s: {type: float, default: 2.0, about: 'After a gripper command: at least gripper_wait_s (the fingers''
      travel), then until the measured opening moves less than gripper_still_m over 0.1 s (the fingers have stopped, on
      the part or at the target), for at most gripper_timeout_s more. A fixed wait alone lifts a part the fingers are
      still closing on when the arm runs late (a loaded host, a slow gripper): it slips, or stays behind.'}
  settle_s: {type: float, default: 0.5, about: 'after coming home, before the scene counts as settled'}
  motion_timeout_s: {type: float, default: 60.0, about: an action the arm does not report done by then ends the loop}
  track_timeout_s: {type: float, default: 60.0, about: waiting for a fresh track after an action}
  start_timeout_s: {type: float, default: 0.0, about: '0: wait for the goal, the arm and a track for ever'}
  stale_after_s: {type: float, default: 2.0, about: an input silent this long makes the heartbeat `degraded`}
  bus: {type: BusConfig, default: BusConfig() (shared.config.BusConfig), about: 'the Zenoh session: mode, connect/listen
      endpoints, auth (see shared.config.BusConfig)'}

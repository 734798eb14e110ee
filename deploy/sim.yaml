# The default deployment: the whole closed loop in simulation on one machine (`d3f up --config deploy/sim.yaml`,
# `make demo`). Every process is `d3f service <service> --config <config> --set <each of set>`; `d3f up` adds
# the rig, the router's endpoint (bus.connect) and multicast off to each. Processes start in this order.
name: sim
rig: sim                  # its own rig: simulated and real cameras never mix on one rig
router:
  host: 127.0.0.1
  port: 0                 # 0: a free port, chosen at start (d3f up --port to fix it)
log_dir: outputs/logs     # one <process>.log each (d3f up --logs to move them)
processes:
  router:
    service: router
    config: deploy/services/router.yaml
  sim:
    service: sim
    config: deploy/services/sim.yaml
    # Seed 11: two objects to rearrange, so the demo stays within a few minutes on two cores.
    set: [task=rearrange, seed=11, camera_rate_hz=1.0]
  # The extraction pool: a dispatcher hands each camera frame to one of the extractor workers (DAISY, the
  # weight-free descriptor); fusion, the tracker and the planner use the same descriptors.
  # The perception processes run at niceness 5: on a machine with few cores the simulated physics and the
  # arm's control loop, which must keep to the wall clock, get the cores first (a starved physics thread
  # catches up in bursts, and the arm follows its stream in jerks).
  dispatcher:
    service: dispatcher
    config: deploy/services/dispatcher.yaml
  extractor:
    service: extractor
    config: deploy/services/extractor.yaml
    replicas: 2
    nice: 5
  fusion:
    service: fusion
    config: deploy/services/fusion.yaml
    nice: 5
    # 60 keypoints per instance: fewer leave thin objects (a fork) short of their silhouette in the goal.
    # The simulated tasks put object centres up to 0.3 m either side of the table's middle, and a shoe or a
    # fork reaches 12 cm from its centre: the box must hold all of it, or the cut-off part slides the
    # registration along the object.
    set: [per_instance=60, features=bus, 'bounds=[-0.45, 0.4, -0.45, 0.45, 0.0, 0.2]']
  tracker:
    service: tracker
    config: deploy/services/tracker.yaml
    nice: 5
    set: ['features={type: daisy}', reinit_after_s=5]
  planner:
    service: planner
    config: deploy/services/planner.yaml
    set: ['features={type: daisy}']
  arm:
    service: arm
    config: deploy/services/arm.yaml
    # The sim may take a while to build its world on a loaded machine: the arm waits for its first state.
    # States that a busy host delays arrive in bursts and with uneven delays. Each is compared with one that
    # arrived at least limits.state_window_s earlier: over 0.25 s, and with the slack, a sample held up ~0.3 s
    # longer than the one before it still reads as a motion the arm can make at 0.7 of the speed limits (over
    # 50 ms, ~0.15 s: a deployment beside two other jobs latched false state faults). Jumps no arm makes are
    # still caught, and the tracking error bounds the rest. At 0.7 of the speed limits the simulated wrist
    # lags its target by less than 0.35 rad on a quiet host; a simulator held up 0.4 s by other jobs lags
    # more, so the simulated rig allows 0.5 rad (a stuck or blocked arm still faults within a second).
    set: [speed_scale=0.7, backend.wait_s=60, limits.state_slack_rad=0.08, limits.state_window_s=0.25,
          limits.max_tracking_error_rad=0.5]

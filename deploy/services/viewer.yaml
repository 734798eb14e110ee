# Viewer service: the rig's traffic in rerun. url: a running viewer (`rerun` on the workstation listens on
# rerun+http://127.0.0.1:9876/proxy); leave it empty to write rrd instead.
rig: default
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
keys: "d3f/{rig}/**"
url: ""
rrd: recordings/live.rrd
cameras: ["0", "1", "2", "3"]
capacity: 64             # samples waiting to be shown; older ones are dropped when the viewer falls behind
foxglove: false          # true: serve Foxglove's WebSocket protocol instead of rerun (d3f view --foxglove)
foxglove_host: 127.0.0.1 # loopback: the server is read-only but has no access control of its own
foxglove_port: 8765
arm_base_xyz_m: [-0.55, 0.0, 0.0]   # where the arm base stands in the world (as in deploy/services/arm.yaml)
arm_base_rpy_rad: [0.0, 0.0, 0.0]
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

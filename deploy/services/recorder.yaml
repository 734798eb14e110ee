# Recorder service: every sample of the rig into MCAP, answering storage queries (latest, _time ranges).
rig: default
keys: ["d3f/{rig}/**"]
out: recordings/session.mcap
duration_s: 0            # 0: until stopped
queryable: true
max_queue_mb: 512        # samples waiting for the disk beyond this are dropped and reported
foxglove: false          # true: Foxglove's schemas beside the project's channels (the file opens in Foxglove as is)
arm_base_xyz_m: [-0.55, 0.0, 0.0]   # where the arm base stands in the world (for the arm's links in that view)
arm_base_rpy_rad: [0.0, 0.0, 0.0]
writer:
  flush_period_s: 1.0    # a crash loses at most this much
  chunk_bytes: 8388608
  max_file_bytes: 0      # rotate to session.1.mcap, … beyond this size (0: never)
  max_file_s: 0          # … or beyond this duration
  max_total_bytes: 0     # quota over all files: reaching it stops recording with an error (0: none)
  compression: zstd      # zstd | lz4 | none
  fsync: true
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

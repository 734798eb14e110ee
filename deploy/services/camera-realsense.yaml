# Camera service with Intel RealSense cameras (needs `pip install pyrealsense2`).
# One pipeline per camera; depth aligned to colour, in metres. Each camera's pose is read from its
# calibration file: the 4×4 world→camera transform (.npy, or .yaml/.json with a `world_to_camera` key).
# To replay a recording instead of a live camera, give `bag: path/to/recording.bag` in place of `serial`.
rig: lab
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
backend:
  type: realsense
  width: 640
  height: 480
  fps: 30
  timeout_ms: 5000
  cameras:
    - id: "0"
      serial: "000000000000"        # printed on the camera; `rs-enumerate-devices` lists it
      calibration: calib/camera_0.yaml
    - id: "1"
      serial: "000000000001"
      calibration: calib/camera_1.yaml
rate_hz: 2.0
publish_masks: false
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

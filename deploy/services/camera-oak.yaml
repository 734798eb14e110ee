# Camera service with Luxonis OAK-D cameras (needs depthai's v2 API: `pip install 'depthai<3'`).
# Colour at 1080p scaled by 1/3 (640×360); stereo depth aligned to the colour camera on the device, in
# metres; factory intrinsics of the colour camera. Each camera's pose is read from its calibration file:
# the 4×4 world→camera transform (.npy, or .yaml/.json with a `world_to_camera` key).
rig: lab
threads: 1            # CPU threads of its numeric pools (torch, OpenMP, OpenCV); 0 = one per core
backend:
  type: oak
  resolution: 1080p
  isp_scale: [1, 3]
  mono_resolution: 400p
  fps: 15
  timeout_ms: 5000
  cameras:
    - id: "0"
      mxid: "14442C1000000000AA"   # the device's MxId (depthai lists the available ones)
      calibration: calib/camera_0.yaml
rate_hz: 2.0
publish_masks: false
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:0"]
  connect: []
  multicast_scouting: false

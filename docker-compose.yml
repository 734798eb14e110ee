# The deployment over a Zenoh router, secured: mutual TLS on every link and access control by identity
# (deploy/zenoh/router-tls.json5, rendered from shared/acl.py). Build once, then run the simulated rig:
#   docker compose build
#   docker compose up                          # router, sim and every stage of the pipeline
#   docker compose up --scale extractor=4      # a bigger extraction pool
#   docker compose --profile gpu up            # + extraction workers on NVIDIA GPUs (CUDA build of torch)
#   docker compose --profile robot up router camera arm-kortex recorder ...   # at the robot (README)
# The one-shot `certs` service makes a test CA and a certificate per identity in the `certs` volume on the
# first start; bring your own with D3F_CERTS=/path/to/folder (README: "Deployment and security").
# Clients wait for the router however long it takes (connect timeout -1) and reconnect when it restarts.

# Every d3f service: its bus settings come from D3F_SET (`;`-separated --set items that each service applies
# before its own command line's), its health check is `d3f health --self` (the heartbeat of the service this
# container runs, read from its command line: name, --config, --set).
x-d3f: &d3f
  image: d3fields:cpu
  build:
    context: .
    dockerfile: deploy/Dockerfile
  user: "${D3F_UID:-10001}"
  environment:
    MUJOCO_GL: egl
    D3F_SET: "bus.zenoh_config_file=deploy/zenoh/${D3F_CLIENT_CONFIG:-client-tls.json5};bus.auth=tls;bus.tls_dir=/certs"
  healthcheck: &health
    test: ["CMD", "python", "-m", "shared.apps.operations", "health", "--self"]
    interval: 30s
    timeout: 20s
    start_period: 120s                     # model loading and the first frames
    retries: 3
  volumes:
    - ./deploy:/app/deploy:ro              # the configs, mounted: edits apply on restart, no rebuild
    - ${D3F_CERTS:-certs}:/certs:ro
  depends_on:
    certs: {condition: service_completed_successfully}
    router: {condition: service_started}
  restart: unless-stopped

x-d3f-cuda: &d3f-cuda
  <<: *d3f
  image: d3fields:cuda
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      TORCH_INDEX: ${D3F_TORCH_INDEX:-https://download.pytorch.org/whl/cu130}
  profiles: [gpu]
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: ${D3F_GPUS:-all}
            capabilities: [gpu]

services:
  # Test credentials, made once (kept on later starts). Real deployments bring their own CA: D3F_CERTS.
  certs:
    image: d3fields:cpu
    build:
      context: .
      dockerfile: deploy/Dockerfile
    user: "${D3F_UID:-10001}"
    command: ["d3f", "certs", "--out", "/certs", "--hosts", "${D3F_ROUTER_HOSTS:-router,localhost,127.0.0.1,robot-host}"]
    volumes:
      - ${D3F_CERTS:-certs}:/certs
    restart: "no"

  # zenohd at exactly the Python package's version (constraints.txt: eclipse-zenoh==1.10.2). Published on
  # the host's loopback only; at the robot, D3F_ROUTER_BIND=<robot LAN address> lets other hosts join.
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router-tls.json5:/etc/zenoh/router.json5:ro
      - ${D3F_CERTS:-certs}:/certs:ro
    ports: ["${D3F_ROUTER_BIND:-127.0.0.1}:7447:7447"]
    depends_on:
      certs: {condition: service_completed_successfully}
    restart: unless-stopped

  # physics and rendering: stands in for the cameras and the arm hardware
  sim:
    <<: *d3f
    command: ["d3f", "service", "sim", "--config", "deploy/services/sim.yaml"]

  # hands camera frames to the extraction pool, publishes each result once
  dispatcher:
    <<: *d3f
    command: ["d3f", "service", "dispatcher", "--config", "deploy/services/dispatcher.yaml"]

  # a pool worker (CPU build): docker compose up --scale extractor=4
  extractor:
    <<: *d3f
    command: ["d3f", "service", "extractor", "--config", "deploy/services/extractor.yaml"]
    volumes:
      - ./deploy:/app/deploy:ro
      - ${D3F_CERTS:-certs}:/certs:ro
      - models:/models:ro

  # fused field -> keypoints
  fusion:
    <<: *d3f
    command: ["d3f", "service", "fusion", "--config", "deploy/services/fusion.yaml",
              "--set", "features=bus"]

  # keypoint tracks
  tracker:
    <<: *d3f
    command: ["d3f", "service", "tracker", "--config", "deploy/services/tracker.yaml",
              "--set", "features={type: daisy}"]

  # MPC; the only identity that may command the arm
  planner:
    <<: *d3f
    command: ["d3f", "service", "planner", "--config", "deploy/services/planner.yaml",
              "--set", "features={type: daisy}"]

  # the safety layer in front of the (simulated) arm
  arm:
    <<: *d3f
    command: ["d3f", "service", "arm", "--config", "deploy/services/arm.yaml"]

  # every sample to MCAP; answers time-range queries
  recorder:
    <<: *d3f
    command: ["d3f", "service", "recorder", "--config", "deploy/services/recorder.yaml"]
    volumes:
      - ./deploy:/app/deploy:ro
      - ${D3F_CERTS:-certs}:/certs:ro
      - recordings:/data/recordings

  # rerun viewer feed (read only)
  viewer:
    <<: *d3f
    command: ["d3f", "service", "viewer", "--config", "deploy/services/viewer.yaml"]

  # profile gpu: pool workers on the GPU (DINOv2 from the models volume); on a GPU host of its own:
  # D3F_CLIENT_CONFIG=client-remote-tls.json5 D3F_ROBOT_HOST=<robot address> docker compose --profile gpu up --no-deps extractor-gpu
  extractor-gpu:
    <<: *d3f-cuda
    command: ["d3f", "service", "extractor", "--config", "deploy/services/extractor.yaml",
              "--set", "features={type: dinov2, weights: /models/dinov2, device: cuda, dtype: float16}"]
    volumes:
      - ./deploy:/app/deploy:ro
      - ${D3F_CERTS:-certs}:/certs:ro
      - models:/models:ro
    extra_hosts: ["robot-host:${D3F_ROBOT_HOST:-host-gateway}"]

  # profile robot: the cameras at the robot (set the real backend in deploy/services/camera.yaml)
  camera:
    <<: *d3f
    command: ["d3f", "service", "camera", "--config", "deploy/services/camera.yaml"]
    environment: &robot-env
      MUJOCO_GL: egl
      D3F_SET: "bus.zenoh_config_file=deploy/zenoh/client-host-tls.json5;bus.auth=tls;bus.tls_dir=/certs"
    profiles: [robot]
    network_mode: host                     # the arm's and the cameras' networks; the router on localhost:7447
    depends_on:
      certs: {condition: service_completed_successfully}
    devices: ["/dev/bus/usb:/dev/bus/usb"]  # USB cameras

  # profile robot: the arm service in front of the real Gen3 (Kortex API). Credentials come from the
  # environment of `docker compose` (D3F_KORTEX_USERNAME, D3F_KORTEX_PASSWORD), never from this file
  arm-kortex:
    <<: *d3f
    command: ["d3f", "service", "arm", "--config", "deploy/services/arm-kortex.yaml"]
    profiles: [robot]
    network_mode: host                     # the arm's and the cameras' networks; the router on localhost:7447
    depends_on:
      certs: {condition: service_completed_successfully}
    environment:
      <<: *robot-env
      D3F_KORTEX_USERNAME: ${D3F_KORTEX_USERNAME:-}
      D3F_KORTEX_PASSWORD: ${D3F_KORTEX_PASSWORD:-}

volumes:
  certs:        # the test CA and per-identity credentials (made by the certs service)
  recordings:   # the recorder's MCAP files
  models:       # model weights (DINOv2, Grounding-DINO, SAM): copy them in, they are never downloaded

# The fusion pipeline over a Zenoh router. Build the image once (docker compose build), then
#   docker compose up
# Cameras replay a recorded dataset until the simulator and hardware camera services join.
x-d3f: &d3f
  build: .
  image: d3fields:latest
  environment:
    - D3F_BUS_MODE=client
  depends_on: [zenoh]
  restart: unless-stopped

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["--cfg", "listen/endpoints:[\"tcp/0.0.0.0:7447\"]", "--cfg", "scouting/multicast/enabled:false"]
    ports: ["7447:7447"]
    restart: unless-stopped

  camera:
    <<: *d3f
    command: ["d3f", "service", "camera", "--config", "deploy/camera.yaml",
              "--set", "bus.mode=client", "--set", "bus.connect=[\"tcp/zenoh:7447\"]"]
    volumes: ["./data:/data:ro"]

  fusion:
    <<: *d3f
    command: ["d3f", "service", "fusion", "--config", "deploy/fusion.yaml",
              "--set", "bus.mode=client", "--set", "bus.connect=[\"tcp/zenoh:7447\"]"]

# The viewer: everything on its keys (default d3f/{rig}/**, `keys`) streamed to rerun (a running viewer, or an
# .rrd file), or with `foxglove: true` served to Foxglove over its WebSocket protocol (read-only, loopback by
# default). It shows what is there, whatever its type; malformed samples go to its errors key.
name: viewer
entry: services.viewer.service:main
config: shared.viewer:ViewerServiceConfig
inputs:
  samples: {key: "d3f/{rig}/**", type: any, when: "every message on its keys"}
outputs:
  heartbeat: {key: "d3f/{rig}/health/viewer/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/viewer/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/viewer/error", type: ErrorReport}

# Router: the Zenoh router of a deployment (development, `d3f up`); every other service connects to it.
name: router
entry: services.router.service:main
config: shared.bus:RouterServiceConfig
inputs: {}
outputs:
  heartbeat: {key: "d3f/{rig}/health/router/heartbeat", type: Heartbeat}
  alive: {key: "d3f/{rig}/alive/router/{instance}", kind: token, when: "while the process runs"}
  errors: {key: "d3f/{rig}/errors/router/error", type: ErrorReport}

# parameters: every field of the config class, its type, default and meaning (generated from the class:
# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)
parameters:
  rig: {type: str, default: default, about: 'the rig this service belongs to: the <rig> of every key it reads and writes'}
  listen:
    type: list
    default: ['tcp/127.0.0.1:7447']
    about: the endpoints it accepts on
  multicast_scouting: {type: bool, default: false, about: 'find peers by multicast (off: only configured endpoints)'}

"""The two processes of the two-host test (test_deployments.py), each run inside its own network namespace:

  robot ADDR PORT CERTS   the router (deploy/zenoh/router-tls.json5 on tls/ADDR:PORT), the sim and arm
                          services, and a fusion-identity client counting the features that come back
  gpu   ADDR PORT CERTS   a dispatcher-identity client: every camera frame in, one feature message out (what
                          the pool's front does; its workers answer jobs and read no stream)
  router ADDR PORT CERTS RIG  the router alone, and a viewer-identity client following the sim's episode on RIG
                          (the test starts the deployment's services as processes of their own around it)

Both print one JSON line per 0.2 s on stdout (counts and the arm's state) until stdin closes.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RIG = "twohost"


def _bus(addr: str, port: int, certs: str):
    from shared.config import BusConfig

    return BusConfig(mode="client", connect=[f"tls/{addr}:{port}"], connect_timeout_ms=-1, auth="tls", tls_dir=certs)


def _report(stop: threading.Event, status) -> None:
    while not stop.wait(0.2):
        print(json.dumps(status()), flush=True)


def _router(addr: str, port: int, certs: str):
    """The committed mutual-TLS router configuration, on ADDR:PORT and loopback, with the test's certificates."""
    import zenoh

    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / "router-tls.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/{addr}:{port}", f"tls/127.0.0.1:{port}"]))
    for k, name in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "router.pem"),
                    ("listen_private_key", "router-key.pem"), ("connect_certificate", "router.pem"),
                    ("connect_private_key", "router-key.pem")):
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(f"{certs}/{name}"))
    return zenoh.open(conf)


def router(addr: str, port: int, certs: str, rig: str) -> None:
    from shared import keys
    from shared.bus import Bus
    from shared.messages import EpisodeOutcome, LoopStatus

    session = _router(addr, port, certs)
    viewer = Bus(_bus("127.0.0.1", port, certs), rig, "viewer")
    latest: dict = {}
    viewer.subscribe(keys.episode(rig), lambda k, m: latest.__setitem__("episode", m), expected=EpisodeOutcome,
                     history=True)
    viewer.subscribe(keys.loop_status(rig), lambda k, m: latest.__setitem__("loop", m), expected=LoopStatus,
                     history=True)

    def status():
        ep, loop = latest.get("episode"), latest.get("loop")
        return {"loop": loop.state if loop else None, "actions": loop.actions_executed if loop else 0,
                "final": bool(ep and ep.final), "task": ep.task if ep else None,
                "iou": ep.iou if ep else None, "iou_start": ep.iou_start if ep else None}

    stop = threading.Event()
    threading.Thread(target=_report, args=(stop, status), daemon=True).start()
    sys.stdin.read()
    stop.set()
    viewer.close()
    session.close()


def robot(addr: str, port: int, certs: str) -> None:
    from services.arm.service import run as run_arm
    from shared.sim.service_config import SimServiceConfig
    from services.sim.service import run as run_sim
    from shared import keys
    from shared.bus import Bus
    from shared.messages import ArmState
    from shared.pipeline.arm import ArmServiceConfig

    router = _router(addr, port, certs)
    cfg = _bus("127.0.0.1", port, certs)
    stop = threading.Event()
    threads = [threading.Thread(target=run_sim, daemon=True, args=(SimServiceConfig(
                   rig=RIG, task="push", seed=1, camera_rate_hz=1.0, bus=cfg), stop)),
               threading.Thread(target=run_arm, daemon=True, args=(ArmServiceConfig(
                   rig=RIG, bus=cfg, operator_socket=f"{certs}/arm.sock"), stop))]
    for t in threads:
        t.start()
    fusion = Bus(cfg, RIG, "fusion")
    feats, states = [0], []
    fusion.session.declare_subscriber(keys.all_features(RIG), lambda s: feats.__setitem__(0, feats[0] + 1))
    viewer = Bus(cfg, RIG, "viewer")
    viewer.subscribe(keys.arm_state(RIG), lambda k, m: states.append(m), expected=ArmState)

    def status():
        s = states[-1] if states else None
        return {"features": feats[0], "arm_mode": s.mode if s else None, "estop": s.estop if s else None,
                "q": [round(float(x), 5) for x in s.joint_positions] if s else None}

    threading.Thread(target=_report, args=(stop, status), daemon=True).start()
    sys.stdin.read()  # until the test closes our stdin
    stop.set()
    for t in threads:
        t.join(5)
    fusion.close()
    viewer.close()
    router.close()


def gpu(addr: str, port: int, certs: str) -> None:
    from shared import keys
    from shared.bus import open_session

    session = open_session(_bus(addr, port, certs), "dispatcher")
    frames = [0]
    pubs = {}

    def on_frame(sample):
        frames[0] += 1
        camera = str(sample.key_expr).split("/")[3]
        pub = pubs.get(camera) or pubs.setdefault(camera, session.declare_publisher(keys.features(RIG, camera)))
        pub.put(b"features-of-" + str(frames[0]).encode())

    session.declare_subscriber(keys.all_rgbd(RIG), on_frame)
    stop = threading.Event()
    threading.Thread(target=_report, args=(stop, lambda: {"frames": frames[0]}), daemon=True).start()
    sys.stdin.read()
    stop.set()
    session.close()


if __name__ == "__main__":
    role, addr, port, certs, *rest = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], *sys.argv[5:]
    {"robot": robot, "gpu": gpu, "router": router}[role](addr, port, certs, *rest)
    time.sleep(0.1)

"""Deployment commands: `d3f certs` (a test CA and per-service credentials), `d3f zenoh-config` (the router
configurations under deploy/zenoh/, from the access-control policy), `d3f health` (a service's heartbeat, for
container health checks), `d3f estop` (engage the e-stop over the bus, from any identity) and `d3f bus-bench`
(frames through the router with and without TLS)."""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import sys
import threading
import time
from pathlib import Path

from shared import acl, keys, security
from shared.config import BusConfig, env_overrides, from_dict, load_data
from shared.files import write_text

log = logging.getLogger(__name__)

ROUTER_FILES = {"tls": "router-tls.json5", "usrpwd": "router-usrpwd.json5"}
HEALTH_OK = ("ok", "degraded")


def register(sub) -> None:
    """Add this module's subcommands to `sub` (the `d3f` parser's, or `python -m shared.apps.operations`'s), each with
    its handler."""
    p = sub.add_parser("certs", help="make a test CA and a certificate (and password) per service identity")
    p.add_argument("--out", required=True, help="folder for ca.pem, <identity>.pem, <identity>-key.pem (0600)")
    p.add_argument("--services", default=",".join(acl.POLICY),
                   help="comma-separated identities (default: every identity of the access-control policy); "
                        "the router's is always made")
    p.add_argument("--hosts", default="router,localhost,127.0.0.1",
                   help="names and addresses clients dial the router by (its certificate's alternative names)")
    p.add_argument("--days", type=int, default=365)
    p.add_argument("--passwords", action="store_true",
                   help="also write users.txt (the router's user:password dictionary) and <identity>.password")
    p.add_argument("--force", action="store_true", help="replace existing certificates and passwords")

    p = sub.add_parser("zenoh-config", help="write the router configurations (deploy/zenoh/) from the policy")
    p.add_argument("--out", default="deploy/zenoh")
    p.add_argument("--certs-dir", default="/certs", help="where the router finds its credentials at run time")

    for name, text in (("health", "exit 0 when a heartbeat of the named service arrives with an accepted status"),
                       ("estop", "engage the arm's e-stop over the bus (open to every identity)")):
        p = sub.add_parser(name, help=text)
        if name == "health":
            p.add_argument("service", nargs="?", default=None,
                           help="service name (its heartbeat key and, by default, its identity)")
            p.add_argument("--self", action="store_true", dest="of_self",
                           help="the service this container (or host) runs: its name, --config and --set are "
                                "read from the `d3f service` process's command line (a compose health check)")
            p.add_argument("--accept", default=",".join(HEALTH_OK), help="statuses that count as healthy")
        else:
            p.add_argument("--arm-id", default="gen3")
            p.add_argument("--identity", default="operator", help="whose credentials to use (bus.auth)")
            p.add_argument("--reason", default="", help="recorded as the command's source")
        p.add_argument("--config", default=None, help="a service YAML: its `rig` and `bus` sections are used")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override rig or bus.*")
        p.add_argument("--rig", default=None)
        p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait (connecting included)")

    p = sub.add_parser("bus-bench", help="latency and throughput of RGB-D frames through a router, with and "
                                         "without TLS, on loopback or across a link (--listen/--connect)")
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--json", action="store_true")
    p.add_argument("--listen", default="", metavar="HOST:PORT",
                   help="run the routers only: plain TCP on PORT, mutual TLS + ACL on PORT+1 (until stdin closes)")
    p.add_argument("--connect", default="", metavar="HOST:PORT", help="measure through the routers of --listen")
    p.add_argument("--certs", default="", metavar="DIR", help="certificates of both sides (--listen makes them)")

    for name, handler in (("certs", _certs), ("zenoh-config", _zenoh_config), ("health", _health),
                          ("estop", _estop), ("bus-bench", _bus_bench)):
        sub.choices[name].set_defaults(handler=handler)


def run(args) -> int:
    return args.handler(args)


# -- credentials --------------------------------------------------------------------------------------------
def write_passwords(out: str | Path, identities: list[str], overwrite: bool = False) -> Path:
    """A random password per identity in <identity>.password and the router's dictionary users.txt (lines
    `identity:password`), all mode 0600. Existing passwords are kept unless `overwrite`."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    lines = []
    for ident in identities:
        path = folder / f"{security._check_identity(ident)}.password"
        if path.is_file() and not overwrite:
            password = security.read_secret(path, "password file")
        else:
            password = secrets.token_urlsafe(24)
            security._write_private(path, (password + "\n").encode())
        lines.append(f"{ident}:{password}")
    users = folder / "users.txt"
    security._write_private(users, ("\n".join(lines) + "\n").encode())
    return users


def _certs(args) -> int:
    idents = [s.strip() for s in args.services.split(",") if s.strip()]
    idents = list(dict.fromkeys([security.ROUTER_IDENTITY, *idents]))
    hosts = [h.strip() for h in args.hosts.split(",") if h.strip()]
    written = security.make_certs(args.out, idents, hosts, args.days, overwrite=args.force)
    print(f"{args.out}: CA {written['ca']} and certificates for {', '.join(idents)} (keys *-key.pem, mode 0600)")
    if args.passwords:
        users = write_passwords(args.out, [i for i in idents if i != security.ROUTER_IDENTITY], args.force)
        print(f"{users}: the router's user dictionary; <identity>.password for each client")
    return 0


def router_files(certs_dir: str = "/certs") -> dict[str, str]:
    """File name → JSON5 text of each router configuration under deploy/zenoh/."""
    title = {
        "tls": "zenohd: mutual TLS on 7447 (every client presents a certificate of the deployment's CA, its\n"
               "common name is its identity) and access control by identity, default deny.",
        "usrpwd": "zenohd: user/password authentication on tcp 7447 (the simpler alternative: the link is not\n"
                  "encrypted, every sample travels in clear; keep it to a network you trust) and access control\n"
                  "by user name, default deny.",
    }
    out = {}
    for auth, name in ROUTER_FILES.items():
        listen = ("tls/0.0.0.0:7447",) if auth == "tls" else ("tcp/0.0.0.0:7447",)
        conf = acl.router_config(auth, listen, certs_dir, f"{certs_dir}/users.txt")
        out[name] = acl.render_json5(conf, title[auth])
    return out


def _zenoh_config(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, text in router_files(args.certs_dir).items():
        write_text(out / name, text)
        print(out / name)
    return 0


# -- bus clients ----------------------------------------------------------------------------------------------
def _is_rig_or_bus(item: str) -> bool:
    return item.split("=", 1)[0].strip().split(".")[0] in ("rig", "bus")


def bus_from(config: str | None, overrides: list[str], rig: str | None) -> tuple[str, BusConfig]:
    """(rig, BusConfig) from a service's YAML (only its `rig` and `bus` sections), the rig and bus overrides of
    D3F_SET (the rest of it is for the services themselves), then `--set` overrides."""
    env = [item for item in env_overrides() if _is_rig_or_bus(item)]
    data = load_data(config, env + list(overrides), sections=("rig", "bus"))
    bus = from_dict(BusConfig, data.get("bus") or {}, "bus")
    return rig or str(data.get("rig", "default")), bus


def _session(bus: BusConfig, identity: str, timeout_s: float):
    """A session that gives up connecting after `timeout_s` (a health check must not hang on a down router)."""
    import json

    import zenoh

    from shared.bus import zenoh_config

    conf = zenoh_config(bus, identity)
    conf.insert_json5("connect/timeout_ms", json.dumps(max(1, int(timeout_s * 1000))))
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot reach the bus: {exc}") from None


def check_health(service: str, rig: str, bus: BusConfig, timeout_s: float = 10.0,
                 accept: tuple = HEALTH_OK) -> tuple[bool, str]:
    """(healthy, what was seen): waits up to `timeout_s` for a Heartbeat of `service` whose status is in
    `accept`. A heartbeat arrives only from a running service, so its arrival proves it is alive now."""
    from shared.codec import decode
    from shared.messages import Heartbeat, MessageError

    deadline = time.monotonic() + timeout_s
    session = _session(bus, service, timeout_s)
    seen: list = []
    got = threading.Event()

    def on_sample(sample):
        try:
            msg = decode(sample.payload.to_bytes())
        except MessageError:
            return
        if isinstance(msg, Heartbeat) and msg.service == service:
            seen.append(msg)
            if msg.status in accept:
                got.set()

    try:
        session.declare_subscriber(keys.heartbeat(rig, service), on_sample)
        got.wait(max(0.0, deadline - time.monotonic()))
    finally:
        session.close()
    if got.is_set():
        return True, f"{service}: {[m for m in seen if m.status in accept][-1].status}"
    if seen:
        last = seen[-1]
        return False, f"{service}: status {last.status} ({last.detail or 'no detail'})"
    return False, f"{service}: no heartbeat on {keys.heartbeat(rig, service)} within {timeout_s:.1f} s"


def service_command(argv: list[str]) -> tuple[str, str | None, list[str]] | None:
    """(service name, --config, the --set values) of a `d3f service NAME …` (or `python -m shared.cli service
    NAME …`) command line; None for any other."""
    for i, arg in enumerate(argv[:-1]):
        if arg == "service" and i > 0 and (argv[i - 1].endswith("d3f") or argv[i - 1] == "shared.cli"):
            rest = argv[i + 2:]
            config = next((rest[j + 1] for j, a in enumerate(rest[:-1]) if a == "--config"), None)
            return argv[i + 1], config, [rest[j + 1] for j, a in enumerate(rest[:-1]) if a == "--set"]
    return None


def own_service(proc: str | Path = "/proc") -> tuple[str, str | None, list[str]]:
    """`service_command` of the `d3f service` process on this host (in a container: the container's), the
    oldest when there are several. Raises ValueError when there is none."""
    found = []
    for entry in Path(proc).iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        cmd = service_command([a for a in argv if a])
        if cmd is not None:
            found.append((int(entry.name), cmd))
    if not found:
        raise ValueError(f"no `d3f service` process found under {proc}")
    return min(found)[1]


def _health(args) -> int:
    if args.of_self:
        try:
            args.service, args.config, sets = own_service()
        except ValueError as exc:
            print(f"d3f health --self: {exc}", file=sys.stderr)
            return 1
        args.set = [item for item in sets if _is_rig_or_bus(item)] + list(args.set)
    elif not args.service:
        print("d3f health: name the service, or --self for the one this host runs", file=sys.stderr)
        return 2
    rig, bus = bus_from(args.config, args.set, args.rig)
    accept = tuple(s.strip() for s in args.accept.split(",") if s.strip())
    try:
        ok, what = check_health(args.service, rig, bus, args.timeout, accept)
    except ConnectionError as exc:
        print(f"d3f health: {args.service}: {exc}", file=sys.stderr)
        return 1
    print(what, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


def send_estop(rig: str, arm_id: str, bus: BusConfig, identity: str, reason: str = "",
               timeout_s: float = 5.0) -> tuple[bool, str]:
    """Put an e-stop on the arm's e-stop key until the arm reports the e-stop engaged (its ArmState), or
    `timeout_s` passes. Returns (confirmed, what happened)."""
    from shared.codec import decode, encode
    from shared.messages import ArmCommand, ArmState, MessageError

    deadline = time.monotonic() + timeout_s
    session = _session(bus, identity, timeout_s)
    engaged = threading.Event()

    def on_state(sample):
        try:
            msg = decode(sample.payload.to_bytes())
        except MessageError:
            return
        if isinstance(msg, ArmState) and msg.estop:
            engaged.set()

    source = f"{identity}@{os.uname().nodename}" + (f": {reason}" if reason else "")
    try:
        session.declare_subscriber(keys.arm_state(rig, arm_id), on_state)
        pub = session.declare_publisher(keys.arm_estop(rig, arm_id))
        seq = 0
        # Re-sent until confirmed: a put before the router has told this session of the arm's subscription
        # goes nowhere.
        while not engaged.is_set() and time.monotonic() < deadline:
            seq += 1
            pub.put(encode(ArmCommand(rig=rig, seq=seq, stamp_ns=time.time_ns(), arm_id=arm_id, kind="estop",
                                      source=source[:200])))
            engaged.wait(0.2)
    finally:
        session.close()
    if engaged.is_set():
        return True, f"e-stop engaged on rig {rig} arm {arm_id}"
    return False, f"no confirmation from arm {arm_id} of rig {rig} within {timeout_s:.1f} s"


def _estop(args) -> int:
    rig, bus = bus_from(args.config, args.set, args.rig)
    try:
        ok, what = send_estop(rig, args.arm_id, bus, args.identity, args.reason, args.timeout)
    except ConnectionError as exc:
        print(f"d3f estop: {exc}", file=sys.stderr)
        return 1
    print(what, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


# -- benchmark --------------------------------------------------------------------------------------------
def _bench_frame(width: int, height: int) -> bytes:
    import numpy as np

    from shared.codec import encode
    from shared.messages import RgbdFrame

    rng = np.random.default_rng(0)
    return encode(RgbdFrame(rig="bench", seq=1, stamp_ns=time.time_ns(), camera_id="0",
                            color=rng.integers(0, 255, (height, width, 3), dtype=np.uint8),
                            depth=rng.uniform(0.3, 2.0, (height, width)).astype(np.float32),
                            intrinsics=np.array([[500.0, 0, width / 2], [0, 500.0, height / 2], [0, 0, 1]]),
                            world_to_camera=np.eye(4)))


def bench_router(auth: str, endpoint: str, certs: str):
    """The benchmark's router session: plain TCP, or mutual TLS with the committed access control (the
    certificates in `certs`), shared memory off; listening on `endpoint` (host:port)."""
    import json

    import zenoh

    if auth == "tls":
        conf = acl.router_config("tls", (f"tls/{endpoint}",), certs)
    else:
        conf = {"mode": "router", "listen": {"endpoints": [f"tcp/{endpoint}"]},
                "scouting": {"multicast": {"enabled": False}}}
    conf.setdefault("transport", {})["shared_memory"] = {"enabled": False}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def bus_benchmark(auth: str, frames: int = 50, width: int = 640, height: int = 480, connect: str = "",
                  certs: str = "") -> dict:
    """One RgbdFrame of width×height (uint8 colour, float32 depth: 2.1 MB at 640×480) from a sim-identity
    client through a router to a fusion-identity client, shared memory off so that every byte crosses the
    links. auth "none": plain TCP; "tls": mutual TLS with the committed router configuration's access control.
    Without `connect`, a Python router session on loopback of its own; with `connect` (host:port), the router
    `d3f bus-bench --listen` runs elsewhere (its certificates in `certs`), so each frame crosses the link to it
    and back. Latency: one frame in flight at a time (median, p90, ms); throughput: `frames` frames back to
    back (MB/s of encoded frames)."""
    import contextlib
    import socket
    import tempfile

    import numpy as np
    import zenoh

    from shared.bus import open_session

    frame = _bench_frame(width, height)
    with contextlib.ExitStack() as stack:
        if connect:
            endpoint, tmp = connect, certs
        else:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            tmp = stack.enter_context(tempfile.TemporaryDirectory())
            if auth == "tls":
                security.make_certs(tmp, ["router", "sim", "fusion"])
            router = bench_router(auth, f"127.0.0.1:{port}", tmp)
            stack.callback(router.close)
            endpoint = f"localhost:{port}"
        proto = "tls" if auth == "tls" else "tcp"
        bus = BusConfig(mode="client", connect=[f"{proto}/{endpoint}"], connect_timeout_ms=5000,
                        shared_memory=False, auth="tls" if auth == "tls" else "none", tls_dir=tmp)
        pub_s = open_session(bus, "sim")
        stack.callback(pub_s.close)
        sub_s = open_session(bus, "fusion")
        stack.callback(sub_s.close)
        got = threading.Semaphore(0)
        sub_s.declare_subscriber(keys.rgbd("bench", "0"), lambda _s: got.release())
        # Blocking: back to back, a dropping publisher would measure its drops, not the link.
        pub = pub_s.declare_publisher(keys.rgbd("bench", "0"), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not got.acquire(timeout=0.1):  # until the subscription is known on the publisher's side
            pub.put(frame)
            if time.monotonic() > deadline:
                raise RuntimeError("bus-bench: the subscriber never received a frame")
        while got.acquire(timeout=0.3):
            pass
        lat = []
        for _ in range(frames):
            t0 = time.perf_counter()
            pub.put(frame)
            if not got.acquire(timeout=5):
                raise RuntimeError("bus-bench: a frame was lost")
            lat.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        for _ in range(frames):
            pub.put(frame)
        for _ in range(frames):
            if not got.acquire(timeout=10):
                raise RuntimeError("bus-bench: a frame was lost")
        elapsed = time.perf_counter() - t0
    lat_a = np.array(lat)
    return {"auth": auth, "frame_mb": len(frame) / 1e6, "latency_median_ms": float(np.median(lat_a)),
            "latency_p90_ms": float(np.percentile(lat_a, 90)), "throughput_mb_s": len(frame) * frames / elapsed / 1e6,
            "frames_s": frames / elapsed}


def _host_port(value: str, flag: str) -> tuple[str, int]:
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"{flag} {value!r}: expected HOST:PORT, e.g. 10.0.0.1:7450")
    return host, int(port)


def _bus_bench(args) -> int:
    import json

    if args.frames < 1:
        raise ValueError(f"--frames must be ≥ 1, got {args.frames}")
    if args.listen and args.connect:
        raise ValueError("--listen and --connect: one side each")
    if (args.listen or args.connect) and not args.certs:
        raise ValueError("--listen/--connect need --certs DIR (the same CA on both sides; --listen makes it)")
    if args.listen:  # the routers alone, until stdin closes or Ctrl-C
        host, port = _host_port(args.listen, "--listen")
        if not (Path(args.certs) / "ca.pem").exists():
            security.make_certs(args.certs, ["router", "sim", "fusion"], router_hosts=[host, "localhost"])
        routers = [bench_router("none", f"{host}:{port}", args.certs),
                   bench_router("tls", f"{host}:{port + 1}", args.certs)]
        print(f"bus-bench routers: plain TCP on tcp/{host}:{port}, mutual TLS + ACL on tls/{host}:{port + 1}",
              flush=True)
        try:
            sys.stdin.read()
        except KeyboardInterrupt:
            pass
        for r in routers:
            r.close()
        return 0
    where = "through a router on loopback"
    if args.connect:
        host, port = _host_port(args.connect, "--connect")
        rows = [bus_benchmark("none", args.frames, args.width, args.height, f"{host}:{port}", args.certs),
                bus_benchmark("tls", args.frames, args.width, args.height, f"{host}:{port + 1}", args.certs)]
        where = f"through the router at {host} (there and back)"
    else:
        rows = [bus_benchmark(a, args.frames, args.width, args.height) for a in ("none", "tls")]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"RgbdFrame {args.width}×{args.height} ({rows[0]['frame_mb']:.2f} MB) {where}, "
          f"shared memory off, {args.frames} frames")
    for r in rows:
        print(f"  {'mutual TLS + ACL' if r['auth'] == 'tls' else 'plain TCP':>16}: latency median "
              f"{r['latency_median_ms']:.2f} ms, p90 {r['latency_p90_ms']:.2f} ms; "
              f"{r['throughput_mb_s']:.0f} MB/s ({r['frames_s']:.0f} frames/s)")
    return 0


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """These commands alone: the namespace `run` takes."""
    p = argparse.ArgumentParser(prog="d3f")
    register(p.add_subparsers(dest="command", required=True))
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """`python -m shared.apps.operations health ...`: the same commands as `d3f health ...` without loading the
    rest of the command line (torch among it), for container health checks that run every few seconds."""
    args = parse(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except (ValueError, OSError) as exc:
        print(f"d3f {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

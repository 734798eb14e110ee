"""The bus secured with Zenoh's own mechanisms: a Python router session on loopback loads the router
configurations of deploy/zenoh/ (mutual TLS or user/password, access control by identity), certificates and
passwords are made by the test, and clients of every identity try what their identity must not do.

Every negative check has a positive control on the same keys (the permitted identity's message arrives), so
"nothing arrived" cannot come from a broken setup, and a fence (`Fences`): nothing arrived *yet* is not taken
for nothing will."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from shared import acl, keys, security

from shared.apps import operations
from shared.bus import Bus, open_session
from shared.codec import decode, encode
from shared.config import BusConfig, ConfigError
from shared.apps.manifests import manifests
from shared.messages import ArmCommand, ArmState, Heartbeat
from shared.node import Heartbeats
from tests.conftest import free_port, sim_rig_arm_limits, wait_for

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
RIG = "secrig"
IDENTITIES = list(acl.POLICY)
# The one check with no fence to send (a late joiner's query of the publishers' caches, see its test): how long
# a forged cached sample gets to show up after the real one.
SETTLE_S = 0.4


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    security.make_certs(d, ["router", *IDENTITIES])
    rogue = tmp_path_factory.mktemp("rogue")  # same names, another CA: what a stolen laptop could make
    security.make_certs(rogue, ["planner", "arm"])
    return d, rogue


def _router_config(auth: str, port: int, certs_dir: Path) -> zenoh.Config:
    """The committed router configuration, with this test's endpoint and credential paths."""
    conf = zenoh.Config.from_file(str(ZENOH_DIR / operations.ROUTER_FILES[auth]))
    proto = "tls" if auth == "tls" else "tcp"
    conf.insert_json5("listen/endpoints", json.dumps([f"{proto}/127.0.0.1:{port}"]))
    if auth == "tls":
        for k, name in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "router.pem"),
                        ("listen_private_key", "router-key.pem"), ("connect_certificate", "router.pem"),
                        ("connect_private_key", "router-key.pem")):
            conf.insert_json5(f"transport/link/tls/{k}", json.dumps(str(certs_dir / name)))
    else:
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(certs_dir / "users.txt")))
    return conf


@pytest.fixture(scope="module")
def router(certs):
    port = free_port()
    session = zenoh.open(_router_config("tls", port, certs[0]))
    yield port
    session.close()


def _bus_cfg(port: int, certs_dir: Path, timeout_ms: int = 5000, **kw) -> BusConfig:
    return BusConfig(mode="client", connect=[f"tls/localhost:{port}"], connect_timeout_ms=timeout_ms, auth="tls",
                     tls_dir=str(certs_dir), **kw)


class Sessions:
    """Client sessions by name, closed at the end. "arm#sub" is a second session of identity arm: a
    session delivers its own puts to its own subscribers without the router, so listeners get their own."""

    def __init__(self, port: int, certs_dir: Path):
        self.port, self.dir, self.open = port, certs_dir, {}

    def __call__(self, name: str) -> zenoh.Session:
        if name not in self.open:
            self.open[name] = open_session(_bus_cfg(self.port, self.dir), name.split("#")[0])
        return self.open[name]

    def close(self):
        for s in self.open.values():
            s.close()


@pytest.fixture
def clients(router, certs):
    s = Sessions(router, certs[0])
    yield s
    s.close()


def _collect(session: zenoh.Session, key_expr: str) -> list:
    got: list = []
    session.declare_subscriber(key_expr, lambda sample: got.append(sample.payload.to_bytes()))
    return got


def _command(kind="joint_position", source="planner", seq=1) -> bytes:
    q = np.array([0.0, 0.35, np.pi, -2.2, 0.0, -1.0, np.pi / 2]) if kind == "joint_position" else None
    return encode(ArmCommand(rig=RIG, seq=seq, stamp_ns=time.time_ns(), kind=kind, source=source, joint_positions=q))


def _state(seq=1, mode="sim") -> bytes:
    return encode(ArmState(rig=RIG, seq=seq, stamp_ns=time.time_ns(), arm_id="gen3", mode=mode,
                           joint_positions=np.zeros(7), joint_velocities=np.zeros(7), tcp_pose=np.eye(4)))


def _put_both_ways(session: zenoh.Session, key: str, payload: bytes) -> None:
    """A plain put and a put through a declared publisher (they take different paths in the router)."""
    session.put(key, payload)
    pub = session.declare_publisher(key)
    time.sleep(0.05)
    pub.put(payload)
    pub.undeclare()


def _arrived(got: list, payload: bytes, timeout_s: float = 5.0) -> bool:
    return wait_for(lambda: payload in got, timeout_s)


_FENCE_IDS = itertools.count()


def _alive_fence(clients: "Sessions", watcher: str, ident: str) -> None:
    """The liveliness fence: `ident` declares one of its own tokens (every identity may) and `watcher` waits to
    see it; the router took `ident`'s earlier declarations (tokens, queryables) before it. A token declared
    as the watcher subscribes may be missed (see the pool dispatch test): then another one is declared."""
    seen: list = []
    clients(watcher).liveliness().declare_subscriber(keys.alive(RIG, ident, "x").rsplit("/", 1)[0] + "/*",
                                                     lambda s: seen.append(str(s.key_expr)), history=True)
    for _ in range(10):
        token = keys.alive(RIG, ident, f"fence{next(_FENCE_IDS)}")
        clients(ident).liveliness().declare_token(token)
        if wait_for(lambda: token in seen, 1.0):
            return
    raise AssertionError(f"{watcher} never saw a token of {ident}: {seen}")


class Fences:
    """Order, not time, says when a forged sample would have arrived. Each sender puts on its own heartbeat
    key (every identity may, and every identity may read heartbeats) after its other puts; the router handles
    one link's messages in order and forwards them to a listener in order, so once a listener has a sender's
    fence, whatever of that sender's puts before it the router let through is there already. `ready()`
    first: the listeners' fence subscriptions, declared after their other subscriptions on the same
    sessions, have reached the router (so have the others), before anything is forged."""

    def __init__(self, clients: "Sessions", senders, listeners):
        self.clients, self.senders = clients, list(senders)
        self.got = {(s, l): _collect(clients(l), keys.heartbeat(RIG, s)) for s in self.senders for l in listeners}
        self._n = 0

    def _round(self, word: str, senders) -> None:
        self._n += 1
        mark = f"{word}-{self._n}".encode()
        todo = [(s, l) for (s, l) in self.got if s in senders]

        def through() -> bool:
            for s in senders:
                self.clients(s).put(keys.heartbeat(RIG, s), mark)
            return all(mark in self.got[k] for k in todo)

        assert wait_for(through, 10, poll_s=0.1), [k for k in todo if mark not in self.got[k]]

    def ready(self) -> None:
        self._round("probe", self.senders)

    def close(self, *senders: str) -> None:
        """After the forged puts of `senders` (default: every sender)."""
        self._round("fence", senders or self.senders)


# -- authentication ---------------------------------------------------------------------------------------
def test_a_client_without_a_valid_certificate_cannot_connect(router, certs):
    certs_dir, rogue = certs
    ca_only = zenoh.Config()
    ca_only.insert_json5("mode", '"client"')
    ca_only.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{router}"]))
    ca_only.insert_json5("connect/timeout_ms", "1000")
    ca_only.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs_dir / "ca.pem")))
    with pytest.raises(zenoh.ZError, match=rf"^Unable to connect to any of \[Single\(tls/localhost:{router}\)\]"):
        zenoh.open(ca_only)  # no client certificate at all
    # A certificate with the planner's name from another CA: the router does not trust it. The rogue client
    # trusts the real CA (so the failure is the router refusing it, not the client refusing the router).
    mixed = Path(rogue) / "mixed"
    mixed.mkdir(exist_ok=True)
    for name in ("planner.pem", "planner-key.pem"):
        (mixed / name).write_bytes((Path(rogue) / name).read_bytes())
        os.chmod(mixed / name, 0o600)
    (mixed / "ca.pem").write_bytes((certs_dir / "ca.pem").read_bytes())
    with pytest.raises(zenoh.ZError, match=rf"^Unable to connect to any of \[Single\(tls/localhost:{router}\)\]"):
        open_session(_bus_cfg(router, mixed, timeout_ms=1000), "planner")
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{router}"]))
    plain.insert_json5("connect/timeout_ms", "1000")
    with pytest.raises(zenoh.ZError, match=rf"^Unable to connect to any of \[Single\(tcp/127\.0\.0\.1:{router}\)\]"):
        zenoh.open(plain)  # no TLS at all
    good = open_session(_bus_cfg(router, certs_dir, timeout_ms=3000), "viewer")  # the control: a valid one does
    try:
        assert list(good.info.routers_zid())
    finally:
        good.close()


# -- access control -----------------------------------------------------------------------------------------
def test_the_extractor_cannot_command_the_arm_nor_fake_its_targets_or_state(clients):
    commands = _collect(clients("arm#sub"), keys.arm_command(RIG))
    hardware = _collect(clients("arm#sub"), keys.hardware_state(RIG))
    targets = _collect(clients("sim#sub"), keys.joint_target(RIG))
    arm_state = _collect(clients("planner#sub"), keys.arm_state(RIG))
    fences = Fences(clients, ["extractor"], ["arm#sub", "sim#sub", "planner#sub"])
    fences.ready()
    ex = clients("extractor")
    forged = {keys.arm_command(RIG): _command(source="extractor"), keys.joint_target(RIG): _command(source="ex-jt"),
              keys.hardware_state(RIG): _state(seq=666), keys.arm_state(RIG): _state(seq=667, mode="ready")}
    for key, payload in forged.items():
        _put_both_ways(ex, key, payload)
    fences.close()
    # Controls: the permitted identity of each key gets through.
    ok_cmd, ok_jt, ok_hw, ok_state = _command(seq=2), _command(source="arm", seq=3), _state(seq=4), _state(seq=5)
    clients("planner").put(keys.arm_command(RIG), ok_cmd)
    clients("arm").put(keys.joint_target(RIG), ok_jt)
    clients("sim").put(keys.hardware_state(RIG), ok_hw)
    clients("arm").put(keys.arm_state(RIG), ok_state)
    assert _arrived(commands, ok_cmd) and _arrived(targets, ok_jt) and _arrived(hardware, ok_hw)
    assert _arrived(arm_state, ok_state)
    assert forged[keys.arm_command(RIG)] not in commands
    assert forged[keys.joint_target(RIG)] not in targets
    assert forged[keys.hardware_state(RIG)] not in hardware
    assert forged[keys.arm_state(RIG)] not in arm_state


def test_only_the_planner_may_command_the_arm(clients):
    commands = _collect(clients("arm#sub"), keys.arm_command(RIG))
    others = [i for i in IDENTITIES if i != "planner"]
    fences = Fences(clients, others, ["arm#sub"])
    fences.ready()
    sent = {}
    for seq, ident in enumerate(others, start=10):
        sent[ident] = _command(source=ident, seq=seq)
        _put_both_ways(clients(ident), keys.arm_command(RIG), sent[ident])
    fences.close()
    control = _command(source="planner", seq=99)
    pub = clients("planner").declare_publisher(keys.arm_command(RIG))  # the way the planner really sends
    assert wait_for(lambda: (pub.put(control), control in commands)[1], 5, poll_s=0.1)
    leaked = [ident for ident, payload in sent.items() if payload in commands]
    assert leaked == []


def test_the_estop_key_is_open_to_every_identity(clients):
    got = _collect(clients("arm#sub"), keys.arm_estop(RIG))
    Fences(clients, IDENTITIES, ["arm#sub"]).ready()  # the router has the subscription before the one-off puts
    sent = {ident: _command(kind="estop", source=ident, seq=i) for i, ident in enumerate(IDENTITIES, start=1)}
    for ident, payload in sent.items():
        clients(ident).put(keys.arm_estop(RIG), payload)
    assert wait_for(lambda: all(p in got for p in sent.values()), 8), \
        [i for i, p in sent.items() if p not in got]


def test_the_arm_takes_nothing_but_estops_on_the_estop_key():
    """The e-stop key is open to all, so the arm refuses every other kind there (and reports it)."""
    from shared.pipeline.arm import ArmService

    class Stub:
        def __init__(self):
            self.handled, self.errors = [], []
            self.bus = type("B", (), {"report_error": lambda _s, key, msg: self.errors.append(msg)})()

        def _on_command(self, key, cmd):
            self.handled.append(cmd.kind)

    stub = Stub()
    key = keys.arm_estop(RIG)
    for kind in ("stop", "joint_position", "gripper", "estop"):
        ArmService._on_estop_request(stub, key, decode(_command(kind=kind, source="anyone")))
    assert stub.handled == ["estop"]
    assert len(stub.errors) == 3 and all("only estop" in e for e in stub.errors)


def test_readers_read_but_cannot_write(clients):
    viewer_sees = _collect(clients("viewer#sub"), f"d3f/{RIG}/**")
    recorder_sees = _collect(clients("recorder#sub"), f"d3f/{RIG}/**")
    fusion_in = _collect(clients("fusion#sub"), keys.all_rgbd(RIG))
    fences = Fences(clients, ["viewer", "recorder"], ["fusion#sub"])
    fences.ready()
    frame_like = b"\x00frame"
    for ident in ("viewer", "recorder"):
        _put_both_ways(clients(ident), keys.rgbd(RIG, "0"), frame_like + ident.encode())
    fences.close()
    real = b"\x00frame-from-sim"
    clients("sim").put(keys.rgbd(RIG, "0"), real)
    assert _arrived(fusion_in, real) and _arrived(viewer_sees, real) and _arrived(recorder_sees, real)
    assert [p for p in fusion_in if p != real] == []
    # The dispatcher reads the camera keys and writes features; not the other way round. The extractor (a
    # pool worker: jobs in, replies out) does neither.
    disp_in = _collect(clients("dispatcher#sub"), keys.all_rgbd(RIG))
    ex_in = _collect(clients("extractor#sub"), keys.all_rgbd(RIG))
    feats = _collect(clients("fusion#sub"), keys.all_features(RIG))
    # The extractor's listener fences on the sim (whose frame it must not get), the others on the forgers.
    fences = Fences(clients, ["dispatcher"], ["dispatcher#sub"])
    to_fusion = Fences(clients, ["extractor"], ["fusion#sub"])
    from_sim = Fences(clients, ["sim"], ["extractor#sub"])
    for f in (fences, to_fusion, from_sim):
        f.ready()
    clients("sim").put(keys.rgbd(RIG, "1"), real + b"1")
    clients("dispatcher").put(keys.features(RIG, "1"), b"feat")
    clients("dispatcher").put(keys.rgbd(RIG, "1"), b"not-a-camera")
    _put_both_ways(clients("extractor"), keys.features(RIG, "1"), b"feat-from-a-worker")
    for f in (fences, to_fusion, from_sim):
        f.close()
    assert _arrived(disp_in, real + b"1") and _arrived(feats, b"feat")
    assert b"not-a-camera" not in disp_in
    assert ex_in == [] and b"feat-from-a-worker" not in feats


def test_the_pool_dispatch_works_through_the_router(clients):
    """Workers announce themselves with liveliness tokens and take jobs as queries: the dispatcher sees the
    token and gets its reply; a viewer cannot pose as a worker."""
    ex, disp = clients("extractor"), clients("dispatcher")
    joined: list = []
    disp.liveliness().declare_subscriber(keys.all_workers(RIG, "features"), lambda s: joined.append(str(s.key_expr)),
                                         history=True)
    # A token declared in the very instant the watcher's two sessions opened is missed about once in eight
    # runs through the ACL router (neither the history nor the live path delivers it); the dispatcher is
    # up well before its workers in a deployment, so here the watcher first sees a probe token of the
    # extractor's (declared again until it does).
    probe = keys.worker_token(RIG, "features", "probe")
    for _ in range(10):
        token = ex.liveliness().declare_token(probe)
        if wait_for(lambda: probe in joined, 1.0):
            break
        token.undeclare()
    assert probe in joined, joined
    ex.liveliness().declare_token(keys.worker_token(RIG, "features", "w1"))
    clients("viewer").liveliness().declare_token(keys.worker_token(RIG, "features", "fake"))
    ex.declare_queryable("d3f/secrig/jobs/features/w1", lambda q: q.reply(q.key_expr, b"features-of-" + q.payload.to_bytes()))
    assert wait_for(lambda: keys.worker_token(RIG, "features", "w1") in joined, 5)
    replies = []
    assert wait_for(lambda: (replies.extend(r.ok.payload.to_bytes() for r in disp.get(
        "d3f/secrig/jobs/features/w1", payload=b"frame", timeout=1.0) if r.ok), bool(replies))[1], 6, poll_s=0.2)
    assert replies[0] == b"features-of-frame"
    _alive_fence(clients, "dispatcher", "viewer")  # after the viewer's forged worker token
    assert keys.worker_token(RIG, "features", "fake") not in joined
    # The recorder answers queries on d3f/**, but never a job: no forged results for the dispatcher.
    clients("recorder").declare_queryable("d3f/secrig/jobs/features/w2", lambda q: q.reply(q.key_expr, b"forged"))
    clients("extractor#2").declare_queryable("d3f/secrig/jobs/features/w2", lambda q: q.reply(q.key_expr, b"real"))
    _alive_fence(clients, "dispatcher", "recorder")  # the router has the recorder's queryable, if it took it
    got = []
    assert wait_for(lambda: (got.extend(r.ok.payload.to_bytes() for r in disp.get(
        "d3f/secrig/jobs/features/w2", target=zenoh.QueryTarget.ALL, timeout=1.0) if r.ok), b"real" in got)[1], 6,
        poll_s=0.2)
    assert b"forged" not in got


def test_a_replay_of_the_attack_scripts_through_the_router_moves_nothing(clients):
    """What a script on the network does to the arm (see test_sim_arm_services), replayed with every
    identity but the permitted ones: recorded commands byte for byte, forged hardware states, made-up joint
    targets, stops and e-stops with forged kinds on the command key. The stand-ins for the arm and the sim see
    nothing of it."""
    arm_cmd = _collect(clients("arm#sub"), keys.arm_command(RIG))
    arm_hw = _collect(clients("arm#sub"), keys.hardware_state(RIG))
    sim_jt = _collect(clients("sim#sub"), keys.joint_target(RIG))
    viewer = _collect(clients("viewer#sub"), f"d3f/{RIG}/arm/**")
    attackers = ("viewer", "recorder", "extractor", "dispatcher", "fusion", "tracker", "operator", "camera")
    fences = Fences(clients, attackers, ["arm#sub", "sim#sub"])
    fences.ready()
    recorded = [_command(seq=s) for s in (1, 2)]  # the planner's real commands, as the viewer records them
    for p in recorded:
        clients("planner").put(keys.arm_command(RIG), p)
    assert wait_for(lambda: all(p in viewer for p in recorded) and all(p in arm_cmd for p in recorded), 5)
    arm_cmd.clear()
    attacks = {
        keys.arm_command(RIG): recorded + [_command(kind="stop", source="attacker", seq=7),
                                           _command(kind="estop", source="attacker", seq=8)],
        keys.hardware_state(RIG): [_state(seq=10**12 + k) for k in range(3)],
        keys.joint_target(RIG): [_command(source="attacker", seq=20 + k) for k in range(3)],
    }
    for ident in attackers:
        for key, payloads in attacks.items():
            for p in payloads:
                _put_both_ways(clients(ident), key, p)
    fences.close()
    control = _command(seq=100)
    clients("planner").put(keys.arm_command(RIG), control)
    assert _arrived(arm_cmd, control)
    assert arm_cmd == [control] and arm_hw == [] and sim_jt == []


def test_heartbeats_are_bound_to_their_service_and_d3f_health_reads_them(router, certs):
    certs_dir = certs[0]
    cfg = _bus_cfg(router, certs_dir)
    forger = Bus(cfg, RIG, "extractor")
    fake = Heartbeats(forger, "extractor", period_s=0.1)
    forged_pub = forger.session.declare_publisher(keys.heartbeat(RIG, "sim"))
    stop = threading.Event()

    def forge():  # an extractor claiming to be a healthy sim
        while not stop.wait(0.1):
            forged_pub.put(encode(Heartbeat(rig=RIG, seq=1, stamp_ns=time.time_ns(), service="sim", status="ok")))

    t = threading.Thread(target=forge, daemon=True)
    t.start()
    try:
        ok, what = operations.check_health("sim", RIG, cfg, timeout_s=1.5)
        assert not ok and "no heartbeat" in what
        assert operations.check_health("extractor", RIG, cfg, timeout_s=5)[0]
        sim_bus = Bus(cfg, RIG, "sim")
        beats = Heartbeats(sim_bus, "sim", period_s=0.1, status=lambda: ("error", "camera 2 lost"))
        try:
            ok, what = operations.check_health("sim", RIG, cfg, timeout_s=2)
            assert not ok and "error" in what and "camera 2 lost" in what
        finally:
            beats.stop()
            sim_bus.close()
        from shared.cli import main as cli_main

        argv = ["health", "extractor", "--rig", RIG, "--timeout", "5", "--set", "bus.mode=client",
                "--set", f'bus.connect=["tls/localhost:{router}"]', "--set", "bus.auth=tls",
                "--set", f"bus.tls_dir={certs_dir}"]
        assert cli_main(argv) == 0
        assert cli_main(argv[:1] + ["fusion"] + argv[2:4] + ["--timeout", "1"] + argv[6:]) == 1
    finally:
        stop.set()
        t.join()
        fake.stop()
        forger.close()


def test_d3f_health_gives_up_on_a_router_that_is_not_there(certs):
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=r"^cannot reach the bus: Unable to connect to any of "):
        operations.check_health("sim", RIG, _bus_cfg(free_port(), certs[0]), timeout_s=1.0)
    assert time.monotonic() - t0 < 5


# -- user/password, the simpler alternative ----------------------------------------------------------------
def test_usrpwd_authenticates_and_the_same_policy_applies(tmp_path):
    operations.write_passwords(tmp_path, IDENTITIES)
    assert stat.S_IMODE((tmp_path / "users.txt").stat().st_mode) == 0o600
    port = free_port()
    router = zenoh.open(_router_config("usrpwd", port, tmp_path))

    def client(ident, password_file=None, timeout_ms=5000):
        cfg = BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_ms=timeout_ms,
                        auth="usrpwd", password_file=str(password_file or tmp_path / f"{ident}.password"))
        return open_session(cfg, ident)

    sessions = []
    try:
        wrong = tmp_path / "wrong.password"
        wrong.write_text("not-the-password\n")
        wrong.chmod(0o600)
        with pytest.raises(zenoh.ZError, match=r"^Unable to connect to any of \[Single\(tcp/127\.0\.0\.1:\d+\)\]"):
            client("planner", wrong, timeout_ms=1000)
        arm, planner, ex = client("arm"), client("planner"), client("extractor")
        sessions += [arm, planner, ex]
        got = _collect(arm, keys.arm_command(RIG))
        fences = Fences({"arm": arm, "extractor": ex}.__getitem__, ["extractor"], ["arm"])
        fences.ready()
        _put_both_ways(ex, keys.arm_command(RIG), _command(source="extractor"))
        fences.close()
        control = _command(seq=5)
        planner.put(keys.arm_command(RIG), control)
        assert _arrived(got, control)
        assert got == [control]
    finally:
        for s in sessions:
            s.close()
        router.close()


# -- router restart -----------------------------------------------------------------------------------------
def test_clients_reconnect_after_the_router_restarts_and_subscriptions_resume(certs):
    certs_dir = certs[0]
    port = free_port()
    router = zenoh.open(_router_config("tls", port, certs_dir))
    cfg = _bus_cfg(port, certs_dir, timeout_ms=-1)
    arm, planner = open_session(cfg, "arm"), open_session(cfg, "planner")
    try:
        got = _collect(arm, keys.arm_command(RIG))
        pub = planner.declare_publisher(keys.arm_command(RIG))
        first = _command(seq=1)
        assert wait_for(lambda: (pub.put(first), first in got)[1], 5, poll_s=0.1)
        router.close()
        assert wait_for(lambda: not list(arm.info.routers_zid()), 5)
        router = zenoh.open(_router_config("tls", port, certs_dir))
        after = _command(seq=2)
        # Same sessions, same subscriber, same publisher: nothing is re-declared by the test.
        assert wait_for(lambda: (pub.put(after), after in got)[1], 15, poll_s=0.2)
    finally:
        arm.close()
        planner.close()
        router.close()


# -- configuration ------------------------------------------------------------------------------------------
def test_bus_config_refuses_insecure_or_broken_security_settings(tmp_path, certs, monkeypatch):
    certs_dir = certs[0]
    with pytest.raises(ConfigError, match="mode 'client'"):
        BusConfig(mode="peer", auth="tls", tls_dir=str(certs_dir)).validate()
    with pytest.raises(ConfigError, match="tls/"):
        BusConfig(mode="client", connect=["tcp/router:7447"], auth="tls", tls_dir=str(certs_dir)).validate()
    with pytest.raises(ConfigError, match="tls_dir"):
        BusConfig(mode="client", connect=["tls/router:7447"], auth="tls").validate()
    with pytest.raises(ConfigError, match="bus.auth"):
        BusConfig(auth="kerberos").validate()
    loose = tmp_path / "loose"
    security.make_certs(loose, ["planner"])
    os.chmod(loose / "planner-key.pem", 0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        open_session(_bus_cfg(free_port(), loose), "planner")
    with pytest.raises(ConfigError, match="certificate of 'tracker'"):
        open_session(_bus_cfg(free_port(), loose), "tracker")
    monkeypatch.delenv("D3F_ZENOH_PASSWORD", raising=False)
    with pytest.raises(ConfigError, match="no password"):
        open_session(BusConfig(mode="client", connect=["tcp/127.0.0.1:1"], auth="usrpwd"), "planner")
    # A zenoh_config_file decides the topology; it is checked the same way.
    with pytest.raises(ConfigError, match="tls/"):
        from shared.bus import zenoh_config

        zenoh_config(BusConfig(zenoh_config_file=str(ZENOH_DIR / "client-usrpwd.json5"), auth="tls",
                               tls_dir=str(certs_dir)), "planner")
    conf = zenoh_config(BusConfig(zenoh_config_file=str(ZENOH_DIR / "client-tls.json5"), auth="tls",
                                  tls_dir=str(certs_dir)), "planner")
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == str(certs_dir / "planner.pem")
    assert json.loads(conf.get_json("connect/timeout_ms")) == -1


def test_client_configs_wait_for_the_router_and_routers_deny_by_default():
    for f in sorted(ZENOH_DIR.glob("client-*.json5")):
        conf = zenoh.Config.from_file(str(f))
        assert json.loads(conf.get_json("mode")) == "client", f
        assert json.loads(conf.get_json("connect/timeout_ms")) == -1, f
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, f
    for name in operations.ROUTER_FILES.values():
        conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
        ac = json.loads(conf.get_json("access_control"))
        assert ac["enabled"] is True and ac["default_permission"] == "deny"
        denies = [r for r in ac["rules"] if r["permission"] != "allow"]
        assert denies and all(r["id"].endswith("-no-jobs") for r in denies)


def test_committed_router_configs_are_the_policy_rendered():
    for name, text in operations.router_files().items():
        assert (ZENOH_DIR / name).read_text() == text, f"{name} is stale: run `d3f zenoh-config`"


def _sample_key(template: str) -> str:
    return template.replace("{rig}", RIG).replace("{camera}", "0").replace("{arm_id}", "gen3")


def _allowed(key: str, exprs) -> bool:
    k = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(e).includes(k) for e in exprs)


# Which grant a manifest port's kind needs (liveliness watching is open to every identity: no grant).
GRANT_OF_KIND = {"put": "publish", "subscribe": "read", "token": "tokens", "query": "ask", "replies": "ask",
                 "queryable": "answer", "reply": "answer", "liveliness": None}
GRANT_FIELDS = ("publish", "read", "ask", "answer", "tokens")


def _includes(outer: str, inner: str) -> bool:
    return zenoh.KeyExpr(outer).includes(zenoh.KeyExpr(inner))


def _declared(m) -> dict:
    """A manifest's key expressions (any rig) by the grant each needs."""
    from shared.apps.manifests import key_pattern

    out = {f: set() for f in GRANT_FIELDS}
    for port in m.inputs + m.outputs:
        field = GRANT_OF_KIND[port.kind]
        if field is not None:
            out[field].add(key_pattern(port.key, "*"))
    return out


def _grant_mismatch(name: str, m, g: acl.Grant) -> list[str]:
    """What the grant lacks for the manifest, and what it allows beyond it (each expression of one side must
    be included in one of the other's), leaving out what access_control gives every identity anyway."""
    declared = _declared(m)
    automatic = {"publish": {f"d3f/*/health/{name}/heartbeat", f"d3f/*/errors/{name}/error", *acl.COMMON.publish},
                 "read": set(acl.COMMON.read), "tokens": {f"d3f/*/alive/{name}/*"}}
    problems = []
    for field in GRANT_FIELDS:
        granted = set(getattr(g, field))
        auto = automatic.get(field, set())
        for ke in sorted(declared[field]):
            if not any(_includes(a, ke) for a in auto | granted):
                problems.append(f"{name}: manifest needs {field} {ke}, not granted")
        for ke in sorted(granted):
            if not any(_includes(d, ke) for d in declared[field]):
                problems.append(f"{name}: grant {field} {ke} is beyond its manifest")
    for field, own in (("publish", f"d3f/*/health/{name}/heartbeat"), ("tokens", f"d3f/*/alive/{name}/*")):
        if own not in declared[field]:
            problems.append(f"{name}: manifest omits its own {field} {own}")
    return problems


def test_every_grant_is_exactly_what_the_manifest_declares():
    """Each service's grant covers every key its manifest declares, by the kind of each port (put, token,
    query, reply, subscribe, queryable, replies), and nothing beyond: a service added without a grant, a
    port without one, or a grant kept after its port went all fail here."""
    found = manifests()
    problems = []
    for name, m in found.items():
        if name == "router":  # the router is the one enforcing the policy, not a subject of it
            continue
        if name not in acl.POLICY:
            problems.append(f"{name}: no access-control grant in shared/acl.py")
            continue
        problems += _grant_mismatch(name, m, acl.POLICY[name])
    assert problems == [], "\n".join(problems)
    assert set(acl.POLICY) - set(found) == set(acl.NOT_SERVICES), "identities that are neither services nor listed"


def test_the_grant_check_bites():
    """The comparison itself: a grant broader than the manifest, and one that misses a port, are reported."""
    m = manifests()["tracker"]
    g = acl.POLICY["tracker"]
    assert _grant_mismatch("tracker", m, g) == []
    wider = dataclasses.replace(g, read=g.read + (acl.MASKS,))
    assert _grant_mismatch("tracker", m, wider) == [f"tracker: grant read {acl.MASKS} is beyond its manifest"]
    narrower = dataclasses.replace(g, read=(acl.CAMERA,))
    assert sorted(_grant_mismatch("tracker", m, narrower)) == sorted(
        f"tracker: manifest needs read {k}, not granted" for k in (acl.KEYPOINTS, acl.FEATURES))
    # A broader expression than declared is extra too, though it intersects what is declared.
    planner = acl.POLICY["planner"]
    broad = dataclasses.replace(planner, publish=(acl.ARM_COMMAND, "d3f/*/planner/main/*"))
    assert "planner: grant publish d3f/*/planner/main/* is beyond its manifest" in \
        _grant_mismatch("planner", manifests()["planner"], broad)


def test_the_policy_invariants():
    """The rules that matter, read off the table itself."""
    def who(attr, key):
        return sorted(i for i, g in acl.POLICY.items() if _allowed(key, getattr(g, attr)))

    assert who("publish", keys.arm_command(RIG)) == ["planner"]
    assert who("publish", keys.joint_target(RIG)) == ["arm"]
    assert who("publish", keys.arm_state(RIG)) == ["arm"]
    assert who("publish", keys.hardware_state(RIG)) == ["sim"]
    assert who("publish", keys.rgbd(RIG, "0")) == ["camera", "sim"]
    for reader in ("viewer", "recorder", "operator"):
        assert acl.POLICY[reader].publish == () and acl.POLICY[reader].tokens == ()
    assert _allowed(keys.arm_estop(RIG), acl.COMMON.publish)
    assert not _allowed(keys.arm_command(RIG), acl.COMMON.publish)


def test_d3f_certs_makes_a_ca_and_private_keys(tmp_path):
    from shared.cli import main as cli_main

    assert cli_main(["certs", "--out", str(tmp_path), "--services", "planner,arm", "--hosts",
                     "router,robot-host,10.0.0.5", "--passwords"]) == 0
    for ident in ("router", "planner", "arm"):
        assert security.common_name(tmp_path / f"{ident}.pem") == ident
        assert stat.S_IMODE((tmp_path / f"{ident}-key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "ca-key.pem").stat().st_mode) == 0o600
    from cryptography import x509

    san = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert "robot-host" in san.get_values_for_type(x509.DNSName)
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.5"]
    users = (tmp_path / "users.txt").read_text().split()
    assert sorted(u.split(":")[0] for u in users) == ["arm", "planner"]
    assert len({u.split(":")[1] for u in users}) == 2  # one random password each
    with pytest.raises(ValueError, match=r"^identity '\.\./escape' must be 1-63 letters"):
        security.make_certs(tmp_path, ["../escape"])


def test_no_credentials_in_code_and_the_kortex_backend_has_no_default(monkeypatch):
    import re

    from shared.drivers import kortex

    monkeypatch.delenv(kortex.USERNAME_ENV, raising=False)
    monkeypatch.delenv(kortex.PASSWORD_ENV, raising=False)
    with pytest.raises(kortex.KortexCredentialsError, match="no default"):
        kortex.load_credentials()
    pattern = re.compile(r"""(password|passwd|secret)\w*\s*[:=]\s*["'][^"'\s]{3,}["']""", re.I)
    files = [*ROOT.glob("shared/**/*.py"), *ROOT.glob("services/**/*"), *ROOT.glob("deploy/**/*"),
             ROOT / "docker-compose.yml"]
    assert pattern.search('password: "hunter2"') and pattern.search("kortex_password = 'admin'")  # it would see one
    env_name = re.compile(r"""["'][A-Z][A-Z0-9_]+["']$""")  # the name of a variable holding one is fine
    hits = [f"{p.relative_to(ROOT)}: {m.group(0)}" for p in files if p.is_file()
            for m in pattern.finditer(p.read_text(errors="ignore")) if not env_name.search(m.group(0))]
    assert hits == []
    assert "admin" not in Path(kortex.__file__).read_text().lower().replace("administrator", "")


def test_d3f_certs_on_a_host_without_the_ca_key_keeps_what_it_was_given(tmp_path):
    """A host gets its certificates and the CA certificate, never the CA key: making certificates there
    changes nothing (compose's certs service runs on every start) and refuses to invent a second CA."""
    security.make_certs(tmp_path, ["router", "extractor"])
    (tmp_path / "ca-key.pem").unlink()
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    security.make_certs(tmp_path, ["router", "extractor"])
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    with pytest.raises(ValueError, match="not the CA key"):
        security.make_certs(tmp_path, ["planner"])


def test_d3f_estop_from_the_operator_identity_is_confirmed_by_the_arm(clients, router, certs):
    """`d3f estop` puts on the e-stop key until the arm's state says engaged. The stand-in arm answers an
    e-stop request with an engaged ArmState, as the arm service does."""
    arm = clients("arm")
    requests: list = []
    pub = arm.declare_publisher(keys.arm_state(RIG))

    def on_request(sample):
        cmd = decode(sample.payload.to_bytes())
        requests.append(cmd)
        if cmd.kind == "estop":
            pub.put(encode(ArmState(rig=RIG, seq=1, stamp_ns=time.time_ns(), arm_id="gen3", mode="estop", estop=True,
                                    joint_positions=np.zeros(7), joint_velocities=np.zeros(7),
                                    tcp_pose=np.eye(4))))

    cfg = _bus_cfg(router, certs[0])
    ok, what = operations.send_estop(RIG, "gen3", cfg, "operator", timeout_s=1.0)
    assert not ok and "no confirmation" in what  # nobody listening yet
    arm.declare_subscriber(keys.arm_estop(RIG), on_request)
    ok, what = operations.send_estop(RIG, "gen3", cfg, "operator", reason="test bench", timeout_s=8.0)
    assert ok, what
    assert requests and requests[-1].kind == "estop" and requests[-1].source.startswith("operator@")
    assert "test bench" in requests[-1].source


def test_late_joiners_get_the_latched_value_only_from_its_publisher(router, certs, tmp_path):
    """Latched values (goal, loop status: Zenoh advanced publishers with a cache, `Bus.publish_latched`)
    travel through the router under `<key>/@adv/...`: a planner that starts after the sim gets the sim's
    goal; an extractor posing as a goal publisher with a cache of its own reaches no one. The sessions use
    the committed client configuration (deploy/zenoh/client-tls.json5, which enables timestamping)."""
    import zenoh.ext

    client_file = tmp_path / "client.json5"
    client_file.write_text((ZENOH_DIR / "client-tls.json5").read_text().replace("tls/router:7447",
                                                                                 f"tls/localhost:{router}"))

    def session(ident):
        return open_session(BusConfig(zenoh_config_file=str(client_file), auth="tls", tls_dir=str(certs[0])), ident)

    goal = keys.goal(RIG)
    opened = [session("sim"), session("extractor")]
    sim, ex = opened
    try:
        pub = zenoh.ext.declare_advanced_publisher(sim, goal, cache=zenoh.ext.CacheConfig(max_samples=1),
                                                   publisher_detection=True)
        forger = zenoh.ext.declare_advanced_publisher(ex, goal, cache=zenoh.ext.CacheConfig(max_samples=1),
                                                      publisher_detection=True)
        pub.put(b"the-goal")
        forger.put(b"forged-goal")
        named = {"sim": sim, "extractor": ex}.__getitem__
        _alive_fence(named, "extractor", "sim")  # both caches and their tokens are as far as the router lets
        _alive_fence(named, "sim", "extractor")  # them before the planner joins
        got: list = []
        planner = session("planner")
        opened.append(planner)
        zenoh.ext.declare_advanced_subscriber(planner, goal, lambda s: got.append(s.payload.to_bytes()),
                                              history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
        assert wait_for(lambda: b"the-goal" in got, 5), got
        time.sleep(SETTLE_S)
        assert got == [b"the-goal"]
    finally:
        for s in opened:
            s.close()


def test_the_real_sim_and_arm_services_behind_the_secured_router(router, certs, tmp_path):
    """The sim and arm services run as clients with their own certificates under the committed policy: the
    planner's joint goal is executed, the extractor's is not, and an operator's bus e-stop engages."""
    from services.arm.service import run as run_arm
    from shared.sim.service_config import SimServiceConfig
    from services.sim.service import run as run_sim
    from shared.messages import ErrorReport
    from shared.pipeline.arm import ArmServiceConfig

    cfg = _bus_cfg(router, certs[0], timeout_ms=-1)
    watcher = Bus(cfg, RIG, "viewer")
    states, hardware, errors = [], [], []
    watcher.subscribe(keys.arm_state(RIG), lambda k, m: states.append(m), expected=ArmState)
    watcher.subscribe(keys.hardware_state(RIG), lambda k, m: hardware.append(m), expected=ArmState)
    watcher.subscribe(keys.all_errors(RIG), lambda k, m: errors.append(m), expected=ErrorReport)
    stop = threading.Event()
    threads = [threading.Thread(target=run_sim, daemon=True, args=(SimServiceConfig(
                   rig=RIG, task="push", seed=1, camera_rate_hz=0, bus=cfg), stop)),
               threading.Thread(target=run_arm, daemon=True, args=(ArmServiceConfig(
                   rig=RIG, speed_scale=1.0, bus=cfg, operator_socket=str(tmp_path / "arm.sock"),
                   limits=sim_rig_arm_limits()), stop))]
    for t in threads:
        t.start()
    planner, ex = Bus(cfg, RIG, "planner"), Bus(cfg, RIG, "extractor")
    try:
        assert wait_for(lambda: len(hardware) > 5 and len(states) > 5 and states[-1].mode == "ready", 40), \
            [e.message for e in errors]
        q0 = hardware[-1].joint_positions.copy()

        def goal(bus, source, dq):
            target = q0.copy()
            target[0] += dq
            bus.publish(keys.arm_command(RIG), ArmCommand(rig=RIG, seq=1, stamp_ns=time.time_ns(),
                                                          kind="joint_position", source=source,
                                                          joint_positions=target))
            return target

        for _ in range(3):
            goal(ex, "extractor", -0.4)
            time.sleep(0.1)
        time.sleep(1.0)
        assert np.abs(hardware[-1].joint_positions - q0).max() < 2e-3 and states[-1].commands_executed == 0
        target = goal(planner, "planner", 0.3)
        assert wait_for(lambda: np.abs(hardware[-1].joint_positions - target).max() < 0.01, 20), \
            [e.message for e in errors]
        # The count goes up once the motion has returned: a state or two after the joints got there.
        assert wait_for(lambda: states[-1].commands_executed == 1, 5), states[-1]
        ok, what = operations.send_estop(RIG, "gen3", cfg, "operator", reason="bench", timeout_s=10)
        assert ok, what
        assert wait_for(lambda: states[-1].estop, 5)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        for b in (planner, ex, watcher):
            b.close()
    assert not any(t.is_alive() for t in threads)


def test_bus_bench_measures_both_links(capsys):
    assert operations.main(["bus-bench", "--frames", "3", "--width", "64", "--height", "48", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["auth"] for r in rows] == ["none", "tls"]
    for r in rows:
        assert r["frame_mb"] > 64 * 48 * 7 / 1e6  # colour + float32 depth, encoded
        assert 0 < r["latency_median_ms"] <= r["latency_p90_ms"] and r["throughput_mb_s"] > 0

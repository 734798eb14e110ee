"""Zenoh helpers: sessions from config, typed publish/subscribe, latest-wins readers, liveliness.

Decoding happens here so a malformed sample never reaches service code: it is logged and reported on the
service's errors key, and the subscriber keeps running.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import threading
import time
from typing import Callable

import zenoh
import zenoh.ext

from shared import keys, security
from shared.codec import decode, encode
from shared.config import BusConfig, ConfigError, check_secured_endpoints
from shared.messages import ErrorReport, FeatureMap, InstanceMasks, Message, MessageError, RgbdFrame

SENSOR_STREAMS = (RgbdFrame, FeatureMap, InstanceMasks)
PASSWORD_ENV = "D3F_ZENOH_PASSWORD"

log = logging.getLogger(__name__)


def zenoh_config(cfg: BusConfig, identity: str = "") -> zenoh.Config:
    cfg.validate()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    if cfg.mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    conf.insert_json5("connect/timeout_ms", json.dumps(int(cfg.connect_timeout_ms)))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(cfg.shared_memory)))
    # Late-joiner caches (advanced publishers) need timestamped samples.
    conf.insert_json5("timestamping/enabled", "true")
    return _secured(conf, cfg, identity)


def _secured(conf: zenoh.Config, cfg: BusConfig, identity: str) -> zenoh.Config:
    """The session configuration of `cfg` (see BusConfig): `conf` from the bus fields, or the
    zenoh_config_file instead, with the credentials of `cfg.identity` or else `identity` (the service's name)
    when `cfg.auth` asks for them."""
    if cfg.zenoh_config_file:
        try:
            conf = zenoh.Config.from_file(cfg.zenoh_config_file)
        except Exception as exc:  # zenoh names the bad key or the syntax error
            raise ConfigError(f"bus.zenoh_config_file {cfg.zenoh_config_file}: {exc}") from None
    if cfg.auth != "none":
        _add_credentials(conf, cfg, cfg.identity or identity)
    return conf


def _add_credentials(conf: zenoh.Config, cfg: BusConfig, identity: str) -> None:
    if not identity:
        raise ConfigError(f"bus.auth {cfg.auth!r} needs an identity: set bus.identity")
    if cfg.zenoh_config_file:  # the file decided the topology: check it the same way
        check_secured_endpoints(cfg.auth, json.loads(conf.get_json("mode")),
                                json.loads(conf.get_json("connect/endpoints")))
    try:
        if cfg.auth == "tls":
            ca = security.ca_path(cfg.tls_dir)
            cert, key = security.cert_path(cfg.tls_dir, identity), security.key_path(cfg.tls_dir, identity)
            for path, what in ((ca, "CA certificate"), (cert, f"certificate of {identity!r}")):
                if not path.is_file():
                    raise ConfigError(f"bus.tls_dir: {what} {path} does not exist (make them with `d3f certs`)")
                # Refused here with the reason: the router would refuse it with nothing but a connect timeout.
                if problem := security.certificate_problem(path):
                    raise ConfigError(f"bus.tls_dir: {what} {problem} (renew it with `d3f certs` where the CA "
                                      f"key is kept)")
            security.check_private_file(key, f"private key of {identity!r}")
            tls = {"root_ca_certificate": str(ca), "connect_certificate": str(cert), "connect_private_key": str(key),
                   # Without enable_mtls on the client too, its certificate is silently not sent.
                   "enable_mtls": True, "verify_name_on_connect": True}
            for k, v in tls.items():
                conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
        else:
            if cfg.password_file:
                password = security.read_secret(cfg.password_file, "bus.password_file")
            else:
                password = os.environ.get(PASSWORD_ENV, "")
            if not password:
                raise ConfigError(f"bus.auth 'usrpwd' for {identity!r}: no password: set bus.password_file (a file "
                                  f"of mode 0600) or the environment variable {PASSWORD_ENV}")
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(identity))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    except security.SecretError as exc:
        raise ConfigError(str(exc)) from None


def open_session(cfg: BusConfig, identity: str = "") -> zenoh.Session:
    return zenoh.open(zenoh_config(cfg, identity))


@dataclasses.dataclass
class RouterServiceConfig:
    """The router service (services/router): a Python session in router mode listening on `listen`."""

    rig: str = "default"
    listen: list = dataclasses.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])  # the endpoints it accepts on
    multicast_scouting: bool = False  # find peers by multicast (off: only configured endpoints)

    def validate(self):
        if not self.listen:
            raise ValueError("listen: a router needs at least one endpoint, e.g. tcp/127.0.0.1:7447")


def router_session_config(cfg: RouterServiceConfig) -> zenoh.Config:
    """The router session's configuration: router mode on its endpoints, timestamps for late-joiner caches."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    conf.insert_json5("timestamping/enabled", "true")
    return conf


class Bus:
    """One service's view of the bus: typed publishing, decoding subscriptions, error reports."""

    def __init__(self, cfg: BusConfig, rig: str, service: str, session: zenoh.Session | None = None):
        self.rig = rig
        self.service = service
        self.session = session if session is not None else open_session(cfg, service)
        self._owns_session = session is None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._closables: list = []
        self._seq = 0
        self.errors_key = keys.errors(rig, service)

    # -- publishing ---------------------------------------------------------------------------------------
    def publish(self, key: str, msg: Message, attachment: bytes | None = None) -> None:
        """Encode and put `msg` on `key`. Sensor streams (frames, features, masks) may drop under congestion
        (latest wins); everything else (commands, states, plans, errors) blocks rather than being lost.
        `attachment`: bytes sent beside the payload (timing of the stages; not part of the message)."""
        payload = encode(msg)
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                droppable = isinstance(msg, SENSOR_STREAMS)
                pub = self._publishers[key] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.DROP if droppable
                    else zenoh.CongestionControl.BLOCK)
        pub.put(payload, attachment=attachment)

    def publish_latched(self, key: str, msg: Message) -> None:
        """Publish `msg` on `key` and keep it for late joiners: a subscriber declared later with
        `subscribe(..., history=True)` receives the last value published here (a Zenoh advanced publisher
        with a one-sample cache). For goals, calibration, configuration: values that stay true."""
        payload = encode(msg)
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = zenoh.ext.declare_advanced_publisher(
                    self.session, key, cache=zenoh.ext.CacheConfig(max_samples=1), publisher_detection=True,
                    congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload)

    def report_error(self, key: str, message: str) -> None:
        """Publish an ErrorReport on this service's errors key (never raises)."""
        self._seq += 1
        log.warning("%s: %s", key, message)
        try:
            self.publish(self.errors_key, ErrorReport(rig=self.rig, seq=self._seq, stamp_ns=time.time_ns(),
                                                      source=self.service, key=key, message=message[:4000]))
        except Exception:  # reporting must not take the service down
            log.exception("could not publish error report")

    # -- subscribing --------------------------------------------------------------------------------------
    def _decode_sample(self, sample, expected: type[Message] | None) -> Message | None:
        key = str(sample.key_expr)
        try:
            msg = decode(sample.payload.to_bytes())
            if expected is not None and not isinstance(msg, expected):
                raise MessageError("type", f"expected {expected.TYPE}, got {msg.TYPE}")
            return msg
        except MessageError as exc:
            self.report_error(key, f"malformed message: {exc}")
            return None

    def subscribe(self, key_expr: str, on_message: Callable[[str, Message], None],
                  expected: type[Message] | None = None, history: bool = False):
        """Call `on_message(key, msg)` for each valid sample (in Zenoh's thread: keep it short). With
        `history`, also the values latched publishers (`publish_latched`) published before this subscriber
        existed, including publishers that appear later."""

        def callback(sample):
            msg = self._decode_sample(sample, expected)
            if msg is None:
                return
            try:
                on_message(str(sample.key_expr), msg)
            except Exception as exc:
                log.exception("handler for %s failed", sample.key_expr)
                self.report_error(str(sample.key_expr), f"handler failed: {type(exc).__name__}: {exc}")

        if history:
            sub = zenoh.ext.declare_advanced_subscriber(
                self.session, key_expr, callback, history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
        else:
            sub = self.session.declare_subscriber(key_expr, callback)
        self._closables.append(sub)
        return sub

    def latest(self, key_expr: str, expected: type[Message] | None = None, capacity: int = 1) -> "LatestReader":
        reader = LatestReader(self, key_expr, expected, capacity)
        self._closables.append(reader)
        return reader

    # -- liveliness ---------------------------------------------------------------------------------------
    def token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        self._closables.append(tok)
        return tok

    def watch_liveliness(self, key_expr: str, on_join: Callable[[str], None], on_leave: Callable[[str], None]):
        def callback(sample):
            k = str(sample.key_expr)
            (on_join if sample.kind == zenoh.SampleKind.PUT else on_leave)(k)

        sub = self.session.liveliness().declare_subscriber(key_expr, callback, history=True)
        self._closables.append(sub)
        return sub

    def close(self) -> None:
        for c in reversed(self._closables):
            try:
                c.undeclare() if hasattr(c, "undeclare") else c.close()
            except Exception:
                pass
        self._closables.clear()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        if self._owns_session:
            self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class LatestReader:
    """Latest-wins reader for sensor streams: a Zenoh ring channel of `capacity`, decoded on demand.

    Samples arriving faster than the consumer overwrite older ones instead of queueing, so a slow consumer
    always works on fresh data and never blocks the session's other subscribers.
    """

    def __init__(self, bus: Bus, key_expr: str, expected: type[Message] | None, capacity: int = 1):
        self._bus = bus
        self._expected = expected
        self._sub = bus.session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))

    def get(self, timeout_s: float | None = None) -> tuple[str, Message] | None:
        """Oldest sample still in the ring (the newest when capacity is 1); None on timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                time.sleep(0.001)
                continue
            msg = self._bus._decode_sample(sample, self._expected)
            if msg is not None:
                return str(sample.key_expr), msg

    def undeclare(self) -> None:
        self._sub.undeclare()

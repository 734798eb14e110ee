"""Typed service configuration: dataclasses loaded from YAML under deploy/, with `--set a.b=value` overrides."""

from __future__ import annotations

import dataclasses
import logging
import os
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")
log = logging.getLogger(__name__)


class ConfigError(ValueError):
    pass


BUS_AUTH = ("none", "tls", "usrpwd")


@dataclasses.dataclass
class BusConfig:
    """How a service joins Zenoh. Peers need a listen endpoint so that gossip can build a mesh.

    zenoh_config_file: a Zenoh JSON5 session configuration (e.g. deploy/zenoh/client-tls.json5); when set, it
    alone decides mode, endpoints, scouting and timeouts, and mode/listen/connect/multicast_scouting/
    connect_timeout_ms/shared_memory here are not used. auth (none | tls | usrpwd) adds this service's
    credentials on top, as identity `identity` ("" = the service's name): tls: the certificate
    tls_dir/<identity>.pem and its key tls_dir/<identity>-key.pem (mode 0600), checked against tls_dir/ca.pem
    (the layout of `d3f certs`); usrpwd: the password in password_file (mode 0600), else in the environment
    variable D3F_ZENOH_PASSWORD. Secured services are clients: peers would reach each other directly, around
    the router's access control.
    """

    mode: str = "peer"  # peer | client
    listen: list = dataclasses.field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    connect: list = dataclasses.field(default_factory=list)
    multicast_scouting: bool = False
    connect_timeout_ms: int = -1  # -1: clients wait for the router instead of failing
    shared_memory: bool = True
    zenoh_config_file: str = ""
    auth: str = "none"  # none | tls | usrpwd
    tls_dir: str = ""
    identity: str = ""
    password_file: str = ""

    def validate(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ConfigError(f"bus.mode must be 'peer' or 'client', got {self.mode!r}")
        if self.auth not in BUS_AUTH:
            raise ConfigError(f"bus.auth must be one of {BUS_AUTH}, got {self.auth!r}")
        if self.zenoh_config_file:
            if not Path(self.zenoh_config_file).is_file():
                raise ConfigError(f"bus.zenoh_config_file {self.zenoh_config_file} does not exist")
        elif self.mode == "client" and not self.connect:
            raise ConfigError("bus.mode 'client' needs at least one bus.connect endpoint")
        if self.auth == "tls" and not self.tls_dir:
            raise ConfigError("bus.auth 'tls' needs bus.tls_dir (the folder `d3f certs` wrote)")
        if self.auth != "none" and not self.zenoh_config_file:
            check_secured_endpoints(self.auth, self.mode, list(self.connect))


def check_secured_endpoints(auth: str, mode: str, connect: list) -> None:
    """A secured session must be a client (peers bypass the router's access control), and with tls every
    endpoint must be a TLS one (a tcp/ link would carry the traffic in clear and present no certificate)."""
    if mode != "client":
        raise ConfigError(f"bus.auth {auth!r} needs mode 'client' (got {mode!r}): peers connect to each other "
                          f"directly, around the router's access control")
    clear = [e for e in connect if auth == "tls" and not str(e).startswith(("tls/", "quic/"))]
    if clear:
        raise ConfigError(f"bus.auth 'tls' needs tls/ (or quic/) endpoints, got {clear}")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(tp, value, where)
    if tp is bool:
        if isinstance(value, str):
            if value.lower() in ("true", "1", "yes", "on"):
                return True
            if value.lower() in ("false", "0", "no", "off"):
                return False
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected a boolean, got {value!r}")
    if tp in (int, float):
        try:
            return tp(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}") from None
    if tp is str:
        return str(value)
    if tp is list or origin is list:
        if isinstance(value, str):
            value = yaml.safe_load(value) if value.startswith("[") else [v for v in value.split(",") if v]
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict, where: str = "config") -> T:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(names)})")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    obj = cls(**kwargs)
    if hasattr(obj, "validate"):
        obj.validate()
    return obj


def _set_path(data: dict, dotted: str, value: str) -> None:
    parts = dotted.split(".")
    node = data
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {dotted}: {p} is not a section")
    node[parts[-1]] = yaml.safe_load(value)


SET_ENV = "D3F_SET"  # `key=value;key=value`: overrides every service of a deployment is given (docker-compose.yml)


def env_overrides(environ: dict | None = None) -> list[str]:
    """The overrides in the D3F_SET environment variable (`;`-separated `key.sub=value`), which a service applies
    before its command line's --set (so those win): one place for what every process of a deployment is told,
    such as its bus settings."""
    text = (os.environ if environ is None else environ).get(SET_ENV, "")
    return [item.strip() for item in text.split(";") if item.strip()]


def load_data(path: str | Path | None = None, overrides: list[str] | None = None,
              sections: tuple[str, ...] | None = None) -> dict:
    """The mapping of a YAML file (optional) with `key.sub=value` overrides applied. `sections`: keep only these
    top-level keys of the file, and refuse overrides of any other (a command that reads one part of a
    service's config, e.g. its `rig` and `bus`)."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        data = yaml.safe_load(p.read_text()) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping")
        if sections is not None:
            data = {k: data[k] for k in sections if k in data}
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key.sub=value")
        k, v = item.split("=", 1)
        k = k.strip()
        if sections is not None and k.split(".")[0] not in sections:
            raise ConfigError(f"override {k!r}: only {', '.join(sections)} apply here")
        _set_path(data, k, v)
    return data


def load(cls: type[T], path: str | Path | None = None, overrides: list[str] | None = None) -> T:
    """Load `cls` from a YAML file (optional) and `key.sub=value` overrides; logs the result once."""
    cfg = from_dict(cls, load_data(path, overrides), cls.__name__)
    log.info("config %s: %s", cls.__name__, dataclasses.asdict(cfg))
    return cfg


def build_backend(registry: dict, spec: dict | str, what: str, default: str | None = None):
    """Instantiate `registry[spec["type"]](**rest)`; a clear error names unknown types and bad parameters."""
    spec = {"type": spec} if isinstance(spec, str) else dict(spec)
    kind = spec.pop("type", default)
    if kind not in registry:
        raise ValueError(f"{what} backend type {kind!r} unknown; available: {sorted(registry)}")
    try:
        return registry[kind](**spec)
    except TypeError as exc:
        raise ValueError(f"{what} backend {kind!r}: bad parameters {sorted(spec)} ({exc})") from None

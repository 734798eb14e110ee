"""Service manifests: each process under services/<name>/ declares in node.yaml what it reads and writes
(key template → message type), its entry point and its config class.

A port's `kind` says how it meets the bus (default: `put` for outputs, `subscribe` for inputs):

  outputs  put         publishes messages of `type` on the key
           token       holds a liveliness token on the key (no type)
           query       sends queries on the key, each carrying a message of `type` (or none: `type: any`)
           reply       answers queries on its queryable with messages of `type`
  inputs   subscribe   subscribes to the key
           liveliness  watches the liveliness tokens on the key (no type)
           queryable   declares a queryable on the key and takes queries carrying `type`
           replies     takes the replies of `type` to its own queries

An input is produced by an output of the matching kind (subscribe ← put, liveliness ← token, queryable ←
query, replies ← reply) on an intersecting key, with the same type; `type: any` (samples taken undecoded, or
messages of every type) matches every type.

The applications find services through these manifests and start them by the entry point they declare,
so nothing under shared/ imports a service module by name.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from shared import messages


@dataclass(frozen=True)
class Port:
    """One declared input or output: a key template with {rig}, {camera}, {arm_id} placeholders (or
    Zenoh wildcards), the message type's class name, and an optional condition (`when`, `backend`)."""

    name: str
    key: str
    type: str  # a class name of shared.messages, "any", or "" (tokens)
    when: str = ""
    backend: str = ""
    external: bool = False  # an input that people or tools outside the deployment send (e-stops, queries)
    kind: str = ""  # see the module docstring (a manifest's port without one: put, or subscribe)

    @property
    def typed(self) -> bool:
        """Whether the port carries one message type (decoded and checked by the service)."""
        return self.type not in (ANY, "")


OUTPUT_KINDS = ("put", "token", "query", "reply")
INPUT_KINDS = ("subscribe", "liveliness", "queryable", "replies")
PRODUCED_BY = {"subscribe": "put", "liveliness": "token", "queryable": "query", "replies": "reply"}
UNTYPED_KINDS = ("token", "liveliness")
ANY = "any"


@dataclass(frozen=True)
class Manifest:
    name: str
    entry: str  # "module:function", called with the service's argv
    config: str  # "module:ConfigClass"
    inputs: tuple[Port, ...] = field(default_factory=tuple)
    outputs: tuple[Port, ...] = field(default_factory=tuple)
    path: Path | None = None

    def main(self):
        module, func = self.entry.split(":")
        return getattr(importlib.import_module(module), func)

    def config_class(self):
        module, cls = self.config.split(":")
        return getattr(importlib.import_module(module), cls)


def services_root() -> Path:
    """The folder of the installed `services` package (found without importing it)."""
    spec = importlib.util.find_spec("services")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the services package is not installed: run `make venv` (or `pip install -e .` in your "
                           "environment)")
    return Path(list(spec.submodule_search_locations)[0])


def _ports(raw, where: str, kinds: tuple[str, ...]) -> tuple[Port, ...]:
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected a mapping of name → {{key, type}}, got {type(raw).__name__}")
    out = []
    for name, spec in raw.items():
        if not isinstance(spec, dict) or "key" not in spec:
            raise ValueError(f"{where}.{name}: needs `key` (and `type`)")
        unknown = set(spec) - {"key", "type", "kind", "when", "backend", "external"}
        if unknown:
            raise ValueError(f"{where}.{name}: unknown keys {sorted(unknown)}")
        kind = str(spec.get("kind", kinds[0]))
        if kind not in kinds:
            raise ValueError(f"{where}.{name}: kind {kind!r} is not one of {list(kinds)}")
        if kind in UNTYPED_KINDS:
            if spec.get("type", "") != "":
                raise ValueError(f"{where}.{name}: a {kind} port carries no message: drop its `type`")
        elif "type" not in spec:
            raise ValueError(f"{where}.{name}: needs `type` (a message type of shared.messages, or {ANY!r})")
        elif spec["type"] != ANY and not isinstance(getattr(messages, spec["type"], None), type):
            raise ValueError(f"{where}.{name}: {spec['type']!r} is not a message type of shared.messages")
        out.append(Port(name, spec["key"], str(spec.get("type", "")), str(spec.get("when", "")),
                        str(spec.get("backend", "")), bool(spec.get("external", False)), kind))
    return tuple(out)


def load_manifest(path: Path) -> Manifest:
    raw = yaml.safe_load(Path(path).read_text())
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a manifest is a mapping")
    missing = {"name", "entry", "config"} - set(raw)
    if missing:
        raise ValueError(f"{path}: missing {sorted(missing)}")
    for what in ("entry", "config"):
        if ":" not in str(raw[what]):
            raise ValueError(f"{path}: {what} must be 'module:attribute', got {raw[what]!r}")
    return Manifest(raw["name"], raw["entry"], raw["config"],
                    _ports(raw.get("inputs") or {}, f"{path}: inputs", INPUT_KINDS),
                    _ports(raw.get("outputs") or {}, f"{path}: outputs", OUTPUT_KINDS), Path(path))


def manifests(root: Path | None = None) -> dict[str, Manifest]:
    """Every service's manifest, by service name."""
    root = root or services_root()
    found = {}
    for path in sorted(root.glob("*/node.yaml")):
        m = load_manifest(path)
        if m.name != path.parent.name:
            raise ValueError(f"{path}: name {m.name!r} differs from its folder {path.parent.name!r}")
        found[m.name] = m
    return found


def key_pattern(template: str, rig: str) -> str:
    """A manifest key template → a Zenoh key expression: {rig} filled in, other placeholders any chunk."""
    import re

    return re.sub(r"\{[a-z_]+\}", "*", template.replace("{rig}", rig))


# -- the config's parameters, documented in node.yaml ----------------------------------------------------------
PARAMETERS_HEADER = ("# parameters: every field of the config class, its type, default and meaning (generated from the "
                     "class:\n# python -m shared.apps.manifests --write; tests/test_manifests.py checks it is current)\n")


def _field_comments(cls) -> tuple[dict[str, str], dict[str, str]]:
    """Each field's comment in the class's source: (its own: the one on its line or the block right above it,
    the block above the group it ends: for the uncommented fields right after a commented one)."""
    import inspect
    import io
    import textwrap
    import tokenize

    src = textwrap.dedent(inspect.getsource(cls))
    lines = src.splitlines()
    trailing = {}
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT and lines[tok.start[0] - 1][:tok.start[1]].strip():
            trailing[tok.start[0] - 1] = tok.string.lstrip("#").strip()

    def block_above(j):
        above = []
        while j >= 0 and lines[j].strip().startswith("#"):
            above.insert(0, lines[j].strip().lstrip("#").strip())
            j -= 1
        return " ".join(above)

    own, group = {}, {}
    for i, line in enumerate(lines):
        name = line.strip().split(":", 1)[0]
        if not name.isidentifier() or not line.startswith("    ") or line.startswith("     ") or ":" not in line:
            continue
        if i in trailing or block_above(i - 1):
            own.setdefault(name, trailing.get(i) or block_above(i - 1))
            continue
        j = i - 1
        while j >= 0 and lines[j].strip() and not lines[j].strip().startswith("#") and j not in trailing:
            j -= 1  # a field of the same group without a comment of its own
        if block_above(j):
            group.setdefault(name, block_above(j))
    return own, group


# Fields that mean the same in every service's config, documented once.
COMMON_PARAMETERS = {
    "rig": "the rig this service belongs to: the <rig> of every key it reads and writes",
    "bus": "the Zenoh session: mode, connect/listen endpoints, auth (see shared.config.BusConfig)",
    "arm_id": "which arm of the rig (the <id> of the arm's keys)",
    "cameras": "the camera ids that make a frame set",
    "mu": "truncation μ of the signed distance, metres (the paper's 0.02)",
    "threads": "CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget",
    "arm_base_xyz_m": "the arm's base position in the world frame, metres (the simulated rig's mount)",
    "arm_base_rpy_rad": "the arm's base orientation in the world frame: roll, pitch, yaw (rad)",
    "base_xyz_m": "the arm's base position in the world frame, metres (the simulated rig's mount)",
    "base_rpy_rad": "the arm's base orientation in the world frame: roll, pitch, yaw (rad)",
    "stale_after_s": "an input silent this long makes the heartbeat `degraded`",
    "max_image_pixels": "largest image (H·W) a frame, mask or feature grid may have; larger ones are refused",
}


def config_parameters(cls) -> dict[str, dict]:
    """{field: {type, default, about}} of a config dataclass, in field order; a nested config's default is
    named by its class (its own fields are documented where it is defined)."""
    import dataclasses

    own, group = _field_comments(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        if dataclasses.is_dataclass(default):
            default = f"{type(default).__name__}() ({type(default).__module__}.{type(default).__name__})"
        elif isinstance(default, tuple):
            default = list(default)
        about = own.get(f.name) or COMMON_PARAMETERS.get(f.name) or group.get(f.name, "")
        out[f.name] = {"type": str(f.type), "default": default, "about": about}
    return out


def parameters_text(cls) -> str:
    """The `parameters:` section of a node.yaml, header included."""
    return PARAMETERS_HEADER + yaml.safe_dump({"parameters": config_parameters(cls)}, sort_keys=False,
                                              allow_unicode=True, width=116, default_flow_style=None)


def write_parameters(manifest: Manifest) -> bool:
    """Rewrite the manifest's parameters section from its config class; True when the file changed."""
    text = manifest.path.read_text()
    head = text.split(PARAMETERS_HEADER)[0].rstrip("\n") + "\n\n"
    new = head + parameters_text(manifest.config_class())
    if new != text:
        from shared.files import write_text

        write_text(manifest.path, new)
        return True
    return False


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m shared.apps.manifests --write  (regenerates every services/*/node.yaml parameters)")
    for m in manifests().values():
        print(f"{m.path}: {'written' if write_parameters(m) else 'current'}")

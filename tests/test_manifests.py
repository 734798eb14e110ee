"""The manifests against the code: every key a service's code builds with `shared.keys` (in its service.py and
in every library function and class that code reaches) appears in its node.yaml, with the kind of port the
call that uses it implies (a publish is a `put`, a liveliness token a `token`, a queryable a `queryable`, …),
and every port the manifest declares is one that code builds.

Reaching is read off the source (names and attributes that resolve to functions, classes and module-level
values of shared/, lazy imports included), so a library that starts publishing, subscribing or holding a
token on a new key fails here until its service declares it. Keys built only as labels of error reports
(`report_error(key, …)`) or thrown away (validation) are not bus traffic and are left out.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import pytest
import zenoh

from shared import keys
from shared.apps.manifests import key_pattern, manifests

REPO = Path(__file__).resolve().parents[1]

# The call a key is handed to → the kind of manifest port that use needs.
KIND_OF_CALL = {"publish": "put", "publish_latched": "put", "put": "put", "declare_publisher": "put",
                "declare_advanced_publisher": "put", "subscribe": "subscribe", "declare_subscriber": "subscribe",
                "declare_advanced_subscriber": "subscribe", "latest": "subscribe", "declare_token": "token",
                "token": "token", "watch_liveliness": "liveliness", "declare_queryable": "queryable",
                "get": "query"}
LIVELINESS_SIDE = {"declare_subscriber": "liveliness", "get": "liveliness", "declare_token": "token"}
# Replies travel on the key of the query they answer: a queryable's replies, a query's replies.
REPLIES_OF = {"reply": "queryable", "replies": "query"}
LABELS = {"report_error"}  # the key names what an error report is about; nothing is sent on it


@dataclass(frozen=True)
class Use:
    where: str  # module:line
    fn: str  # the shared.keys function
    pattern: str  # its key expression, any rig, unknown chunks `*`
    kind: str  # a port kind, or "" when the call site does not say


# -- reading the source ---------------------------------------------------------------------------------------
def module_path(module: str) -> Path | None:
    base = REPO.joinpath(*module.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


@lru_cache(maxsize=None)
def parsed(module: str):
    """(tree, top-level definitions by name, imported names → (module, attribute or None))."""
    tree = ast.parse(module_path(module).read_text())
    defs = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            defs[node.name] = node
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for target in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                if isinstance(target, ast.Name):
                    defs[target.id] = node
    imports = {}
    for node in ast.walk(tree):  # imports inside functions count: they run when the function does
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                imports[a.asname or a.name] = (sub, None) if module_path(sub) else (node.module, a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                imports[a.asname or a.name.split(".")[0]] = (a.name if a.asname else a.name.split(".")[0], None)
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            child._parent = node
    return tree, defs, imports


def _project(module: str) -> bool:
    return module.split(".")[0] in ("shared", "services") and module_path(module) is not None


def reached(service: str) -> list[tuple[str, ast.AST]]:
    """Every definition the service's module reaches: (module, node), the service module's own first."""
    start = f"services.{service}.service"
    _, defs, _ = parsed(start)
    todo = [(start, n) for n in defs.values()]
    seen, out = set(), []
    while todo:
        module, node = todo.pop()
        if (module, id(node)) in seen:
            continue
        seen.add((module, id(node)))
        out.append((module, node))
        _, defs, imports = parsed(module)
        for sub in ast.walk(node):
            target = None
            if isinstance(sub, ast.Name):
                if sub.id in defs:
                    target = (module, sub.id)
                elif sub.id in imports and imports[sub.id][1] is not None:
                    target = imports[sub.id]
            elif isinstance(sub, ast.Attribute) and isinstance(sub.value, ast.Name) and sub.value.id in imports:
                mod, attr = imports[sub.value.id]
                if attr is None:
                    target = (mod, sub.attr)
            if target and target[0] != "shared.keys" and _project(target[0]):
                tdefs = parsed(target[0])[1]
                if target[1] in tdefs:
                    todo.append((target[0], tdefs[target[1]]))
    return out


def _pattern(fn_name: str, call: ast.Call) -> str:
    """The key expression of a keys.<fn>(...) call: literal string arguments kept, every other one `*`."""
    fn = getattr(keys, fn_name)
    params = list(inspect.signature(fn).parameters)
    marks = {f"ARG{i}x": i for i in range(len(params))}
    args = [a.value if isinstance(a, ast.Constant) and isinstance(a.value, str) else f"ARG{i}x"
            for i, a in enumerate(call.args)]
    args += [f"ARG{i}x" for i in range(len(args), len(params))]
    return "/".join("*" if chunk in marks else chunk for chunk in fn(*args).split("/"))


def _call_site(call: ast.Call) -> str | None:
    """The kind the enclosing call implies for a key passed straight to it; "label"; or "" (unknown)."""
    parent = getattr(call, "_parent", None)
    if isinstance(parent, ast.Expr):
        return None  # built and thrown away: a validation, not a use
    if not isinstance(parent, ast.Call) or call not in parent.args[:2]:
        return ""
    f = parent.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
    if name in LABELS:
        return "label"
    if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Call) and \
            getattr(f.value.func, "attr", "") == "liveliness" and name in LIVELINESS_SIDE:
        return LIVELINESS_SIDE[name]
    return KIND_OF_CALL.get(name, "")


def key_uses(service: str) -> list[Use]:
    uses = []
    for module, node in reached(service):
        _, _, imports = parsed(module)
        aliases = {n for n, (m, a) in imports.items() if m == "shared.keys" and a is None}
        direct = {n: a for n, (m, a) in imports.items() if m == "shared.keys" and a is not None}
        for call in ast.walk(node):
            if not isinstance(call, ast.Call):
                continue
            f = call.func
            if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and f.value.id in aliases:
                fn = f.attr
            elif isinstance(f, ast.Name) and f.id in direct:
                fn = direct[f.id]
            else:
                continue
            if fn in ("key", "_chunk") or not callable(getattr(keys, fn, None)):
                continue
            kind = _call_site(call)
            if kind is None or kind == "label":
                continue
            uses.append(Use(f"{module}:{call.lineno}", fn, _pattern(fn, call), kind))
    return uses


def _meets(a: str, b: str) -> bool:
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


# -- the checks -----------------------------------------------------------------------------------------------
SERVICES = sorted(manifests())


@pytest.mark.parametrize("service", SERVICES)
def test_every_key_the_code_uses_is_declared_with_its_kind(service):
    m = manifests()[service]
    ports = [(p, key_pattern(p.key, "*")) for p in m.inputs + m.outputs]
    problems = []
    for use in key_uses(service):
        fitting = [p for p, pat in ports if _meets(pat, use.pattern) and (not use.kind or p.kind == use.kind)]
        if not fitting:
            problems.append(f"{use.where}: keys.{use.fn} → {use.pattern} ({use.kind or 'any kind'}) is not in "
                            f"services/{service}/node.yaml")
    assert problems == [], "\n".join(problems)


@pytest.mark.parametrize("service", SERVICES)
def test_every_declared_port_is_one_the_code_uses(service):
    """No stale port: each is built by the code (or, for `type: any` ports, is the config's default keys)."""
    m = manifests()[service]
    uses = key_uses(service)
    defaults = m.config_class()()
    config_keys = getattr(defaults, "keys", None)
    config_keys = [config_keys] if isinstance(config_keys, str) else list(config_keys or [])
    problems = []
    for p in m.inputs + m.outputs:
        if p.type == "any":
            if p.key not in config_keys:
                problems.append(f"{p.name}: {p.key} is not among the config's default keys {config_keys}")
            continue
        pat = key_pattern(p.key, "*")
        kind = REPLIES_OF.get(p.kind, p.kind)
        if not any(_meets(pat, u.pattern) and (not u.kind or u.kind == kind) for u in uses):
            problems.append(f"{p.name}: {p.key} ({p.kind}) is built by none of the code services/{service} reaches")
    assert problems == [], "\n".join(problems)


def test_the_reader_sees_what_matters():
    """The reading itself: library code is reached (the pool worker's token and queryable, the dispatcher's
    liveliness watch and queries, every node's own token), with the kind its call site implies."""
    ex = {(u.fn, u.kind) for u in key_uses("extractor")}
    assert {("worker_token", "token"), ("worker_jobs", "queryable"), ("alive", "token"),
            ("heartbeat", "put")} <= ex, ex
    disp = {(u.fn, u.kind) for u in key_uses("dispatcher")}
    assert {("all_workers", "liveliness"), ("worker_jobs", "query"), ("all_rgbd", "subscribe")} <= disp, disp
    fusion = {u.fn for u in key_uses("fusion")}
    assert "rgbd" not in fusion and "keypoints" in fusion  # publish_frame is not reached from fusion
    planner = {u.pattern for u in key_uses("planner")}
    assert "d3f/*/errors/arm/error" in planner  # literal arguments are kept


def test_every_manifest_documents_its_config_parameters_as_the_class_defines_them():
    """node.yaml's `parameters` (type, default, meaning of each config field) are what the config class says
    today: `python -m shared.apps.manifests --write` regenerates them; every field has a meaning."""
    import dataclasses

    import yaml

    from shared.apps.manifests import PARAMETERS_HEADER, config_parameters, parameters_text

    for name, m in manifests().items():
        text = m.path.read_text()
        assert PARAMETERS_HEADER in text, f"{m.path}: no parameters section (python -m shared.apps.manifests --write)"
        assert text.endswith(parameters_text(m.config_class())), \
            f"{m.path}: parameters out of date (python -m shared.apps.manifests --write)"
        documented = yaml.safe_load(text)["parameters"]
        assert list(documented) == [f.name for f in dataclasses.fields(m.config_class())], name
        empty = [k for k, v in documented.items() if not v["about"]]
        assert not empty, f"{name}: fields without a meaning: {empty}"
        assert config_parameters(m.config_class()) == documented


def test_a_field_comment_is_read_from_its_line_the_block_above_or_its_group():
    from shared.apps.manifests import config_parameters

    @dataclasses.dataclass
    class Probe:
        rig: str = "r"
        size_m: float = 0.5  # the size
        # A block for the group
        # of two lines.
        first: int = 1
        second: int = 2
        third: int = 3  # its own
        fourth: list = dataclasses.field(default_factory=lambda: [1, 2])

    ps = config_parameters(Probe)
    assert ps["size_m"] == {"type": "float", "default": 0.5, "about": "the size"}
    assert ps["first"]["about"] == ps["second"]["about"] == "A block for the group of two lines."
    assert ps["third"]["about"] == "its own" and ps["fourth"] == {"type": "list", "default": [1, 2], "about": ""}
    assert ps["rig"]["about"].startswith("the rig this service belongs to")

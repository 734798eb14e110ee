"""The layout rules: imports point down, services are processes only, and every declared input of a
deployment has a producer.

Ranks, lowest first; a module may import its own rank or a lower one, never a higher one:
  0 base         shared.files, shared.config, shared.keys, shared.security, shared.acl
  1 robot        shared.robot (description, kinematics, safety, trajectories, controller, arm interface)
  2 contracts    shared.messages, shared.codec
  3 core         shared.core (the method, pure numpy/torch)
  4 libraries    shared.perception, shared.sim
  5 transport    shared.bus, shared.drivers (backends may talk over the bus)
  6 stages       shared.node, shared.pipeline, shared.recording
  7 applications shared.cli (the entry point), shared.apps (its commands, workflows, deployments and manifests,
                 operations, evaluation, training, benchmarks, viewer)
  8 processes    services.<name> (none imports another)
Lazy imports inside functions count too: a rule that holds only at import time does not hold.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]

RANKS = [
    ("shared.files", 0), ("shared.config", 0), ("shared.keys", 0), ("shared.security", 0), ("shared.acl", 0),
    ("shared.robot", 1),
    ("shared.messages", 2), ("shared.codec", 2),
    ("shared.core", 3),
    ("shared.perception", 4), ("shared.sim", 4),
    ("shared.bus", 5), ("shared.drivers", 5),
    ("shared.node", 6), ("shared.pipeline", 6), ("shared.recording", 6),
    ("shared.cli", 7), ("shared.apps", 7),
    ("services", 8),
]
# Only the transport may speak Zenoh; the method and its libraries stay pure.
ZENOH_ALLOWED_FROM = 5


def rank_of(module: str) -> int | None:
    best = None
    for prefix, rank in RANKS:
        if module == prefix or module.startswith(prefix + "."):
            if best is None or len(prefix) > len(best[0]):
                best = (prefix, rank)
    return None if best is None else best[1]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, at any depth (functions included)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            # `from shared import keys` imports the submodule shared.keys
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names
                      if rank_of(f"{node.module}.{a.name}") is not None and rank_of(node.module) is None]
    return found


def project_files():
    return sorted([*REPO.glob("shared/**/*.py"), *REPO.glob("services/**/*.py")])


def violations() -> list[str]:
    out = []
    for path in project_files():
        mod = module_name(path)
        own = rank_of(mod)
        if mod in ("shared", "services"):
            continue
        assert own is not None, f"{mod} has no rank in the layout: add it to RANKS in {__file__}"
        for line, imported in imports_of(path):
            where = f"{path.relative_to(REPO)}:{line}"
            if imported.split(".")[0] == "zenoh" and own < ZENOH_ALLOWED_FROM:
                out.append(f"{where}: {mod} (rank {own}) imports zenoh; only the transport may")
            theirs = rank_of(imported)
            if theirs is None:
                continue
            if theirs > own:
                out.append(f"{where}: {mod} (rank {own}) imports {imported} (rank {theirs}): imports point down")
            if mod.startswith("services.") and imported.startswith("services."):
                if imported.split(".")[1] != mod.split(".")[1]:
                    out.append(f"{where}: service {mod} imports another service's {imported}")
    return out


def test_imports_point_down():
    found = violations()
    assert not found, "layout violations:\n" + "\n".join(found)


def import_cycles() -> list[list[str]]:
    """Every cycle of project modules importing each other (lazy imports included), each as its modules in
    import order: a shared part belongs in a module of its own that both import."""
    files = {module_name(p): p for p in project_files()}
    graph = {m: sorted({i for _, i in imports_of(p) if i in files and i != m}) for m, p in files.items()}
    cycles, state = [], {}

    def visit(m, stack):
        state[m] = "open"
        stack.append(m)
        for n in graph[m]:
            if state.get(n) == "open":
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    return cycles


def test_no_module_cycles():
    found = import_cycles()
    assert not found, "modules that import each other:\n" + "\n".join(" → ".join(c) for c in found)


def test_the_cycle_check_finds_a_lazy_mutual_import(tmp_path, monkeypatch):
    fake = tmp_path / "repo"
    (fake / "shared" / "core").mkdir(parents=True)
    (fake / "shared" / "core" / "a.py").write_text("from shared.core.b import g\n")
    (fake / "shared" / "core" / "b.py").write_text("def g():\n    from shared.core.a import f\n")
    monkeypatch.setattr(__import__(__name__), "REPO", fake)
    assert import_cycles() == [["shared.core.a", "shared.core.b", "shared.core.a"]]


def test_the_rule_catches_an_upward_import(tmp_path, monkeypatch):
    """The checker itself: an upward import and a sideways one between services are both reported."""
    fake = tmp_path / "repo"
    (fake / "shared" / "core").mkdir(parents=True)
    (fake / "services" / "a").mkdir(parents=True)
    (fake / "services" / "b").mkdir(parents=True)
    (fake / "shared" / "core" / "x.py").write_text("def f():\n    from services.a.service import run\n")
    (fake / "services" / "b" / "service.py").write_text("from services.a.service import run\n")
    (fake / "shared" / "core" / "y.py").write_text("import zenoh\n")
    monkeypatch.setattr(__import__(__name__), "REPO", fake)
    found = violations()
    assert any("shared.core.x" in v and "imports point down" in v for v in found), found
    assert any("another service" in v for v in found), found
    assert any("imports zenoh" in v for v in found), found


def test_services_hold_only_processes():
    """services/<name>/ holds a service.py (and its manifest), nothing that other code imports."""
    for d in sorted(p for p in (REPO / "services").iterdir() if p.is_dir() and not p.name.startswith("__")):
        modules = {p.name for p in d.glob("*.py")} - {"__init__.py"}
        assert modules == {"service.py"}, f"services/{d.name} holds {sorted(modules)}: libraries go in shared/"
        assert (d / "node.yaml").is_file(), f"services/{d.name} has no node.yaml manifest"


def test_service_configs_live_in_shared():
    """A service's config class is a library like any other: its manifest names it under shared/, and no
    service module defines a class of its own that other code would have to import from a process."""
    for d in sorted(p for p in (REPO / "services").iterdir() if p.is_dir() and not p.name.startswith("__")):
        config = yaml.safe_load((d / "node.yaml").read_text())["config"]
        assert config.startswith("shared."), f"services/{d.name}/node.yaml: config {config} is not under shared/"
        tree = ast.parse((d / "service.py").read_text())
        dataclasses_here = [n.name for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and any(
            "dataclass" in ast.unparse(dec) for dec in n.decorator_list)]
        assert dataclasses_here == [], f"services/{d.name}/service.py defines {dataclasses_here}: move to shared/"


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(pytest.main([__file__]))

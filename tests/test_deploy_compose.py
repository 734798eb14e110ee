"""The container deployment, validated without a Docker engine: docker-compose.yml resolves (docker-compose
config, when the tool is installed) and its structure holds (every service a real `d3f` entry point whose
config exists and loads, health checks, restart policies, volumes, profiles); the images install exactly
what the Makefile installs, pinned by constraints.txt; the router image is the Python package's version."""

from __future__ import annotations

import importlib.metadata
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from shared.apps import operations
from shared.cli import build_parser
from shared.config import load
from shared.apps.manifests import manifests

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "deploy" / "Dockerfile"
# The processes of the deployment (`d3f up --config deploy/sim.yaml` runs the same ones), plus the router.
PROCESSES = ("router", "sim", "dispatcher", "extractor", "fusion", "tracker", "planner", "arm", "recorder", "viewer")
_VAR = re.compile(r"\$\{(\w+)(?::?-([^}]*))?\}")


def _interpolate(text: str) -> str:
    """Compose's `${VAR:-default}` with every variable unset: what `docker compose up` sees by default."""
    return _VAR.sub(lambda m: m.group(2) or "", text)


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(_interpolate(COMPOSE.read_text()))


def _d3f_services(compose):
    return {n: s for n, s in compose["services"].items() if s.get("command", [""])[0] == "d3f"}


def test_docker_compose_accepts_the_file():
    tool = shutil.which("docker-compose")
    if tool is None:
        pytest.skip("docker-compose is not installed (apt-get install docker-compose); the structure is "
                    "checked by the other tests of this file")
    for profiles in ([], ["--profile", "gpu", "--profile", "robot"]):
        res = subprocess.run([tool, "-f", str(COMPOSE), *profiles, "config", "-q"], capture_output=True, text=True,
                             timeout=60, cwd=ROOT)
        assert res.returncode == 0, res.stderr


def test_the_router_image_is_the_python_package_version(compose):
    image = compose["services"]["router"]["image"]
    name, tag = image.split(":")
    pins = dict(line.split("==") for line in (ROOT / "constraints.txt").read_text().splitlines()
                if line and not line.startswith("#"))
    assert name == "eclipse/zenoh"
    assert tag == pins["eclipse-zenoh"] == importlib.metadata.version("eclipse-zenoh")


def test_one_service_per_process_with_restart_policies_and_health_checks(compose):
    services = compose["services"]
    assert set(PROCESSES) <= set(services), sorted(set(PROCESSES) - set(services))
    for name, svc in services.items():
        if name == "certs":
            assert svc["restart"] == "no"  # a one-shot job
            continue
        assert svc.get("restart") == "unless-stopped", name
        if name != "router":
            assert svc["command"][0] == "d3f", name
            assert "healthcheck" in svc, name
            assert str(svc.get("user", "0")) not in ("0", "root"), name
            assert "ports" not in svc, f"{name}: only the router is reachable from outside"
            assert "container_name" not in svc, f"{name}: a fixed name would forbid --scale"
    assert services["router"]["ports"] == ["127.0.0.1:7447:7447"]  # not every interface, by default
    vols = compose["volumes"]
    assert {"certs", "recordings", "models"} <= set(vols)
    assert "recordings:/data/recordings" in services["recorder"]["volumes"]
    assert any(v.startswith("models:/models") for v in services["extractor"]["volumes"])


def test_profiles_gpu_and_robot(compose):
    services = compose["services"]
    gpu = [n for n, s in services.items() if "gpu" in s.get("profiles", [])]
    robot = [n for n, s in services.items() if "robot" in s.get("profiles", [])]
    assert gpu == ["extractor-gpu"]
    s = services["extractor-gpu"]
    devices = s["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
    assert s["image"] == "d3fields:cuda" and "/whl/cu" in s["build"]["args"]["TORCH_INDEX"]
    assert s["command"][2] == "extractor" and any("device: cuda" in a for a in s["command"])
    assert sorted(robot) == ["arm-kortex", "camera"]
    for name in robot:
        assert services[name]["network_mode"] == "host", name
        assert "bus.zenoh_config_file=deploy/zenoh/client-host-tls.json5" in services[name]["environment"]["D3F_SET"]
    raw = yaml.safe_load(COMPOSE.read_text())["services"]["arm-kortex"]["environment"]
    for var in ("D3F_KORTEX_USERNAME", "D3F_KORTEX_PASSWORD"):
        assert raw[var] == "${%s:-}" % var  # passed through from the caller's environment, no value here
    for name, svc in services.items():  # the default deployment is the simulated one
        if not svc.get("profiles"):
            assert "arm-kortex" not in " ".join(svc.get("command", [])), name


def _sets(cmd: list[str]) -> list[str]:
    return [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]


def _service_ids(compose_text=None):
    data = yaml.safe_load(_interpolate(COMPOSE.read_text()))
    return sorted(_d3f_services(data))


@pytest.mark.parametrize("name", _service_ids())
def test_every_service_is_a_d3f_entry_point_whose_config_loads(compose, name, monkeypatch):
    """The command parses as `d3f`, names a service of this checkout, and its config file exists and loads
    with the container's D3F_SET and the command's overrides; the health check, `health --self` (the same
    parser as `d3f health`), finds that command and reads the same bus."""
    from shared.config import env_overrides

    monkeypatch.chdir(ROOT)  # the image's working directory holds deploy/ as the repository root does
    svc = compose["services"][name]
    cmd = svc["command"]
    found = manifests()
    if cmd[1] == "service":
        assert cmd[2] in found, f"compose runs `d3f service {cmd[2]}`, which has no services/{cmd[2]}/node.yaml"
    args = build_parser().parse_args(cmd[1:])
    if args.command == "certs":
        return
    health = svc["healthcheck"]["test"]
    assert health == ["CMD", "python", "-m", "shared.apps.operations", "health", "--self"]
    assert build_parser().parse_args(health[4:]).command == "health"  # what `d3f health` accepts, too
    assert args.command == "service"
    sub = args.args
    config = sub[sub.index("--config") + 1]
    assert (ROOT / config).is_file(), f"{name}: {config} does not exist"
    env = {k: str(v) for k, v in svc["environment"].items()}
    cfg = load(found[args.name].config_class(), ROOT / config, env_overrides(env) + _sets(sub))
    assert cfg.bus.auth == "tls" and cfg.bus.zenoh_config_file.startswith("deploy/zenoh/client-")
    assert cfg.bus.tls_dir == "/certs"
    service, hconfig, hsets = operations.service_command(cmd)
    assert (service, hconfig) == (args.name, config) and hsets == _sets(sub)
    monkeypatch.setenv("D3F_SET", env["D3F_SET"])
    rig, bus = operations.bus_from(hconfig, [s for s in hsets if s.split("=")[0].split(".")[0] in ("rig", "bus")],
                                   None)
    assert bus == cfg.bus and rig == cfg.rig


def test_the_certs_service_covers_every_identity(compose):
    from shared import acl

    args = build_parser().parse_args(compose["services"]["certs"]["command"][1:])
    idents = set(args.services.split(","))
    assert set(acl.POLICY) <= idents
    for name in _d3f_services(compose):
        cmd = compose["services"][name]["command"]
        if cmd[1] == "service":
            assert cmd[2] in acl.POLICY, f"{name} runs as {cmd[2]!r}, an identity without a grant"
    hosts = args.hosts.split(",")
    assert "router" in hosts and "localhost" in hosts  # the names compose clients and host-networked ones dial


# -- images and pinned installs -------------------------------------------------------------------------------
_OPTS_WITH_VALUE = {"--index-url", "--extra-index-url", "-i"}


def _pip_installs(lines: list[str]) -> list[list[str]]:
    """The arguments of every `pip install` in these shell lines, options without effect on what is installed
    (quiet, cache, index choice) dropped; `-c FILE` kept."""
    out = []
    for line in lines:
        for part in re.split(r"&&|;", line):
            tokens = shlex.split(part.replace("\\\n", " "))
            if "install" not in tokens or not any(t.endswith("pip") for t in tokens[: tokens.index("install")]):
                continue
            rest, keep, skip = tokens[tokens.index("install") + 1:], [], False
            for t in rest:
                if skip:
                    skip = False
                elif t in _OPTS_WITH_VALUE:
                    skip = True
                elif t in ("-q", "--no-cache-dir", "--upgrade", "-U") or t.startswith("--index-url="):
                    continue
                else:
                    keep.append(t)
            out.append(keep)
    return out


def _makefile_installs() -> list[list[str]]:
    text = (ROOT / "Makefile").read_text()
    recipe = text[text.index("$(STAMP):"):].split("\n\n")[0].splitlines()[1:]
    lines = [ln.strip().replace("$(PIP)", ".venv/bin/pip") for ln in recipe if not ln.strip().startswith("#")]
    return [i for i in _pip_installs(lines) if i != ["pip"]]


def _dockerfile_installs() -> list[list[str]]:
    text = DOCKERFILE.read_text().replace("\\\n", " ")
    runs = [ln[4:] for ln in text.splitlines() if ln.startswith("RUN ")]
    return _pip_installs(runs)


def _project(arg_list: list[str]) -> list[str]:
    """`-e '.[test]'` and `.` both install the project: compare what they pin, not the editable mode."""
    return [re.sub(r"\[.*\]$", "", a) for a in arg_list if a != "-e"]


def test_the_images_install_exactly_like_the_makefile():
    make, docker = _makefile_installs(), _dockerfile_installs()
    assert make[0] == ["-c", "constraints.txt", "torch==2.13.0"], make
    assert docker[0] == make[0], docker
    assert [_project(i) for i in make[1:]] == [_project(i) for i in docker[1:]] == [["-c", "constraints.txt", "."]]
    text = DOCKERFILE.read_text()
    assert text.index("COPY constraints.txt") < text.index("pip install")
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    compose = yaml.safe_load(_interpolate(COMPOSE.read_text()))
    dockerfiles = {s["build"]["dockerfile"] for s in compose["services"].values() if "build" in s}
    assert dockerfiles == {"deploy/Dockerfile"}
    assert (ROOT / "deploy" / "Dockerfile.dockerignore").is_file()


def test_constraints_pin_every_package_and_match_this_environment():
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)==([A-Za-z0-9_.\-]+)", line)
        assert m, f"constraints.txt: {line!r} is not name==version"
        pins[m.group(1).lower()] = m.group(2)
    assert pins["eclipse-zenoh"] == "1.10.2" and pins["torch"] == "2.13.0"
    for pkg in ("eclipse-zenoh", "numpy", "cryptography", "mujoco", "pyyaml", "msgpack"):
        assert importlib.metadata.version(pkg) == pins[pkg], f"{pkg}: installed differs from constraints.txt"
    assert importlib.metadata.version("torch").split("+")[0] == pins["torch"]
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requires = project["dependencies"] + [r for extra in project["optional-dependencies"].values() for r in extra]
    names = {re.split(r"[<>=!~ ;\[]", r, maxsplit=1)[0].lower() for r in requires}
    assert names <= set(pins), f"dependencies without a pin: {sorted(names - set(pins))}"


def test_compose_runs_the_processes_of_the_sim_deployment(compose):
    """`docker compose up` and `d3f up --config deploy/sim.yaml` run the same processes on the same configs
    (the router is zenohd in compose, a Python router session under `d3f up`)."""
    path = ROOT / "deploy" / "sim.yaml"
    assert path.is_file(), "deploy/sim.yaml (the `d3f up` deployment) is missing"
    procs = yaml.safe_load(path.read_text())["processes"]
    runs = {}
    for svc in _d3f_services(compose).values():
        cmd = svc["command"]
        if cmd[1] == "service" and not svc.get("profiles"):
            runs[cmd[2]] = cmd[cmd.index("--config") + 1]
    for name, proc in procs.items():
        if proc["service"] == "router":
            assert "router" in compose["services"]
            continue
        assert runs.get(proc["service"]) == proc["config"], (name, runs.get(proc["service"]))


def test_every_compose_service_of_this_checkout_uses_one_rig(compose, monkeypatch):
    monkeypatch.chdir(ROOT)
    found, rigs = manifests(), {}
    for name, svc in _d3f_services(compose).items():
        cmd = svc["command"]
        if cmd[1] == "service" and cmd[2] in found:
            sub = cmd[3:]
            cfg = load(found[cmd[2]].config_class(), ROOT / sub[sub.index("--config") + 1], _sets(sub))
            rigs[name] = cfg.rig
    assert len(set(rigs.values())) == 1, rigs

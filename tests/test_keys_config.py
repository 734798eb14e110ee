import pytest

from shared import keys
from shared.config import BusConfig, ConfigError, from_dict, load


def test_keys_follow_the_scheme():
    assert keys.rgbd("lab1", "0") == "d3f/lab1/camera/0/rgbd"
    assert keys.features("lab1", "cam2") == "d3f/lab1/features/cam2/map"
    assert keys.errors("lab1", "fusion") == "d3f/lab1/errors/fusion/error"
    assert keys.all_rgbd("lab1") == "d3f/lab1/camera/*/rgbd"
    assert keys.worker_token("r", "features", "w-1") == "d3f/r/workers/features/w-1"
    for k in (keys.keypoints("r"), keys.tracks("r"), keys.goal("r"), keys.plan("r"), keys.arm_command("r"),
              keys.arm_state("r"), keys.heartbeat("r", "sim"), keys.masks("r", "1")):
        assert k.startswith("d3f/r/") and len(k.split("/")) == 5


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x$", "**", "a b"])
def test_key_chunks_are_validated(bad):
    with pytest.raises(ValueError, match="key chunk"):
        keys.rgbd(bad, "0")
    with pytest.raises(ValueError, match="must be a non-empty key chunk"):
        keys.rgbd("lab", bad)


def test_config_from_yaml_with_overrides(tmp_path):
    path = tmp_path / "bus.yaml"
    path.write_text("mode: client\nconnect: ['tcp/127.0.0.1:7447']\n")
    cfg = load(BusConfig, path, ["connect_timeout_ms=5000", "multicast_scouting=false"])
    assert cfg.mode == "client" and cfg.connect == ["tcp/127.0.0.1:7447"] and cfg.connect_timeout_ms == 5000


def test_config_errors_are_clear(tmp_path):
    with pytest.raises(ConfigError, match="unknown keys"):
        from_dict(BusConfig, {"moed": "peer"})
    with pytest.raises(ConfigError, match="needs at least one"):
        from_dict(BusConfig, {"mode": "client"})
    with pytest.raises(ConfigError, match="expected int"):
        from_dict(BusConfig, {"connect_timeout_ms": "soon"})
    with pytest.raises(ConfigError, match="does not exist"):
        load(BusConfig, tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="key.sub=value"):
        load(BusConfig, None, ["nonsense"])


def test_a_command_reading_part_of_a_service_config_keeps_only_those_sections(tmp_path):
    """`d3f health --config deploy/services/fusion.yaml` reads the file's rig and bus only: the rest of the
    service's sections are dropped, an override of them is refused by name, a bus override applies."""
    from shared.config import load_data
    from shared.apps.operations import bus_from

    cfg = tmp_path / "fusion.yaml"
    cfg.write_text("rig: lab\nbus: {mode: client, connect: [tcp/127.0.0.1:7447]}\nper_instance: 60\n")
    assert load_data(cfg, ["bus.mode=peer"], sections=("rig", "bus")) == {
        "rig": "lab", "bus": {"mode": "peer", "connect": ["tcp/127.0.0.1:7447"]}}
    with pytest.raises(ConfigError, match=r"^override 'per_instance': only rig, bus apply here$"):
        load_data(cfg, ["per_instance=3"], sections=("rig", "bus"))
    rig, bus = bus_from(str(cfg), ["bus.mode=peer"], None)
    assert rig == "lab" and bus.mode == "peer"
    assert bus_from(str(cfg), [], "other")[0] == "other"  # --rig wins over the file
    with pytest.raises(ConfigError, match="does not exist"):
        bus_from(str(tmp_path / "absent.yaml"), [], None)


def test_the_health_check_of_a_container_finds_its_service_command(tmp_path, monkeypatch):
    """`d3f health --self` reads the `d3f service` command line of the process it shares a container with:
    the oldest such process under /proc; `python -m shared.cli service` counts, other programs do not. Its
    bus comes from D3F_SET's rig and bus items (the others are for the service)."""
    from shared.config import env_overrides
    from shared.apps.operations import bus_from, own_service, service_command

    def proc(pid, *argv):
        (tmp_path / str(pid)).mkdir()
        (tmp_path / str(pid) / "cmdline").write_bytes(b"\0".join(a.encode() for a in argv) + b"\0")

    proc(7, "/usr/local/bin/d3f", "service", "fusion", "--config", "deploy/services/fusion.yaml",
         "--set", "features=bus", "--set", "bus.mode=peer")
    proc(3, "python", "-m", "shared.apps.operations", "health", "--self")
    proc(12, "/usr/bin/python", "-m", "shared.cli", "service", "tracker")
    (tmp_path / "self").mkdir()
    assert own_service(tmp_path) == ("fusion", "deploy/services/fusion.yaml", ["features=bus", "bus.mode=peer"])
    assert service_command(["python", "-m", "shared.cli", "service", "tracker"]) == ("tracker", None, [])
    assert service_command(["grep", "service", "fusion"]) is None
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no `d3f service` process found under"):
        own_service(empty)
    assert env_overrides({"D3F_SET": " bus.auth=tls ;; rig=lab;"}) == ["bus.auth=tls", "rig=lab"]
    monkeypatch.setenv("D3F_SET", "rig=lab;bus.mode=peer;features=bus")
    assert bus_from(None, [], None)[0] == "lab" and bus_from(None, ["rig=other"], None)[0] == "other"

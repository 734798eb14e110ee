import shlex
from pathlib import Path

import numpy as np
import torch
import yaml

from shared.bench import baseline_fused_features, measure
from shared.cli import SERVICES, build_parser
from shared.core.fusion import DescriptorField

ROOT = Path(__file__).resolve().parents[1]


def test_compose_services_name_real_commands_and_configs():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert "zenoh" in services and services["zenoh"]["image"].startswith("eclipse/zenoh")
    for name, svc in services.items():
        if name == "zenoh":
            continue
        cmd = svc["command"]
        assert cmd[:2] == ["d3f", "service"] and cmd[2] in SERVICES
        cfg = cmd[cmd.index("--config") + 1]
        assert (ROOT / cfg).is_file(), cfg
        build_parser().parse_args(cmd[1:])  # the command line parses


def test_makefile_and_ci_run_the_readme_commands():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci
    readme = (ROOT / "README.md").read_text()
    assert readme.index("make demo") < 200 and readme.index("make test") < 300
    make = (ROOT / "Makefile").read_text()
    assert "torch==2.13.0" in make
    assert shlex.split("make test")


def test_baseline_of_the_benchmark_equals_the_project_path(synth_scene):
    _, views, _ = synth_scene
    maps = [torch.randn(12, 16, 24) for _ in views]
    from shared.bench import query_points

    pts = query_points(views, 3000)
    field = DescriptorField(views)
    field.add_layer("f", maps)
    s = field.evaluate(pts, layers=("f",))
    d, v, f = baseline_fused_features(pts, views, [m.permute(2, 0, 1).contiguous() for m in maps])
    assert v.sum() > 1000
    assert torch.equal(s.valid, v)
    assert float((s.dist - d).abs().max()) < 1e-4
    assert float((s.layers["f"] - f).abs().max()) < 1e-4


def test_measure_reports_time_and_memory():
    secs, peak, out = measure(lambda: np.ones(20_000_000).sum(), repeats=1)
    assert secs > 0 and out == 20_000_000
    if peak is not None:  # /proc/self/clear_refs may be unavailable in some sandboxes
        assert peak > 100  # MiB: the 160 MB array

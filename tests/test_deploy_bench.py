import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from shared.apps.bench.common import baseline_fused_features
from shared.cli import build_parser
from shared.apps.manifests import manifests
from shared.core.fusion import DescriptorField

ROOT = Path(__file__).resolve().parents[1]


def test_compose_services_name_real_commands_and_configs():
    """The router is zenohd; the rest run `d3f` (tests/test_deploy_compose.py checks each in depth)."""
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    for name, svc in services.items():
        if name == "router":
            continue
        cmd = svc["command"]
        assert cmd[0] == "d3f", name
        if cmd[1] == "service" and cmd[2] not in manifests():
            continue  # a service of another checkout: test_deploy_compose.py reports it as skipped
        build_parser().parse_args(cmd[1:])  # the command line parses


def _make_rules(text: str) -> dict[str, tuple[list[str], list[str]]]:
    """Makefile target → (prerequisites, recipe lines in order, comments dropped). Variable assignments
    (`:=`, `?=`, `=`) are not rules."""
    rules, current = {}, None
    for line in text.splitlines():
        if line.startswith("\t"):
            if current is not None and line.strip() and not line.strip().startswith("#"):
                rules[current][1].append(line.strip())
            continue
        m = re.match(r"^([^\s#:=][^:=]*):(?![:=])(.*)$", line)
        if m:
            current = m.group(1).strip()
            rules[current] = (m.group(2).split(), [])
        elif line.strip() and not line.startswith("#"):
            current = None
    return rules


def test_ci_runs_exactly_make_test():
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    commands = [ln for ln in lines if ln and not ln.startswith("#") and not re.match(r"(set|cd)\b", ln)]
    assert commands == ["make test"]


def test_make_test_runs_pytest_on_tests_after_installing():
    rules = _make_rules((ROOT / "Makefile").read_text())
    prereqs, recipe = rules["test"]
    assert "$(STAMP)" in prereqs  # creates and fills .venv first
    assert len(recipe) == 1
    tokens = shlex.split(recipe[0])
    m = tokens.index("-m")
    assert tokens[m - 1] == "$(PY)" and tokens[m + 1] == "pytest"
    args = tokens[m + 2:]
    # Options and their values (-n $(TEST_WORKERS), --dist loadfile) aside, the one path is tests/.
    paths = [t for i, t in enumerate(args) if not t.startswith("-") and not (i and args[i - 1] in ("-n", "--dist"))]
    assert [t.rstrip("/") for t in paths] == ["tests"]
    assert args[args.index("--dist") + 1] == "loadfile"  # a file's module fixtures are built once


def test_make_installs_the_cpu_torch_before_the_project():
    rules = _make_rules((ROOT / "Makefile").read_text())
    _, recipe = rules["$(STAMP)"]
    installs = [shlex.split(line) for line in recipe if "install" in line.split()]
    torch_at = [i for i, t in enumerate(installs) if "torch==2.13.0" in t]
    project_at = [i for i, t in enumerate(installs) if "-e" in t and t[t.index("-e") + 1].startswith(".")]
    assert torch_at and project_at and torch_at[0] < project_at[0]
    assert "$(STAMP)" in rules["demo"][0]


def test_readme_opens_with_the_setup_commands():
    readme = (ROOT / "README.md").read_text()
    first_block = re.search(r"^```\w*\n(.*?)^```", readme, re.S | re.M)
    assert first_block and first_block.start() < readme.index("\n## ")  # before the first section
    commands = [ln.split("#")[0].strip() for ln in first_block.group(1).splitlines()]
    assert "make demo" in commands and "make test" in commands
    rules = _make_rules((ROOT / "Makefile").read_text())
    assert {"demo", "test"} <= set(rules)


def test_baseline_of_the_benchmark_equals_the_project_path(synth_scene):
    _, views, _ = synth_scene
    maps = [torch.randn(12, 16, 24) for _ in views]
    from shared.apps.bench.common import query_points

    pts = query_points(views, 3000)
    band = _band_points(views, 200)
    field = DescriptorField(views)
    field.add_layer("f", maps)
    maps_chw = [m.permute(2, 0, 1).contiguous() for m in maps]
    for p in (pts, band):
        s = field.evaluate(p, layers=("f",))
        d, v, f = baseline_fused_features(p, views, maps_chw)
        assert v.sum() > 0.3 * len(p)
        assert torch.equal(s.valid, v)
        assert float((s.dist - d).abs().max()) < 1e-4
        assert float((s.layers["f"] - f).abs().max()) < 1e-4
    # Both count a view through the half-pixel band around its image, where its map fades to zero padding.
    one = DescriptorField(views[:1])
    one.add_layer("f", maps[:1])
    d, v, f = baseline_fused_features(band[:200], views[:1], maps_chw[:1])
    s = one.evaluate(band[:200], layers=("f",))
    assert v.float().mean() > 0.8 and torch.equal(s.valid, v)
    assert float((s.layers["f"] - f).abs().max()) < 1e-4


def _band_points(views, per_view: int, seed: int = 0) -> torch.Tensor:
    """Per view, points (per_view, 3) world metres on the observed depth of a border pixel, at pixel
    coordinates in the half-pixel band outside the edge pixel centres (u ∈ (−0.5, 0) or (W−1, W−0.5),
    likewise v); (K·per_view, 3) in view order."""
    rng = np.random.default_rng(seed)
    out = []
    for view in views:
        h, w = view.depth_m.shape
        rows, cols = np.nonzero(view.depth_m > 0)
        border = (rows == 0) | (rows == h - 1) | (cols == 0) | (cols == w - 1)
        pick = rng.choice(np.flatnonzero(border), per_view)
        r, c = rows[pick].astype(float), cols[pick].astype(float)
        off = rng.uniform(0.05, 0.45, per_view)
        u = np.where(c == 0, c - off, np.where(c == w - 1, c + off, c))
        v = np.where(r == 0, r - off, np.where(r == h - 1, r + off, r))
        z = view.depth_m[rows[pick], cols[pick]]
        k = view.intrinsics
        cam = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], 1)
        c2w = np.linalg.inv(view.world_to_camera)
        out.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
    return torch.tensor(np.concatenate(out), dtype=torch.float32)


def test_measure_reports_time_and_memory():
    """`measure` as `d3f bench` runs it: in a process of its own. In a test worker another test's leftover
    thread (a session's, a supervisor's) can free memory while the array is resident, which hides it from the
    high-water mark; `make bench` has no such neighbours."""
    code = ("import json, numpy as np; from shared.apps.bench.common import measure; "
            "s, p, o = measure(lambda: np.ones(20_000_000).sum(), repeats=3); "
            "print(json.dumps([s, p, float(o)]))")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    secs, peak, out = json.loads(run.stdout.strip().splitlines()[-1])
    assert secs > 0 and out == 20_000_000
    if peak is not None:  # /proc/self/clear_refs may be unavailable in some sandboxes
        assert peak > 100  # MiB: the 160 MB array


def test_descriptor_benchmark_skips_without_data(tmp_path, capsys):
    from shared.apps import bench

    results = bench.run("descriptor", data=str(tmp_path / "absent"))
    assert "absent" in results["descriptor"]["skipped"]
    bench.print_results(results)
    assert "descriptor: skipped" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.realdata
def test_descriptor_benchmark_on_7scenes(seven_scenes, seven_scenes_descriptors, capsys, monkeypatch):
    """The quick suite (every 8th pair): daisy and classical on the same pairs, with their ratios. The
    evaluation itself is the one the session already ran with these very arguments (the DAISY correspondence
    test reads it too); any other call runs for real."""
    from shared.apps import bench
    from shared.perception import descriptor_eval
    from tests.conftest import QUICK_DESCRIPTOR_EVAL as Q

    pairs, scores, disagreement = seven_scenes_descriptors
    real, used = descriptor_eval.evaluate_pairs, []

    def evaluate_pairs(root, pairs_, backends, n=1000, tol_px=20.0, **kw):
        if (Path(root) == Path(seven_scenes) and list(pairs_) == list(pairs) and n == Q["n"] and tol_px == Q["tol_px"]
                and not kw and {k: type(v).__name__ for k, v in backends.items()} ==
                {"daisy": "DaisyFeatures", "classical": "ClassicalFeatures"}):
            used.append(True)
            return scores, disagreement
        return real(root, pairs_, backends, n=n, tol_px=tol_px, **kw)

    monkeypatch.setattr(descriptor_eval, "evaluate_pairs", evaluate_pairs)
    results = bench.run("descriptor", quick=True, data=str(seven_scenes))
    assert used == [True]  # the benchmark asked for exactly the session's evaluation
    de = results["descriptor"]
    assert de["pairs"] >= 10 and set(de["backends"]) == {"daisy", "classical"}
    d, c = de["backends"]["daisy"], de["backends"]["classical"]
    assert d["channels"] == 202 and c["channels"] == 33
    assert d["within_20px"] > 1.5 * c["within_20px"]
    assert de["daisy_vs_classical"]["accuracy_ratio"] == pytest.approx(d["within_20px"] / c["within_20px"])
    bench.print_results(results)
    out = capsys.readouterr().out
    assert "daisy vs classical" in out and "pose-verified" in out


@pytest.mark.skipif(torch.cuda.is_available(), reason="with a GPU this would run the benchmark itself")
def test_gpu_benchmark_says_plainly_there_is_no_gpu_and_succeeds(capsys):
    from shared.cli import main

    assert main(["bench", "gpu"]) == 0
    out = capsys.readouterr().out
    assert "gpu: skipped: no CUDA device" in out


def test_keypoint_agreement_measures_distance_to_the_box_paths_accepted_points():
    from shared.apps.bench.fusion_set import keypoint_agreement
    from shared.core.keypoints import KeypointResult

    rng = np.random.default_rng(0)
    acc = {1: rng.uniform(0, 0.1, (500, 3)).astype(np.float32), 2: rng.uniform(0, 0.1, (300, 3)).astype(np.float32)}
    box = KeypointResult(np.concatenate([acc[1][:20], acc[2][:20]]), np.repeat([1, 2], 20), None, 0, {1: 500, 2: 300},
                         acc)
    off = acc[2][:10] + np.float32([0.002, 0, 0])  # 2 mm off the accepted points of instance 2
    new = KeypointResult(np.concatenate([acc[1][100:110], off]), np.repeat([1, 2], 10), None, 0, {1: 10, 2: 10},
                         {1: acc[1][100:110], 2: off})
    a = keypoint_agreement(new, box)
    assert a["same_instances"] and a["instances_new"] == [1, 2]
    assert a["per_instance"][1]["max_mm"] == 0 and a["per_instance"][1]["accepted_exact"] == 1.0
    r = a["per_instance"][2]
    assert 0 < r["max_mm"] <= 2.0 + 1e-3 and r["accepted_exact"] == 0.0
    assert a["max_mm"] == r["max_mm"] and a["within_1mm"] == pytest.approx((1.0 + r["within_1mm"]) / 2)

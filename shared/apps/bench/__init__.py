"""Benchmarks (`d3f bench SUITE`, `make bench`): figures of the project's paths and ratios against baselines run in
the same process. common.py: measuring and the baselines; suites.py: one micro-benchmark per library;
fusion_set.py: one frame set through fusion; pipeline.py: the services over Zenoh; contention.py: fusion beside
busy neighbours; report.py: the tables."""

from __future__ import annotations

import platform

import torch

from shared.apps.bench.pipeline import bench_pipeline
from shared.apps.bench.report import print_results
from shared.apps.bench.suites import (bench_descriptor, bench_fusion, bench_gpu, bench_perception, bench_planning,
                                 bench_recording, bench_sim, bench_tracking)

__all__ = ["run", "print_results"]


def run(suite: str, quick: bool = False, reference: bool = False, data: str | None = None,
        variants: list[str] | None = None) -> dict:
    """`reference` and `data` are for the descriptor suite: add dense RootSIFT; the 7-Scenes folder;
    `variants` for the pipeline suite (`PIPELINE_VARIANTS`)."""
    results = {"machine": {"python": platform.python_version(), "torch": torch.__version__,
                           "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()}}
    if suite in ("fusion", "all"):
        results["fusion"] = bench_fusion(quick)
    if suite in ("sim", "all"):
        results["sim"] = bench_sim(quick)
    if suite in ("perception", "all"):
        results["perception"] = bench_perception(quick)
    if suite in ("planning", "all"):
        results["planning"] = bench_planning(quick)
    if suite in ("descriptor", "all"):
        results["descriptor"] = bench_descriptor(quick, reference, data)
    if suite in ("tracking", "all"):
        results["tracking"] = bench_tracking(quick)
    if suite in ("recording", "all"):
        results["recording"] = bench_recording(quick)
    if suite in ("pipeline", "all"):
        results["pipeline"] = bench_pipeline(quick, variants=variants)
    if suite in ("gpu", "all"):
        results["gpu"] = bench_gpu(quick)
    return results

"""Printing the benchmarks' results as tables."""

from __future__ import annotations

import os

from shared.apps.bench.fusion_set import FUSION_SET_STAGES
from shared.apps.bench.pipeline import PIPELINE_TARGETS


def print_results(results: dict) -> None:
    m = results["machine"]
    print(f"machine: {m['cpu']}, {m['threads']} threads, torch {m['torch']}")
    fu = results.get("fusion")
    if fu:
        print(f"\nfusion: {fu['views']} views of {fu['image'][0]}×{fu['image'][1]}, "
              f"{fu['points_per_call']} points per call, feature maps 48×64 (1/10)")
        print(f"{'C':>6} {'baseline pts/s':>15} {'project pts/s':>14} {'speedup':>8} {'fp16 pts/s':>11} "
              f"{'bf16 pts/s':>11} {'base MiB':>9} {'proj MiB':>9} {'mem ratio':>9} {'max |Δf|':>9}")
        for c in fu["cases"]:
            mr = f"{c['memory_ratio']:.3f}" if c["memory_ratio"] is not None else "n/a"
            bm = f"{c['baseline_peak_mib']:.0f}" if c["baseline_peak_mib"] is not None else "n/a"
            pm = f"{c['project_peak_mib']:.0f}" if c["project_peak_mib"] is not None else "n/a"
            print(f"{c['channels']:>6} {c['baseline_points_per_s']:>15,.0f} {c['project_points_per_s']:>14,.0f} "
                  f"{c['speedup']:>7.1f}× {c['project_float16_points_per_s']:>11,.0f} "
                  f"{c['project_bfloat16_points_per_s']:>11,.0f} {bm:>9} {pm:>9} {mr:>9} "
                  f"{c['max_abs_diff_feats']:>9.1e}")
        print(f"distance + masks: {fu['distance_and_masks_points_per_s']:,.0f} points/s")
        k = fu["keypoints"]
        print(f"keypoints: {k['per_instance']} per instance for {k['instances']} instances in {k['seconds']:.3f} s, "
              f"{k['evaluated_points']:,} field evaluations vs {k['dense_1mm_grid_points']:,} for a dense 1 mm grid "
              f"({k['evaluation_ratio']:.0f}× fewer)")
    sim = results.get("sim")
    if sim:
        print(f"\nsim: physics {sim['physics_steps_per_s']:,.0f} steps/s (dt {sim['timestep_s']} s); step + render of "
              f"4 cameras at 640×480 (RGB, depth, segmentation): {sim['frame_sets_per_s_4x640x480_rgb_depth_seg']:.2f} "
              f"frame sets/s")
        print(f"IK: median {sim['ik_median_ms']:.2f} ms, p99 {sim['ik_p99_ms']:.1f} ms, "
              f"{sim['ik_success_rate'] * 100:.1f} % of random reachable targets")
    per = results.get("perception")
    if per:
        print(f"\nperception on {per['image'][0]}×{per['image'][1]}: daisy {per['daisy_images_per_s']:.2f} images/s, "
              f"classical {per['classical_images_per_s']:.2f} images/s; DINOv2 ViT-S/14 {per['dinov2_vit_s14_images_per_s']:.3f} images/s, ViT-L/14 "
              f"{per['dinov2_vit_l14_images_per_s']:.3f} images/s (random weights, maps "
              f"{per['dinov2_vit_l14_map']})")
        if "grounded_sam_tiny_vitb_images_per_s" in per:
            print(f"Grounded-SAM (Grounding-DINO tiny + SAM ViT-B, random weights, "
                  f"{per['grounded_sam_instances']} boxes): {per['grounded_sam_tiny_vitb_images_per_s']:.3f} images/s")
        mc = per["mask_consensus"]
        print(f"masks: cross-view consensus {mc['consensus_s']:.3f} s, geometry backend {mc['geometry_masks_s']:.3f} s, "
              f"consensus + fusion + keypoints {mc['consensus_fusion_keypoints_s']:.3f} s per 4-view frame set")
    pl = results.get("planning")
    if pl:
        print(f"\nplanning ({pl['keypoints_per_instance']} keypoints per instance, CEM, IK safety checks):")
        for name, c in pl.items():
            if not isinstance(c, dict) or name == "gnn":
                continue
            pred = f"{c['rms_px_predicted']:.1f}" if c["rms_px_predicted"] is not None else "n/a"
            print(f"  {name}: {c['ms_per_step_median']:.0f} ms per MPC step (min {c['ms_per_step_min']:.0f}), "
                  f"{c['samples']} samples × {c['iterations']} iterations, {c['actions']} actions, RMS "
                  f"{c['rms_px_now']:.1f} → {pred} px predicted")
        g = pl.get("gnn")
        if g:
            print(f"  GNN rollout ({g['keypoints']} keypoints + pusher, hidden {g['config']['hidden']}, "
                  f"{g['config']['layers']} layers, random weights): {g['batch_1_steps_per_s']:.0f} steps/s for one "
                  f"scene, {g['batch_64_steps_per_s']:.1f} steps/s for 64 candidate scenes "
                  f"({g['batch_64_scene_steps_per_s']:.0f} scene-steps/s)")
            if "planner_learned_push_ms_per_step" in g:
                print(f"  planner with the learned push model (16 samples × 2 iterations, 1 push): "
                      f"{g['planner_learned_push_ms_per_step']:.0f} ms per MPC step ({g['planner_learned_push_status']})")
    de = results.get("descriptor")
    if de and "skipped" in de:
        print(f"\ndescriptor: skipped: {de['skipped']}")
    elif de:
        print(f"\ndescriptor correspondence on 7-Scenes: {de['pairs']} pairs {de['gap_frames']} frames apart, "
              f"{de['points_per_pair']} points each, nearest neighbour over the whole target map; "
              f"{de['pose_verified_pairs']} pairs whose poses agree with the images within "
              f"{de['pose_verified_px']:.0f} px (median disagreement over all pairs "
              f"{de['pose_disagreement_median_px']:.1f} px)")
        print(f"{'backend':>10} {'channels':>9} {'images/s':>9} {'within 20 px':>13} {'pose-verified':>14}")
        for name, b in de["backends"].items():
            pv = f"{b['within_20px_pose_verified'] * 100:.1f} %" if b["within_20px_pose_verified"] is not None else "n/a"
            print(f"{name:>10} {b['channels']:>9} {b['images_per_s']:>9.2f} {b['within_20px'] * 100:>11.1f} % {pv:>14}")
        r = de["daisy_vs_classical"]
        print(f"daisy vs classical: {r['accuracy_ratio']:.2f}× the accuracy, {r['speed_ratio']:.2f}× the images/s")
    if results.get("pipeline"):
        print_pipeline(results["pipeline"])
    if results.get("gpu"):
        print_gpu(results["gpu"])
    tr = results.get("tracking")
    if tr:
        print(f"\ntracking: {tr['instances']} instances × {tr['keypoints'] // tr['instances']} keypoints, "
              f"{tr['channels']}-channel features, {tr['frames']} frames of {tr['per_frame_motion']} per object "
              f"(median of {tr['frames'] * tr['repeats']} runs each)")
        print(f"{'':>22} {'ms/frame':>9} {'final err mm':>13} {'mean err mm':>12}")
        print(f"{'project (LM)':>22} {tr['project_ms_per_frame']:>9.0f} {tr['project_final_error_mm']:>13.2f} "
              f"{tr['project_mean_error_mm']:>12.2f}")
        print(f"{'original (Adam ×100)':>22} {tr['original_ms_per_frame']:>9.0f} {tr['original_final_error_mm']:>13.2f} "
              f"{tr['original_mean_error_mm']:>12.2f}")
        print(f"speedup {tr['speedup']:.1f}×; project iterations per frame "
              f"{[r['project_iterations'] for r in tr['per_frame']]}")
    rc = results.get("recording")
    if rc:
        print(f"\nrecording over loopback: {rc['cameras']} cameras of {rc['image'][0]}×{rc['image'][1]} RGB + float32 "
              f"depth ({rc['frame_set_mb']:.1f} MB per frame set), blocking publisher as fast as it goes, fsync per chunk")
        for r in rc["throughput"]:
            print(f"  {r['compression']:>5}: {r['mb_per_s']:.0f} MB/s, {r['frame_sets_per_s']:.1f} frame sets/s, "
                  f"{r['samples_written']}/{r['samples_sent']} samples written ({r['dropped']} dropped), "
                  f"file {r['file_mb']:.0f} MB for {r['payload_mb']:.0f} MB")
        su = rc["sustained"]
        print(f"  sustained, zstd, paced at {su['rate_hz']:.1f} frame sets/s for {su['frame_sets']} sets "
              f"({su['seconds'] - su['drain_s']:.0f} s): {su['dropped']} dropped, at most {su['max_queued_mb']:.0f} MB "
              f"waiting (bound {su['max_queue_mb']:.0f} MB), on disk {su['drain_s']:.2f} s after the last put")
        rp = rc["replay"]
        print(f"  replay at full speed: {rp['frame_sets_per_s']:.1f} frame sets/s ({rp['mb_per_s']:.0f} MB/s), "
              f"{rp['received']}/{rp['samples']} received")
        q = rc["query"]
        print(f"  queries on a {q['minutes']:.0f}-minute live recording ({q['samples']:,} samples, {q['file_mb']:.0f} MB): "
              f"1 s range ({q['samples_per_1s_range']} samples) median {q['range_query_median_ms']:.1f} ms, "
              f"p95 {q['range_query_p95_ms']:.1f} ms; latest of {q['latest_keys']} keys {q['latest_query_ms']:.1f} ms; "
              f"same range from the closed file {q['file_range_read_median_ms']:.1f} ms")


def print_fusion_set(fs: dict) -> None:
    print(f"  fusion of one frame set ({fs['cameras']} cameras of {fs['image'][0]}×{fs['image'][1]}, the simulated "
          f"tabletop, {len(fs['instances'])} instances × {fs['per_instance']} keypoints, sim-oracle masks): CPU ms "
          f"(time.process_time, one thread), median of {fs['repeats']} sets, box path (before) → surface-seeded "
          f"path (after)")
    for feats, c in fs["cases"].items():
        b, s = c["box"]["stages_ms"], c["surface"]["stages_ms"]
        what = "the pool's DAISY FeatureMaps (features: bus)" if feats == "bus" else "fused colour (features: color)"
        print(f"   descriptors {what}: total {b['total']:.0f} → {s['total']:.0f} ms ({c['ratio']:.1f}× less); "
              + ", ".join(f"{k} {b[k]:.0f} → {s[k]:.0f}" for k in FUSION_SET_STAGES)
              + f"; field evaluations {c['box']['evaluated_points']:,} → {c['surface']['evaluated_points']:,} points")
        a = c["agreement"]
        per = a["per_instance"].values()
        exact = [r["accepted_exact"] for r in per if "accepted_exact" in r]
        print(f"    agreement: instances {a['instances_box']} → {a['instances_new']} (same: {a['same_instances']}); "
              f"every keypoint within {a['max_mm']:.3f} mm of a point the box path accepts for its instance "
              f"({100 * a['within_1mm']:.1f} % within 1 mm); " + (f"{100 * min(exact):.1f} % of the accepted points are "
              "the box path's; " if exact else "") + "spread (p99 distance of the box path's points to the nearest "
              "keypoint) " + ", ".join(f"{r['spread_p99_box_mm']:.1f} → {r['spread_p99_new_mm']:.1f}" for r in per)
              + " mm; candidates " + ", ".join(f"{r['candidates_box']} → {r['candidates_new']}" for r in per))


def print_gpu(g: dict) -> None:
    if "skipped" in g:
        print(f"\ngpu: skipped: {g['skipped']}")
        return
    print(f"\ngpu ({g['device']}): DINOv2 ViT-L/14 float16 (random weights from a Dinov2Config of ViT-L/14's size) "
          f"{g['dinov2_vit_l14_fp16_images_per_s']:.1f} images/s on {g['image'][0]}×{g['image'][1]} (maps "
          f"{'×'.join(map(str, g['dinov2_map']))}, copied to the host); fusion of a 4-camera frame set with those maps "
          f"(sim-oracle masks, {g['fusion_cuda_keypoints']} keypoints): {g['fusion_cuda_sets_per_s']:.1f} sets/s on the "
          f"GPU, {g['fusion_cpu_sets_per_s']:.1f} sets/s on the CPU in one thread")


def _stage_line(what: str, r: dict, target_ms: float | None = None) -> str:
    if not r.get("count"):
        return f"    capture→{what}: none arrived"
    line = (f"    capture→{what}: {r['per_s']:.2f}/s ({r['count']} captures), median {r['median_ms']:.0f} ms, "
            f"p95 {r['p95_ms']:.0f} ms" + (f" (target: median < {target_ms:.0f} ms)" if target_ms else ""))
    if "transport_median_ms" in r:
        p = r["parts_median_ms"]
        line += (f"; transport {r['transport_median_ms']:.1f} ms = {100 * r['transport_share']:.1f} % (target < "
                 f"{100 * PIPELINE_TARGETS['transport_share']:.0f} %) over {r['split_sets']} sets: last input "
                 f"{', '.join(f'{k} ×{v}' for k, v in sorted(r['last_input'].items()))}, its transport before the "
                 f"stage {p['input transport before the stage (last input)']:.1f}, → stage "
                 f"{p['last input → stage (send, receive, decode)']:.1f}, stage waiting {p['stage waiting']:.0f}, "
                 f"compute {p['stage compute']:.0f}, → consumer "
                 f"{p['stage → consumer (encode, send, receive, decode)']:.1f} ms")
    return line


def print_pipeline(pl: dict) -> None:
    t = pl["targets"]
    print(f"\npipeline: {pl['cameras']} cameras of {pl['image'][0]}×{pl['image'][1]} at {pl['camera_rate_hz']:g} Hz, "
          f"{pl['backend']} workers, features as {pl['feature_dtype']}, fusion (features: bus, masks: bus) and "
          f"tracker; load average {pl['load_average_1min_at_start']:.1f} on {os.cpu_count()} CPUs at the start "
          f"(service logs in {pl['logs']})")
    print(f"  targets: {t['sets_per_s']:g} frame sets/s (the cameras' rate) with 1 and 2 workers; capture→tracks "
          f"median < {t['tracks_median_ms']:.0f} ms; transport < {100 * t['transport_share']:.0f} % of end to end")
    print("  (the KeypointSet reaches the tracker off the tracks' critical path: it is the reference tracks follow)")
    for stride, c in pl.get("stage_cpu_ms", {}).items():
        print(f"  CPU per stage, one thread, DAISY stride {stride} (maps {'×'.join(map(str, c['map_cells']))}, "
              f"{c['feature_map_mib']:.2f} MiB): DAISY {c['daisy_per_image']:.0f} ms per image; FeatureMap encode "
              f"{c['feature_map_encode']:.1f}, decode {c['feature_map_decode']:.1f} ms; frame encode "
              f"{c['frame_encode']:.1f}, decode {c['frame_decode']:.1f} ms; fusion {c['fusion_per_set']:.0f} ms per "
              f"set; tracker {c['tracker_bus_per_set']:.0f} ms per set with the pool's maps, "
              f"{c['tracker_daisy_per_set']:.0f} ms computing DAISY itself")
    if pl.get("fusion_set"):
        print_fusion_set(pl["fusion_set"])
    for vname, var in pl["variants"].items():
        print(f"  variant {vname}: {var['about']} (DAISY stride {var['stride']}, tracker {' '.join(var['tracker'])})")
        for n, phases in var["workers"].items():
            for name, r in phases.items():
                if name == "warm_up_s":
                    continue
                if "latency_median_ms" not in r:
                    print(f"   {n} worker(s), {name}: no results")
                    continue
                print(f"   {n} worker(s), {name}: {r['sets_per_s']:.2f} frame sets/s through the pool "
                      f"({r['frames_per_s']:.1f} frames/s, {r['sets_complete']}/{r['sets_sent']} sets complete, "
                      f"{r['duplicates']} duplicates; load average {r['load_average_1min_at_end']:.1f} at the end)")
                print(f"    capture→features median {r['latency_median_ms']:.0f} ms, p95 {r['latency_p95_ms']:.0f} ms "
                      f"(compute {r['compute_median_ms']:.0f}, waiting {r['queue_median_ms']:.0f}, transport "
                      f"{r['transport_median_ms']:.1f} ms = {100 * r['transport_share']:.1f} %): " + ", ".join(
                          f"{k} {v:.1f}" for k, v in r["transport_parts_median_ms"].items()))
                print(_stage_line("keypoints", r["keypoints"]))
                print(_stage_line("tracks", r["tracks"], t["tracks_median_ms"]))
                print(f"    frame {r['frame_mib']:.2f} MiB, features {r['features_mib']:.2f} MiB; processes: " + ", ".join(
                    f"{k} {v['cpu_percent']:.0f} % CPU" + (f" ({v['cpu_ms_per_output']:.0f} ms/output)"
                                                           if "cpu_ms_per_output" in v else "")
                    + f" {v['rss_mib']:.0f} MiB" for k, v in r["processes"].items()))

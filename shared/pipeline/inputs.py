"""Inputs of the image stages, written once: the size limit every stage that takes images applies before it holds
one (`image_too_big`: the dispatcher, the extraction workers, fusion, the tracker), and for the frame-set
services (fusion, the tracker) a bus callback that files the rest into a `FrameSetAssembler` and the worker
loop's next complete set with the given-up ones reported. Pure: `report(key, text)` is the service's
`bus.report_error`."""

from __future__ import annotations

from typing import Callable

from shared.pipeline.frameset import FrameSetAssembler

Report = Callable[[str, str], None]


def _masks_hw(msg) -> tuple:
    return msg.label_map.shape[:2] if msg.label_map is not None else msg.probs.shape[1:3]


# part → (its image's (H, W), what a report calls the message, the unit of its grid)
_IMAGE_OF = {
    "rgbd": (lambda m: m.color.shape[:2], lambda m: f"camera {m.camera_id} frame {m.seq}", "pixels"),
    "masks": (_masks_hw, lambda m: f"camera {m.camera_id} masks {m.frame_seq}", "pixels"),
    "features": (lambda m: m.feats.shape[:2], lambda m: f"camera {m.camera_id} features {m.frame_seq}", "cells"),
}


def image_too_big(what: str, hw: tuple, max_pixels: int, unit: str = "pixels") -> str | None:
    """Why an image (or mask, or feature grid) of shape hw (H, W, ...) may not be held, or None."""
    n = int(hw[0]) * int(hw[1])
    if n > max_pixels:
        return f"{what}: {hw[0]}×{hw[1]} = {n} {unit} exceed max_image_pixels={max_pixels}; refused"
    return None


def filing_callback(assembler: FrameSetAssembler, part: str, max_pixels: int, report: Report):
    """A bus callback (key, msg) for one part ("rgbd" RgbdFrame, "masks" InstanceMasks, "features" FeatureMap):
    the message joins the frame set of its capture (`stamp_ns`: a feature map or a mask carries its frame's);
    one larger than max_pixels is reported on its own key and dropped."""
    if part not in _IMAGE_OF:
        raise ValueError(f"unknown frame-set part {part!r}; known: {sorted(_IMAGE_OF)}")
    hw_of, name_of, unit = _IMAGE_OF[part]

    def on_message(key: str, msg) -> None:
        problem = image_too_big(name_of(msg), hw_of(msg), max_pixels, unit)
        if problem:
            report(key, problem)
            return
        assembler.add(msg.stamp_ns, msg.camera_id, part, msg)

    return on_message


def next_frame_set(assembler: FrameSetAssembler, report: Report, where: str, timeout_s: float = 0.2):
    """The newest complete set as (stamp_ns, {(camera, part): msg}, complete_ns), or None after timeout_s; the
    sets given up since the last call are reported on `where` first (a silent camera is named, not waited for)."""
    item = assembler.take_timed(timeout_s=timeout_s)
    for gone in assembler.pop_incomplete():
        report(where, gone.describe())
    return item

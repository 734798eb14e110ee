"""The configuration of the sim service (services/sim): which task episode it plays, at which rates it
renders and reports, the noise of its depth, where the simulated arm stands."""

from __future__ import annotations

import dataclasses

from shared.config import BusConfig
from shared.robot import description as gen3


@dataclasses.dataclass
class SimServiceConfig:
    rig: str = "default"
    threads: int = 1  # CPU threads of its numeric pools (torch, OpenMP, OpenCV): see shared.node.thread_budget
    arm_id: str = "gen3"
    task: str = "rearrange"  # rearrange, push, debris or mug-upright (shared.sim.tasks)
    seed: int = 0  # the episode: its objects, layout and goal
    goal_style: str = "same"  # same, other-instances, color-shift, sketch or painterly
    camera_rate_hz: float = 1.0  # 0: no cameras (an arm-only simulation)
    max_target_age_s: float = 0.2  # older joint targets are dropped, like a real arm's command timeout
    state_rate_hz: float = 50.0  # the simulated arm's state messages per second
    depth_noise_std_m: float = 0.0  # depth noise at 1 m (grows with the square of the distance)
    depth_hole_fraction: float = 0.0  # fraction of pixels without depth
    publish_masks: bool = True  # the simulator's segmentation as InstanceMasks labelled sim-oracle
    # Where the simulated arm really stands (the arm service's config holds its calibration of this).
    arm_base_xyz_m: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_XYZ_M))
    arm_base_rpy_rad: list = dataclasses.field(default_factory=lambda: list(gen3.DEFAULT_BASE_RPY_RAD))
    max_frame_sets: int = 0  # 0 = until stopped
    score_period_s: float = 5.0  # how often the episode's ground-truth IoU is published (0: only at the end)
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)

"""Arm service: config → session → the arm stage (shared/pipeline/arm.py) at the configured rate.

Runs at the robot. Commands, the safety layer, the watchdog and the operator channel live in the stage; this
process owns the session, the heartbeats and the signals."""

from __future__ import annotations

import threading

from shared.bus import Bus
from shared import keys
from shared.messages import ArmState
from shared.node import Node, service_main
from shared.pipeline.arm import ArmService, ArmServiceConfig, StartupEstops


def run(cfg: ArmServiceConfig, stop: threading.Event, bus: Bus | None = None) -> None:
    node = Node("arm", cfg.rig, cfg.bus, bus=bus)
    service = None
    try:
        if cfg.backend.get("type") == "sim":
            # The measured state is an input like any other: silent for longer than the safety layer's
            # state timeout, the heartbeat says so (the controller holds the arm meanwhile).
            from shared.robot.safety import SafetyLimits

            node.subscribe(keys.hardware_state(cfg.rig, cfg.arm_id), lambda k, m: None, expected=ArmState,
                           input="hardware_state", stale_after_s=SafetyLimits(**cfg.limits).state_timeout_s)
        # Until the backend answers (the sim's first state, the robot's connection) no command is taken: the
        # heartbeat says `starting` rather than `ok`.
        node.starting(f"waiting for the {cfg.backend.get('type')} arm backend; commands are not taken yet "
                      f"(e-stops are, and engage at start)")
        early = StartupEstops(node.bus, cfg)
        service = ArmService(cfg, node.bus, stopping=stop)
        early.hand_over(service)
        node.set_status_hook(lambda: ("estop", service.ctl.estop.reason) if service.ctl.estop.engaged else None)
        node.ready()
        while not stop.is_set():
            service.step()
    except Exception as exc:
        node.fail(f"{type(exc).__name__}: {exc}")
        raise
    finally:
        if service is not None:
            service.close()
        node.close()


def main(argv: list[str] | None = None) -> int:
    return service_main("arm", ArmServiceConfig, run, argv)

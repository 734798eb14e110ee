"""Arm service: the Gen3 controller (trajectories, primitives) behind the safety layer; sim or Kortex backend."""

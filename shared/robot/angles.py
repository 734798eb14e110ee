"""Joint-angle conventions shared by the safety layer, the planners and the arm backends.

Joints 1, 3, 5 and 7 of the Gen3 turn without limit; 2, 4 and 6 are limited to less than ±π. The project
represents every joint by one *unwrapped* angle in radians: continuous joints carry their turns, so that a
motion from 3.1 rad to 3.3 rad is a 0.2 rad motion, never a jump to −3.0 rad. A backend whose hardware
reports angles modulo a full turn (Kortex: 0…360°) turns its readings into this convention with
`JointUnwrapper`; the first reading of a session is anchored in [−π, π) and every later one continues from the
one before it (the nearest turn), so the measured state, the trajectories planned from it and what is sent
back to the arm all compare the same angles.
"""

from __future__ import annotations

import math

import numpy as np

from shared.robot import description as gen3

TWO_PI = 2.0 * math.pi
# (7,) bool: the joints that turn without limit on the real arm.
CONTINUOUS = np.array([lim is None for lim in gen3.POSITION_LIMITS_RAD])


def wrap_to_pi(angle_rad):
    """Angles (rad) mapped into [−π, π)."""
    return (np.asarray(angle_rad, dtype=float) + math.pi) % TWO_PI - math.pi


def nearest_turn(q_rad, q_ref_rad) -> np.ndarray:
    """q (7,) rad with each continuous joint moved by whole turns to lie within π of q_ref (the same
    configuration of the arm, reached without an extra turn); limited joints are returned unchanged."""
    q = np.array(q_rad, dtype=float)
    ref = np.asarray(q_ref_rad, dtype=float)
    turns = np.round((ref - q) / TWO_PI)
    q[CONTINUOUS] += TWO_PI * turns[CONTINUOUS]
    return q


class JointUnwrapper:
    """Turns readings modulo a full turn into the project's unwrapped angles, one reading at a time.

    `update(q)` takes (7,) rad in any 2π range and returns (7,) unwrapped rad: limited joints in [−π, π)
    (their range is narrower than a turn, so that is unique), continuous joints the representative nearest
    to the previous reading. Between two readings a joint must move less than π, i.e. readings must come
    faster than π / velocity limit (about 2.2 s on the Gen3); the backends read at ≥ 100 Hz.
    """

    def __init__(self):
        self._prev: np.ndarray | None = None

    def reset(self) -> None:
        self._prev = None

    def update(self, q_rad) -> np.ndarray:
        q = wrap_to_pi(q_rad)
        if self._prev is not None:
            step = wrap_to_pi(q - self._prev)
            q = np.where(CONTINUOUS, self._prev + step, q)
        self._prev = q.copy()
        return q


def hardware_offsets(q_start_rad) -> np.ndarray:
    """(7,) rad to subtract from a trajectory that starts at q_start (unwrapped) so that its first sample
    lies in [−π, π) on every joint, the range a Kortex arm compares its position with, while the samples
    after it stay continuous (a motion through ±π continues past π instead of jumping by a turn)."""
    q0 = np.asarray(q_start_rad, dtype=float)
    return q0 - wrap_to_pi(q0)

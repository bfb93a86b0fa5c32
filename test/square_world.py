"""Ground truth shared by the small test worlds: square laps of unit steps, a left turn every ``side`` poses."""
from __future__ import annotations

import math
from typing import List

import gtsam


def square_laps(n: int, side: int) -> List[gtsam.Pose2]:
    """``n`` poses driving square laps of ``side`` unit steps per side, starting at the origin."""
    poses = [gtsam.Pose2()]
    for k in range(1, n):
        turn = math.pi / 2 if k % side == 0 else 0.0
        poses.append(poses[-1].compose(gtsam.Pose2(1.0, 0.0, 0.0)).compose(gtsam.Pose2(0.0, 0.0, turn)))
    return poses

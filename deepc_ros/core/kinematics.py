"""TEMPORARY (replaced when the data branch lands): kinematics re-exported from sim."""

from __future__ import annotations

import math

import numpy as np

from deepc_ros.sim.m545 import (  # noqa: F401  (temporary)
    JOINT_LIMITS,
    NOMINAL_SHOVEL_XZ,
    RECOMMENDED_CIRCLE,
    forward_kinematics,
    inverse_kinematics_2dof,
    nominal_pose,
    reachable_2dof,
)

#: Margin [rad] a reachable point keeps inside the boom and dipper ranges.
WORKSPACE_MARGIN = 0.05


def workspace_problem(points, margin: float = WORKSPACE_MARGIN) -> str:
    """'' when every shovel point (k, 2) is reachable by some pose of the arm (boom and dipper
    inside their ranges by `margin`, telescope and shovel anywhere in theirs), else what
    leaves the workspace: a coarse check that refuses references the machine cannot reach."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    strokes = np.linspace(JOINT_LIMITS[2][0], JOINT_LIMITS[2][1], 7)
    angles = np.linspace(JOINT_LIMITS[3][0], JOINT_LIMITS[3][1], 13)
    for x, z in pts:
        if not (math.isfinite(x) and math.isfinite(z)):
            return f"has a non-finite point ({x}, {z})"
        if not any(
            inverse_kinematics_2dof(x, z, s, a, margin) is not None
            for s in strokes
            for a in angles
        ):
            return f"leaves the machine's workspace at ({x:.2f}, {z:.2f}) m"
    return ""

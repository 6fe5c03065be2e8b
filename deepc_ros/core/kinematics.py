"""M545 arm geometry and kinematics in the cabin frame (no physics, no ROS).

Shared by the simulator (sim/m545.py), the baselines (joint-space PID), the data tools
(coverage in joint space) and the pipeline, so none of them needs the pymunk model for a
pose. Cabin frame: origin at the chassis reference point, x forward, z up.

Joints (order of every array, `JOINT_NAMES`): boom, dipper, telescope, shovel.

* boom ``q1`` [rad]: angle of the boom line (boom pivot -> dipper pivot) above the cabin x axis.
* dipper ``q2`` [rad]: dipper line at absolute angle ``q1 + q2 - pi/2``; ``q2 = 0`` is the dipper
  at right angles below the boom, positive opens (extends) the arm.
* telescope ``s`` [m]: prismatic stroke along the dipper line, 0 (retracted) ... 1.77.
* shovel ``q4`` [rad]: shovel line (shovel joint -> contact point) relative to the dipper line;
  0 is straight along the dipper; positive turns counter-clockwise in the side view.

Geometry (docs/design.md, from public M545 descriptions): boom 2.85 m; dipper pivot ->
telescope 1.5 m; telescope stroke 0-1.77 m; telescope -> shovel joint 0.53 m; shovel joint ->
contact point 0.9 m; boom pivot at (0.8, 1.2) m in the cabin frame.

Nominal pose and workspace (2-DOF defaults: telescope 0.8 m, shovel 0 rad): `nominal_pose()`
puts the shovel at (5.5, 0.5) m. A circle of radius 0.8 m about (5.5, 0.5) m stays more than
0.1 rad inside every joint range (also with the shovel frozen at -45 deg), so it is the
recommended reference; `reachable_2dof` says whether other points are.
"""

from __future__ import annotations

import math

import numpy as np

from deepc_ros.core.channels import JOINT_LIMITS as _JOINT_LIMITS
from deepc_ros.core.channels import JOINT_NAMES

# --- geometry (m, rad), cabin frame -----------------------------------------------------------
BOOM_PIVOT = (0.8, 1.2)
BOOM_LENGTH = 2.85
DIPPER_LENGTH = 1.5  # dipper pivot -> telescope at zero stroke
TELESCOPE_TO_SHOVEL = 0.53  # telescope end -> shovel joint
SHOVEL_LENGTH = 0.9  # shovel joint -> contact point
DIPPER_OFFSET = math.pi / 2  # dipper line angle = q1 + q2 - DIPPER_OFFSET
#: Joint ranges (lower, upper): rad, rad, m, rad.
JOINT_LIMITS = tuple(_JOINT_LIMITS[name] for name in JOINT_NAMES)  # in JOINT_NAMES order
#: Frozen telescope stroke [m] and shovel angle [rad] of the 2-DOF arm by default.
NOMINAL_TELESCOPE = 0.8
NOMINAL_SHOVEL = 0.0
#: Shovel point of `nominal_pose()` with the default frozen joints [m, cabin frame].
NOMINAL_SHOVEL_XZ = (5.5, 0.5)
#: A circle (centre [m], radius [m]) well inside the default 2-DOF workspace.
RECOMMENDED_CIRCLE = ((5.5, 0.5), 0.8)
#: Margin [rad] a reachable point keeps inside the boom and dipper ranges.
WORKSPACE_MARGIN = 0.05


def _link2(telescope_stroke, shovel_angle):
    """Dipper-pivot -> contact point vector in the dipper frame."""
    along = DIPPER_LENGTH + telescope_stroke + TELESCOPE_TO_SHOVEL
    return (
        along + SHOVEL_LENGTH * np.cos(shovel_angle),
        SHOVEL_LENGTH * np.sin(shovel_angle),
    )


def forward_kinematics(joint_positions) -> np.ndarray:
    """Shovel contact point (x, z) [m] in the cabin frame; `joint_positions` (..., 4)."""
    q = np.asarray(joint_positions, dtype=float)
    q1, q2, s, q4 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    t2 = q1 + q2 - DIPPER_OFFSET
    t4 = t2 + q4
    along = DIPPER_LENGTH + s + TELESCOPE_TO_SHOVEL
    x = BOOM_PIVOT[0] + BOOM_LENGTH * np.cos(q1) + along * np.cos(t2) + SHOVEL_LENGTH * np.cos(t4)
    z = BOOM_PIVOT[1] + BOOM_LENGTH * np.sin(q1) + along * np.sin(t2) + SHOVEL_LENGTH * np.sin(t4)
    return np.stack([x, z], axis=-1)


def inverse_kinematics_2dof(
    x, z, telescope_stroke=NOMINAL_TELESCOPE, shovel_angle=NOMINAL_SHOVEL, margin=0.0
):
    """Boom and dipper angles (q1, q2) that put the shovel at (x, z), or None.

    Telescope and shovel are fixed at the given values. Only the solution inside the joint
    ranges shrunk by `margin` [rad] counts (the arm has one elbow branch inside its ranges).
    """
    ax, az = _link2(telescope_stroke, shovel_angle)
    l2 = math.hypot(ax, az)
    phi = math.atan2(az, ax)
    dx, dz = x - BOOM_PIVOT[0], z - BOOM_PIVOT[1]
    cos_g = (dx * dx + dz * dz - BOOM_LENGTH**2 - l2 * l2) / (2 * BOOM_LENGTH * l2)
    if not -1.0 <= cos_g <= 1.0:
        return None
    for gamma in (-math.acos(cos_g), math.acos(cos_g)):
        q1 = math.atan2(dz, dx) - math.atan2(
            l2 * math.sin(gamma), BOOM_LENGTH + l2 * math.cos(gamma)
        )
        q2 = gamma + DIPPER_OFFSET - phi
        q2 = (q2 + math.pi) % (2 * math.pi) - math.pi
        if (
            JOINT_LIMITS[0][0] + margin <= q1 <= JOINT_LIMITS[0][1] - margin
            and JOINT_LIMITS[1][0] + margin <= q2 <= JOINT_LIMITS[1][1] - margin
        ):
            return q1, q2
    return None


def reachable_2dof(
    x, z, telescope_stroke=NOMINAL_TELESCOPE, shovel_angle=NOMINAL_SHOVEL, margin=WORKSPACE_MARGIN
):
    """Whether the shovel can reach (x, z) with boom and dipper only (arrays broadcast).

    `margin` [rad] keeps boom and dipper that far inside their ranges.
    """
    xs, zs = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
    out = np.array(
        [
            inverse_kinematics_2dof(a, b, telescope_stroke, shovel_angle, margin) is not None
            for a, b in zip(xs.ravel(), zs.ravel(), strict=True)
        ],
        dtype=bool,
    ).reshape(xs.shape)
    return bool(out) if out.ndim == 0 else out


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


def nominal_pose(telescope_stroke=NOMINAL_TELESCOPE, shovel_angle=NOMINAL_SHOVEL) -> np.ndarray:
    """Joint positions (4,) with the shovel at NOMINAL_SHOVEL_XZ (if reachable there)."""
    sol = inverse_kinematics_2dof(*NOMINAL_SHOVEL_XZ, telescope_stroke, shovel_angle)
    q1, q2 = sol if sol is not None else (0.5, 0.0)
    return np.array([q1, q2, telescope_stroke, shovel_angle])


def jacobian(joint_positions) -> np.ndarray:
    """d(x, z)/dq of the shovel point at `joint_positions` (..., 4): shape (..., 2, 4).

    Central differences of `forward_kinematics` (exact to ~1e-9 here): column j is how fast
    the shovel point moves per unit of joint j [m/rad, m/m].
    """
    q = np.asarray(joint_positions, dtype=float)
    h = 1e-6
    cols = []
    for j in range(4):
        dq = np.zeros(4)
        dq[j] = h
        cols.append((forward_kinematics(q + dq) - forward_kinematics(q - dq)) / (2 * h))
    return np.stack(cols, axis=-1)


__all__ = [
    "BOOM_LENGTH",
    "BOOM_PIVOT",
    "DIPPER_LENGTH",
    "DIPPER_OFFSET",
    "JOINT_LIMITS",
    "JOINT_NAMES",
    "NOMINAL_SHOVEL",
    "NOMINAL_SHOVEL_XZ",
    "NOMINAL_TELESCOPE",
    "RECOMMENDED_CIRCLE",
    "SHOVEL_LENGTH",
    "TELESCOPE_TO_SHOVEL",
    "WORKSPACE_MARGIN",
    "forward_kinematics",
    "inverse_kinematics_2dof",
    "jacobian",
    "nominal_pose",
    "reachable_2dof",
    "workspace_problem",
]

"""Excitation data from the simulator without ROS: core.excitation drives sim.m545.

`collect` runs what the excitation node and the data collector do on the machine (the node
answers every joint state with the next command; the collector stamps each message with the
time it arrives, here the simulated time), one period per command, and returns the recording
as `Series` (what a bag reader returns) and, with a directory, as a bag.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from deepc_ros.core.channels import JOINT_NAMES
from deepc_ros.core.excitation import Excitation, ExcitationConfig
from deepc_ros.core.kinematics import JOINT_LIMITS, inverse_kinematics_2dof
from deepc_ros.experiment.record import SimRecording
from deepc_ros.experiment.scenario import FROZEN, Scenario, ScenarioError
from deepc_ros.sim.m545 import M545Sim

#: Radius of the excitation's data ring, per DOF, in reference radii (cover_excitation).
COVER_FACTOR = {2: 1.0, 4: 1.6}
#: Ring shrink factors tried in turn when the ring leaves the workspace near its edge.
COVER_SHRINK = (1.0, 0.85, 0.7, 0.5)


def cover_excitation(center, radius, dof: int = 2, margin: float = 0.2, n: int = 8) -> dict:
    """ExcitationConfig fields whose slowly moving target circles a shovel-space circle.

    Waypoints alternate 1.2 and 0.75 times `radius` around `center` (inverse kinematics with
    the frozen telescope and shovel), so the data cover a ring about the circle -- the
    thesis's operational coverage and trajectory recognition guidelines. In 4-DOF the
    telescope and shovel targets alternate around their nominal values. The box holds the
    waypoints inside its guard band. ValueError if a waypoint is out of reach.
    """
    rows = []
    for k in range(n):
        th = 2 * math.pi * k / n
        f = 1.2 if k % 2 == 0 else 0.75
        x, z = center[0] + f * radius * math.cos(th), center[1] + f * radius * math.sin(th)
        q = inverse_kinematics_2dof(x, z, FROZEN[0], FROZEN[1], 0.05)
        if q is None:
            raise ValueError(f"point ({x:.2f}, {z:.2f}) m of the cover circle is out of reach")
        row = list(q)
        if dof == 4:
            row += [
                FROZEN[0] + 0.3 * (1 if k % 3 == 0 else -1 if k % 3 == 1 else 0),
                FROZEN[1] + 0.35 * (1 if k % 4 < 2 else -1),
            ]
        rows.append(row)
    wp = np.array(rows)
    lo, hi = wp.min(axis=0), wp.max(axis=0)
    pad = (hi - lo) * margin / (1 - 2 * margin) + 0.03
    limits = np.array(JOINT_LIMITS[: wp.shape[1]])
    return {
        "waypoints": tuple(tuple(float(v) for v in r) for r in wp),
        "box_lower": tuple(float(v) for v in np.maximum(lo - pad, limits[:, 0])),
        "box_upper": tuple(float(v) for v in np.minimum(hi + pad, limits[:, 1])),
        "margin": margin,
        "offset_segment": (4.0, 9.0),
    }


def excite(
    joints, sim_params: dict, *, duration: float, seed: int, bag_dir=None, **config
) -> tuple[dict, Path | None]:
    """Excite the simulated arm for `duration` s -> ({role: Series}, bag path or None).

    `config`: further ExcitationConfig fields (cover_excitation's, for instance).
    """
    cfg = ExcitationConfig(joints=tuple(joints), duration=float(duration), seed=int(seed),
                           **config)  # fmt: skip
    exc = Excitation(cfg)
    sim = M545Sim(sim_params, seed=seed)
    idx = [JOINT_NAMES.index(j) for j in joints]
    rec = SimRecording(joints, bag_dir)
    try:
        meas = sim.reset()
        exc.start(meas.joint_positions[idx])
        u4 = np.zeros(len(JOINT_NAMES))
        while True:
            t = meas.t
            done = exc.finished(t)
            u = np.zeros(len(idx)) if done else exc.step(t, meas.joint_positions[idx],
                                                         meas.shovel_xz)  # fmt: skip
            rec.add(meas, u)
            u4[idx] = u
            meas = sim.step(u4)
            if done:  # the state answering the final zero command is recorded too
                rec.add(meas)
                break
        return rec.series(str(bag_dir) if bag_dir else "simulation"), rec.path
    finally:
        rec.close()


def collect(sc: Scenario, bag_dir: str | Path | None = None) -> tuple[dict, Path | None]:
    """Excitation data around the scenario's reference -> ({role: Series}, bag or None).

    The excitation's data ring (cover_excitation) is shrunk when it leaves the workspace.
    """
    points = sc.reference_points()
    center = points.mean(axis=0)
    radius = float(np.max(np.linalg.norm(points - center, axis=1)))
    last = None
    for shrink in COVER_SHRINK:
        try:
            covering = cover_excitation(center, radius * COVER_FACTOR[sc.dof] * shrink, sc.dof)
        except ValueError as exc:
            last = exc
            continue
        return excite(sc.joints, sc.sim_params(tracking=False), duration=sc.collect_duration,
                      seed=sc.seed + 1, bag_dir=bag_dir, **covering)  # fmt: skip
    raise ScenarioError(f"data collection: {last}")

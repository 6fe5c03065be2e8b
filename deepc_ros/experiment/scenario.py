"""One experiment on the simulator: the machine, the data collection and the reference.

A `Scenario` is what the demo, the tuner, the scenario suite and the closed-loop tests run:
collect excitation data around the reference (collect.py), build the Hankel artifact
(core.artifact), then track the reference with the controller of a profile (closed_loop.py).
No ROS: the controller's parameter values come in as a dict (deepc_ros.profiles reads them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from deepc_ros.core.channels import ACTIVE_JOINTS
from deepc_ros.core.kinematics import (
    JOINT_LIMITS,
    NOMINAL_SHOVEL,
    NOMINAL_TELESCOPE,
    RECOMMENDED_CIRCLE,
    inverse_kinematics_2dof,
)
from deepc_ros.core.reference import CircleReference, TimedPath
from deepc_ros.sim.m545 import ENCODER_NOISE, ENCODER_STEP

#: Margin [rad] the reference keeps inside the boom and dipper ranges (the controller needs
#: room to correct).
REACH_MARGIN = 0.05
#: Frozen telescope stroke [m] and shovel angle [rad] of the 2-DOF arm (the simulator's).
FROZEN = (NOMINAL_TELESCOPE, NOMINAL_SHOVEL)
#: Output smoothing of build_hankel (--smooth-outputs, Hz) when the sensors are noisy.
NOISY_SMOOTH_OUTPUTS_HZ = 0.7
#: The same for the machine's sensors (encoders with quantization): the shovel point through
#: the kinematics carries their steps, which the build smooths away above this cutoff.
ENCODER_SMOOTH_OUTPUTS_HZ = 1.0


class ScenarioError(ValueError):
    """A user's mistake or an unusable stage: the message is the one line the CLI prints."""


@dataclass(frozen=True)
class Scenario:
    """One experiment: machine, data collection and the reference to track."""

    dof: int = 2
    center: tuple = RECOMMENDED_CIRCLE[0]
    radius: float = 0.5
    period: float = 20.0
    direction: int = 1  #: 1 counter-clockwise in x-z, -1 clockwise
    phase: float = 0.0  #: where the lead-in joins the circle [rad]; the arm starts there
    duration: float = 30.0  #: closed-loop tracking [s]
    lead_in: float = 3.0  #: seconds to blend from rest onto the circle
    noise: float = 0.0  #: eta of (5.9) in collection and tracking
    #: the machine's sensor model instead of (5.9): joint encoders (sim.m545.ENCODER_NOISE,
    #: ENCODER_STEP), the shovel point by forward kinematics of the measured joints
    encoders: bool = False
    seed: int = 0  #: collection seed (the tracking noise uses seed + 1000)
    collect_duration: float = 60.0  #: excitation [s]
    #: frozen shovel angle / telescope stroke during tracking in 2-DOF (None: as in the data)
    shovel_angle: float | None = None
    telescope_stroke: float | None = None
    #: a timed path instead of the circle: ((t, x, z), ...) relative to the start of tracking
    path: tuple | None = None
    #: controller profile (None: deepc_ros.profiles default for the DOF)
    profile: str | None = None
    controller: dict = field(default_factory=dict)  #: parameter overrides of the profile
    build: dict = field(default_factory=dict)  #: core.artifact.BuildConfig overrides

    @property
    def joints(self) -> tuple[str, ...]:
        return ACTIVE_JOINTS[self.dof]

    def frozen(self, tracking: bool) -> tuple[float, float]:
        """(telescope stroke, shovel angle) of the 2-DOF arm (also the IK assumption in 4-DOF)."""
        if not tracking:
            return FROZEN
        tel = FROZEN[0] if self.telescope_stroke is None else float(self.telescope_stroke)
        sho = FROZEN[1] if self.shovel_angle is None else float(self.shovel_angle)
        return tel, sho

    def reference(self, t0: float = 0.0, start=None):
        """The reference of the run: the circle (lead-in from `start`) or the timed path."""
        if self.path is not None:
            a = np.asarray(self.path, dtype=float).reshape(-1, 3)
            return TimedPath(a[:, 0] + t0, a[:, 1:])
        return CircleReference(
            self.center, self.radius, self.period, phase=self.phase,
            direction=self.direction, lead_in=self.lead_in, start=start, t0=t0,
        )  # fmt: skip

    def reference_points(self, k: int = 72) -> np.ndarray:
        """Points (k, 2) of the path the shovel is to follow (circle or path), for checks."""
        if self.path is not None:
            return np.asarray(self.path, dtype=float).reshape(-1, 3)[:, 1:]
        a = np.linspace(0.0, 2 * math.pi, k, endpoint=False)
        return np.asarray(self.center, float) + self.radius * np.column_stack(
            (np.cos(a), np.sin(a))
        )

    def start_point(self) -> np.ndarray:
        """Where the shovel starts: the circle's joining point, or the path's first point."""
        if self.path is not None:
            return self.reference_points()[0]
        c = np.asarray(self.center, float)
        return c + self.radius * np.array([math.cos(self.phase), math.sin(self.phase)])

    def start_pose(self) -> list[float]:
        """Joint positions (4,) with the shovel on the start point."""
        tel, sho = self.frozen(tracking=True)
        x, z = self.start_point()
        q = inverse_kinematics_2dof(x, z, tel, sho, REACH_MARGIN)
        if q is None:
            raise ScenarioError(f"start point ({x:.2f}, {z:.2f}) m is out of reach")
        return [float(q[0]), float(q[1]), tel, sho]

    def sim_params(self, tracking: bool) -> dict:
        """M545Sim parameters (frozen joints; tracking starts on the reference)."""
        tel, sho = self.frozen(tracking)
        out = {"dof": self.dof, "telescope_stroke": tel, "shovel_angle": sho,
               "noise_eta": float(self.noise)}  # fmt: skip
        if self.encoders:
            out.update(encoder_noise=ENCODER_NOISE, encoder_step=ENCODER_STEP)
        if tracking:
            out["initial_pose"] = tuple(self.start_pose())
        return out

    def controller_overrides(self) -> dict:
        """Parameter values the scenario sets on top of its profile: the reference."""
        out = {
            "reference.type": "topic" if self.path is not None else "circle",
            "reference.center": [float(v) for v in self.center],
            "reference.radius": float(self.radius),
            "reference.period": float(self.period),
            "reference.phase": float(self.phase),
            "reference.direction": int(self.direction),
            "reference.lead_in": float(self.lead_in),
        }
        out.update(self.controller)
        return out


def check_reachable(sc: Scenario) -> None:
    """ScenarioError if a point of the reference is outside the arm's workspace.

    Boom and dipper must reach every point with the frozen telescope and shovel (in 4-DOF at
    their nominal values: a sufficient condition) and stay REACH_MARGIN inside their ranges.
    """
    tel, sho = sc.frozen(tracking=True)
    for x, z in sc.reference_points():
        if inverse_kinematics_2dof(x, z, tel, sho, REACH_MARGIN) is None:
            c = RECOMMENDED_CIRCLE[0]
            raise ScenarioError(
                f"the reference leaves the workspace at ({x:.2f}, {z:.2f}) m (boom/dipper "
                f"range); try e.g. --center {c[0]} {c[1]} --radius 0.5"
            )


def validate(sc: Scenario) -> None:
    """ScenarioError naming the first bad setting (reachability of the reference included)."""
    if sc.dof not in ACTIVE_JOINTS:
        raise ScenarioError(f"--dof must be 2 or 4, got {sc.dof}")
    for name in ("radius", "period", "duration", "collect_duration"):
        v = getattr(sc, name)
        if not (math.isfinite(v) and v > 0):
            raise ScenarioError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    if not (math.isfinite(sc.noise) and 0 <= sc.noise < 0.5):
        raise ScenarioError(f"--noise must be in [0, 0.5), got {sc.noise}")
    if sc.encoders and sc.noise:
        raise ScenarioError("choose either --noise (5.9) or the encoder model, not both")
    c = np.asarray(sc.center, dtype=float)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ScenarioError(f"--center needs two finite numbers X Z, got {sc.center}")
    if sc.direction not in (1, -1):
        raise ScenarioError(f"direction must be 1 or -1, got {sc.direction}")
    tel, sho = sc.frozen(tracking=True)
    for name, v, (lo, hi) in (("telescope stroke", tel, JOINT_LIMITS[2]),
                              ("shovel angle", sho, JOINT_LIMITS[3])):  # fmt: skip
        if not lo <= v <= hi:
            raise ScenarioError(f"{name} {v:g} outside [{lo}, {hi}]")
    check_reachable(sc)
    if sc.path is None and sc.period < 5.0:
        raise ScenarioError(f"--period {sc.period:g} s is too fast for the valves (use >= 5 s)")

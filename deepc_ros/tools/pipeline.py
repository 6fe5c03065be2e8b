"""The whole DeePC chain on the simulator, reusable by `deepc_demo`, `deepc_tune` and the tests.

Every stage runs the real nodes in one process on simulated time, the simulator in lockstep
(one period per command: deterministic and as fast as the CPU allows):

1. `collect`: m545_sim + excitation + data_collector -> a bag (tools.record_excitation);
2. `build`: the bag -> a Hankel artifact (tools.build_hankel.build_artifact);
3. `closed_loop`: m545_sim + deepc_controller + data_collector -> a closed-loop bag, the run
   metrics and the logs the plots need. `solver_factory` swaps the controller's DeePC solver
   for a baseline (core.baselines) so that the baselines run through the very same node,
   control loop, reference and limits.

c_prec and e_max are computed against the simulator's noise-free shovel point (`c_prec`,
`e_max`): with the noise model (5.9) at eta = 0.02 the *measured* point jumps by +-0.11 m at
x = 5.5 m, which would swamp any tracking error; the controller's own figures on the measured
point are kept as `c_prec_measured` and `e_max_measured`.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from deepc_ros.core import metrics
from deepc_ros.core.channels import ACTIVE_JOINTS, POINT_NAMES
from deepc_ros.core.deepc import GOOD_STATUSES
from deepc_ros.core.kinematics import RECOMMENDED_CIRCLE, inverse_kinematics_2dof
from deepc_ros.core.online import DEFAULT_EVERY, window_problem
from deepc_ros.core.reference import CircleReference
from deepc_ros.sim.m545 import M545Params

#: DeePC settings of the demo (thesis §5.2.4 procedure on this simulator, see deepc_tune).
#: pairing 'same': build_hankel puts u_k = the command sent in answer to measurement k.
#: T_ini = 10 (not the 25 of the delay rule): with hr_y = 2.5 a shorter window leaves the
#: data more columns per row; noise-free 2-DOF c_prec 0.034 m vs 0.046 m at T_ini = 20 and
#: 0.04-0.07 m vs 0.40 m on R 0.8 m / 15 s (README, measured results).
_DEEPC_DEFAULTS = {
    "t_ini": 10,
    "n": 20,
    "Q": [1000.0],
    "R": [1.0],
    "lambda_g": 1.0,
    "lambda_y": 1.0e5,
    "sigma_norm": "l1",
    "g_norm": "l1",
    "lambda_u": 10.0,
    "lambda_a": 1.0,
    "u_min": [-0.4],
    "u_max": [0.4],
}
#: DeePC QP method and OSQP tolerances (deepc_controller parameters solver, eps_abs, eps_rel,
#: refine_eps). On these shared 2-core machines the warm-started OSQP form is the one that
#: stays inside the 45 ms deadline (the node's default, the exact dense solver, averages
#: 40-60 ms on this data). At eps 1e-4 OSQP's points are far from optimal here (replayed 2-DOF
#: closed-loop instances: summed cost 2.3x that of eps 1e-5), so a solve that met 1e-4
#: continues to 1e-5 in the time left (DeePCConfig.refine_eps, anytime: never less accurate
#: than the first stage). 2-DOF, 40 s, default circle, collection seeds 0-3, c_prec [m]:
#: 0.013/0.015/0.048/0.024 with 0 fallbacks, against 0.021/0.088-0.45/0.051/0.060 at plain 1e-4
#: (plain 1e-5: similar, but more time-outs, and R 0.8 m / 15 s misses e_max with 0.27 m).
#: 4-DOF: no difference within the run-to-run spread (0.19-0.32 m either way; its first
#: stage often times out); a looser first stage (3e-4) is worse (0.16-0.76 m).
SOLVER = "osqp"
SOLVER_SETTINGS = {"solver": SOLVER, "eps_abs": 1e-4, "eps_rel": 1e-4, "refine_eps": 1e-5}
#: 4-DOF: telescope and shovel move in the null space of the x-z tracking cost and drift out
#: of the data's range in closed loop (the telescope to its end stop). They are held
#: (deepc_controller hold.*, control_loop.JointHold: input reference toward the start pose)
#: with R 100 on them. ROS-free replay, 40 s, collection seeds 0/1/2, c_prec [m]:
#: R 1 0.059/0.038/0.088; R 100 0.053/0.102/0.034; R 100 + hold 0.050/0.034/0.036.
HOLD_4DOF = {
    "R": [1.0, 1.0, 100.0, 100.0],
    "hold.joints": ["telescope", "shovel"],
    "hold.gain": 0.3,
    "hold.max_rate": 0.1,
}
#: Per DOF: the same weights, and the 4-DOF hold.
CONTROLLER_DEFAULTS = {dof: {**_DEEPC_DEFAULTS, **SOLVER_SETTINGS} for dof in (2, 4)}
CONTROLLER_DEFAULTS[4].update(HOLD_4DOF)
#: Changes when the scenario has measurement noise (eta > 0): a longer past horizon that
#: averages the noise (the thesis needed T_ini >= 25 on the real machine), more
#: regularisation (thesis §5.2.3) and a squared sigma penalty (sigma_norm 'l2', a changed
#: problem: the l1 slack matches most past samples exactly and passes their noise on).
#: Measured at eta = 0.02 (2-DOF, default circle, 30 s, 45 ms): the l1 slack (lambda_y 100)
#: gives 0.119 m, and with noise-free measurements on the same data 0.063 m, noise-free
#: data with noisy measurements 0.56 m: the online noise is the larger part. l2 with
#: lambda_y 1e3/3e3/1e4/3e4/1e5: 0.080/0.073/0.066-0.070/0.072/0.136 m; T_ini 10/30 at 1e4:
#: 0.29/0.069 m; lambda_g 3/100: 0.073/0.167 m (one window). Over the eight noisy scenarios
#: of the README (window count by held-out error), mean c_prec: lambda_g 30 / lambda_y 1e4
#: 0.195 m, lambda_g 10 with lambda_y 1e4 / 3e3 / 1e3: 0.162 / 0.145 / 0.150 m, lambda_g 3:
#: 0.39 m (two diverge); at 10 / 3e3, T_ini 15 / 30: 0.26 / 0.33 m, a 120 s collection 0.171 m.
NOISY_DEFAULTS = {"t_ini": 20, "lambda_g": 10.0, "lambda_y": 3.0e3, "sigma_norm": "l2"}
#: The all-quadratic variant of the problem (deepc_demo --problem quadratic; Scenario.problem),
#: per DOF: every penalty squared (DeePCConfig sigma_norm, g_norm and rate_norm 'l2': a changed
#: problem, never the default), which the dense solver solves exactly in about 1 ms
#: (qp_quadratic), so no solve comes near the deadline; with the online data update below.
#: Weights from ROS-free sweeps of the same loop (DeePC + M545Sim, 40 s, fresh collections,
#: c_prec [m]). Without the update, 4-DOF seeds 0/1/2 (20 s): lambda_g 1 / lambda_y 1e8
#: 0.028 / 0.026 / 0.029 (the thesis problem with OSQP inside 45 ms: 0.026 / 0.037 / 0.041);
#: lambda_y 1e6 0.025 / 0.024 / 0.070. With it (window 45): lambda_g 1 / 0.5 / 0.3 every 5
#: ticks, eight 4-DOF circles, mean 0.024 / 0.021 / 0.023, R 0.8 m / 15 s 0.26 / 0.082 / 0.096;
#: seven 2-DOF scenarios lambda_g 1 / 3 / 10 (every 10) 0.017 / 0.012 / 0.014, lambda_g 3 every
#: 5 0.011; lambda_u 1000 instead of 100 and lambda_a 0 within 0.002 m.
_QUADRATIC = {
    "solver": "dense",
    "sigma_norm": "l2",
    "g_norm": "l2",
    "rate_norm": "l2",
    "lambda_y": 1.0e8,
    "lambda_u": 100.0,
    "lambda_a": 1.0,
}
QUADRATIC_SETTINGS = {2: {**_QUADRATIC, "lambda_g": 3.0}, 4: {**_QUADRATIC, "lambda_g": 0.5}}
#: With noise on top (T_ini 20 and the smoothing of NOISY_DEFAULTS stay): a softer fit to the
#: noisy past window and more regularization. Eight 2-DOF scenarios at eta 0.02 (README), mean
#: c_prec [m] without the online update: lambda_g 3 / 10 / 30 with lambda_y 3e3 0.24 (one
#: diverges) / 0.129 / 0.123; with it (real nodes, 30 s): lambda_g 30 / lambda_y 3e3 0.111,
#: lambda_g 10 / lambda_y 300 0.100 (ROS-free grid lambda_g 3-20 x lambda_y 50-300 over three
#: noise realizations: 0.082-0.090 at lambda_g 10-20, 0.12 at 3-5); (6.3)'s noisy defaults 0.150.
QUADRATIC_NOISY = {"lambda_g": 10.0, "lambda_y": 300.0}
#: Scenario.problem: (6.3) itself, or the all-quadratic variant.
PROBLEMS = ("thesis", "quadratic")
#: Online data update (deepc_controller online.*, core/online.py) per problem: samples of the
#: latest closed loop whose Hankel columns join the artifact's, rebuilt every ONLINE_EVERY
#: ticks. On with the quadratic problem (a rebuild takes ~5 ms there). Measured there
#: (ROS-free, 40 s, lambda_g 1, c_prec [m], mean over 2-DOF seeds 1/3, R 0.8 m / 15 s,
#: R 0.4 m / 15 s and 4-DOF seeds 0/2, R 0.8 m / 30 s, centre (6, 0)): off 0.041; window 40 /
#: 45 / 50 / 60 / 80 every 10 ticks 0.026 / 0.022 / 0.022 / 0.025 / 0.037 (80: the fast 2-DOF
#: circle 0.12); 45 every 20 0.026; every 5 better than 10 with the weights above. With (6.3)
#: and OSQP inside 45 ms it is mixed (4-DOF seeds 0/1: 0.033 / 0.035 -> 0.100 / 0.021 m), and
#: with exact (dense) solves worse (default circle 0.060 -> 0.068, R 0.8 m / 15 s 0.12 -> 0.20
#: m), so off there.
#: As appended columns, so the window follows T_ini + N (16 columns: 45 samples at T_ini 10,
#: N 20; 55 with the noisy T_ini 20).
ONLINE_COLUMNS = {"thesis": 0, "quadratic": 16}
ONLINE_EVERY = DEFAULT_EVERY
#: Controller parameters of integer type (the rest of the numbers are passed as floats).
INT_PARAMS = ("t_ini", "n", "online.window", "online.every")
#: With noise the recorded outputs are smoothed before the Hankel matrix is built
#: (build_hankel --smooth-outputs, zero-phase, Hz). Measured at eta = 0.02, 30 s, 45 ms
#: deadline, four circles: c_prec 0.87/0.52/1.49/1.14 m (drift) raw, 0.12/0.21/0.16/0.11 m.
NOISY_SMOOTH_OUTPUTS_HZ = 0.7
#: Hankel windows build_hankel picks by fitness (a mosaic Hankel matrix of that many pieces,
#: same hr_y). Neither count is right for all data: noise-free, two pieces tracked four
#: circles (R 0.4-0.8 m, T 15-30 s) with c_prec 0.02-0.03 m where one window reached up to
#: 1.3 m, but on the 2-DOF sample bag two pieces diverge (1.45 m) and one tracks (0.026 m).
#: So both are built and the one whose held-out N-step prediction error is lower is kept
#: (fitness.prediction_error on the rest of the recording): it picked the better one in all
#: five cases measured. With noise the same choice, scored on the smoothed outputs the
#: artifact is built from: over eight noisy scenarios (eta 0.02, 30 s, README; lambda_g 30,
#: lambda_y 1e4) c_prec averages 0.20 m and none diverges, against 0.52 m (three diverge) with
#: one window and 0.25 m (one diverges) when scored on the raw noisy outputs.
AUTO_WINDOWS = (1, 2)
#: Radius of the excitation's data ring, per DOF, in circle radii (record_excitation --cover).
#: 4-DOF: 1.6, as in the 4-DOF sample bag (0.8 m about a 0.5 m circle). 40 s, 45 ms deadline,
#: collection seeds 0/1/2: c_prec 0.131/0.092/0.270 m, against 0.249/0.193/0.318 m at 1.0.
COVER_FACTOR = {2: 1.0, 4: 1.6}
#: Margin [rad] the circle keeps inside the boom and dipper ranges (the controller needs room).
REACH_MARGIN = 0.05


class PipelineError(ValueError):
    """A user's mistake or an unusable stage: the message is the one line the CLI prints."""


@dataclass
class Scenario:
    """One experiment: the machine, the data collection and the circle to track."""

    dof: int = 2
    center: tuple = RECOMMENDED_CIRCLE[0]
    radius: float = 0.5
    period: float = 20.0
    duration: float = 30.0  #: closed-loop tracking [s]
    noise: float = 0.0  #: eta of (5.9) in collection and tracking
    seed: int = 0
    collect_duration: float = 60.0  #: excitation [s]
    #: build_hankel: number of windows chosen automatically for hr_y (0: the scenario's
    #: default, chosen among AUTO_WINDOWS), or None: the whole bag
    auto_windows: int | None = 0
    hr_y: float = 2.5
    lead_in: float = 3.0  #: s to blend from rest onto the circle
    #: frozen shovel angle / telescope during *tracking* in 2-DOF (None: simulator default);
    #: data are always collected at the simulator default (the Fig. 6.5 experiment)
    shovel_angle: float | None = None
    telescope_stroke: float | None = None
    controller: dict = field(default_factory=dict)  #: overrides of CONTROLLER_DEFAULTS
    problem: str = "thesis"  #: PROBLEMS: (6.3), or 'quadratic' (QUADRATIC_SETTINGS)
    #: online data update window [samples] (0: off; None: ONLINE_COLUMNS of the problem)
    online_window: int | None = None
    #: DeePC outputs: the shovel point, optionally joint angles (held references, damping)
    outputs: tuple = POINT_NAMES

    def windows(self) -> tuple[int, ...] | None:
        """Candidate numbers of Hankel windows for build_hankel (None: the whole bag)."""
        if self.auto_windows == 0:
            return AUTO_WINDOWS
        return None if self.auto_windows is None else (int(self.auto_windows),)

    def smooth_outputs_hz(self) -> float | None:
        """build_hankel --smooth-outputs for this scenario (None: the data as recorded)."""
        return NOISY_SMOOTH_OUTPUTS_HZ if self.noise > 0 else None

    def controller_params(self) -> dict:
        """The deepc_controller parameters of this scenario (noise-dependent defaults)."""
        base = dict(CONTROLLER_DEFAULTS[self.dof])
        if self.noise > 0:
            base.update(NOISY_DEFAULTS)
        if self.problem == "quadratic":
            base.update(QUADRATIC_SETTINGS[self.dof])
            if self.noise > 0:
                base.update(QUADRATIC_NOISY)
        out = {"online.every": ONLINE_EVERY, **base, **self.controller}
        window, cols = self.online_window, ONLINE_COLUMNS.get(self.problem, 0)
        if window is None:  # the problem's default: that many columns, for these horizons
            window = int(out["t_ini"]) + int(out["n"]) - 1 + cols if cols else 0
        out.setdefault("online.window", int(window))
        return out

    def reference(self, t0: float = 0.0, start=None) -> CircleReference:
        """The circle (joins at phase 0, counter-clockwise)."""
        return CircleReference(
            self.center, self.radius, self.period, lead_in=self.lead_in, start=start, t0=t0
        )


def caveat(sc: Scenario) -> str | None:
    """A warning for a valid scenario the pipeline's settings are known not to handle."""
    if sc.dof == 4 and sc.noise > 0:
        return (
            "4-DOF with measurement noise is not solved by these settings (at eta 0.02 the "
            "loop diverges and the 1 m tracking-error guard stops it; README, 4-DOF results)"
        )
    return None


def validate(sc: Scenario) -> None:
    """PipelineError naming the first bad setting (reachability of the circle included)."""
    if sc.dof not in (2, 4):
        raise PipelineError(f"--dof must be 2 or 4, got {sc.dof}")
    if sc.problem not in PROBLEMS:
        raise PipelineError(f"--problem must be one of {', '.join(PROBLEMS)}, got {sc.problem!r}")
    cp = sc.controller_params()
    problem = window_problem(cp["online.window"], int(cp["t_ini"]), int(cp["n"]))
    if problem:
        raise PipelineError(f"--online-window {problem}")
    for name in ("radius", "period", "duration", "collect_duration"):
        v = getattr(sc, name)
        if not (math.isfinite(v) and v > 0):
            raise PipelineError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    if not (math.isfinite(sc.noise) and 0 <= sc.noise < 0.5):
        raise PipelineError(f"--noise must be in [0, 0.5), got {sc.noise}")
    c = np.asarray(sc.center, dtype=float)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise PipelineError(f"--center needs two finite numbers X Z, got {sc.center}")
    try:
        sim_params(sc, tracking=True)
    except ValueError as exc:
        raise PipelineError(str(exc)) from None
    check_reachable(sc)
    if sc.period < 5.0:
        raise PipelineError(f"--period {sc.period:g} s is too fast for the valves (use >= 5 s)")


def frozen_joints(sc: Scenario, tracking: bool) -> tuple[float, float]:
    """(telescope stroke, shovel angle) held by the 2-DOF arm (and assumed for IK in 4-DOF)."""
    d = M545Params()
    if not tracking:
        return d.telescope_stroke, d.shovel_angle
    tel = d.telescope_stroke if sc.telescope_stroke is None else float(sc.telescope_stroke)
    sho = d.shovel_angle if sc.shovel_angle is None else float(sc.shovel_angle)
    return tel, sho


def circle_points(center, radius, k: int = 72) -> np.ndarray:
    """k points (k, 2) on the circle."""
    a = np.linspace(0.0, 2 * math.pi, k, endpoint=False)
    return np.asarray(center, dtype=float) + radius * np.column_stack((np.cos(a), np.sin(a)))


def check_reachable(sc: Scenario) -> None:
    """PipelineError if a point of the circle is outside the arm's workspace.

    Boom and dipper must reach every point with the frozen telescope and shovel (in 4-DOF at
    their nominal values: a sufficient condition) and stay REACH_MARGIN inside their ranges.
    """
    tel, sho = frozen_joints(sc, tracking=True)
    for x, z in circle_points(sc.center, sc.radius):
        if inverse_kinematics_2dof(x, z, tel, sho, REACH_MARGIN) is None:
            raise PipelineError(
                f"circle centre ({sc.center[0]:g}, {sc.center[1]:g}) m radius {sc.radius:g} m "
                f"leaves the workspace at ({x:.2f}, {z:.2f}) m (boom/dipper range); try e.g. "
                f"--center {RECOMMENDED_CIRCLE[0][0]} {RECOMMENDED_CIRCLE[0][1]} --radius 0.5"
            )


def start_pose(sc: Scenario) -> list[float]:
    """Joint positions with the shovel on the circle's joining point (phase 0)."""
    tel, sho = frozen_joints(sc, tracking=True)
    x, z = sc.center[0] + sc.radius, sc.center[1]
    q = inverse_kinematics_2dof(x, z, tel, sho, REACH_MARGIN)
    if q is None:  # validate() has checked this point already
        raise PipelineError(f"start point ({x:.2f}, {z:.2f}) m is out of reach")
    return [float(q[0]), float(q[1]), tel, sho]


def sim_params(sc: Scenario, tracking: bool) -> dict:
    """m545_sim parameter overrides (frozen joints; tracking starts on the circle)."""
    tel, sho = frozen_joints(sc, tracking)
    M545Params(dof=sc.dof, telescope_stroke=tel, shovel_angle=sho)  # ValueError if bad
    out = {"telescope_stroke": tel, "shovel_angle": sho}
    if tracking:
        out["initial_pose"] = start_pose(sc) if _circle_ok(sc) else None
        if out["initial_pose"] is None:
            del out["initial_pose"]
    return out


def _circle_ok(sc: Scenario) -> bool:
    try:
        check_reachable(sc)
    except PipelineError:
        return False
    return True


# --- stages ------------------------------------------------------------------------------------
def collect(sc: Scenario, out_dir: str | Path, progress=None) -> Path:
    """Excitation data around the circle -> bag `out_dir` (PipelineError on failure)."""
    from deepc_ros.bagio import BagError
    from deepc_ros.tools.record_excitation import record_excitation

    last = None
    # the data ring reaches 1.2 cover radii; near the workspace edge shrink it until it fits
    for shrink in (COVER_FACTOR[sc.dof] * f for f in (1.0, 0.85, 0.7, 0.5)):
        try:
            return record_excitation(
                out_dir,
                dof=sc.dof,
                duration=sc.collect_duration,
                seed=sc.seed + 1,
                noise_eta=sc.noise,
                sim_params=sim_params(sc, tracking=False),
                cover=(tuple(sc.center), sc.radius * shrink),
                progress=progress,
            )
        except ValueError as exc:
            if isinstance(exc, BagError):
                raise PipelineError(f"data collection: {exc}") from None
            last = exc
        except RuntimeError as exc:
            raise PipelineError(f"data collection: {exc}") from None
    raise PipelineError(f"data collection: {last}")


def build(sc: Scenario, bags, out: str | Path, report_dir: str | Path | None = None, quiet=True):
    """Hankel artifact from `bags` for this scenario's sizes and circle -> HankelData.

    With several candidate window counts (Scenario.windows) each is built and the one with
    the lowest held-out prediction error is written (core.artifact.build).
    """
    from deepc_ros.bagio import BagError
    from deepc_ros.bagio.read import read_bags
    from deepc_ros.core.artifact import BuildConfig, BuildError, build_result

    p = sc.controller_params()
    bags = [str(b) for b in bags]
    choices = sc.windows()
    try:
        cfg = BuildConfig(
            t_ini=int(p["t_ini"]),
            n=int(p["n"]),
            dt=0.05,
            inputs=ACTIVE_JOINTS[sc.dof],
            outputs=tuple(sc.outputs),
            reference=sc.reference(),
            smooth_outputs_hz=sc.smooth_outputs_hz(),
            windows=(":",) if choices is None else None,
            auto_windows=choices,
            hr_y=sc.hr_y,
        )
        result = build_result(read_bags(bags), bags, cfg)
        result.write(out, report_dir)
    except (BuildError, BagError) as exc:
        raise PipelineError(f"build_hankel: {exc}") from None
    return result.data


def held_out_error(data, series_list, sources) -> float:
    """Mean held-out N-step prediction error of `data` (core.artifact.held_out_error)."""
    from deepc_ros.core.artifact import held_out_error as error

    return error(data, series_list, sources)


@dataclass
class RunResult:
    """What a closed-loop run leaves behind (arrays on the tick grid)."""

    name: str
    metrics: dict
    t: np.ndarray  #: (k,) tick times [s]
    xz: np.ndarray  #: (k, 2) true shovel point at the tick
    ref: np.ndarray  #: (k, 2) reference r_0 in use at the tick (NaN before it exists)
    u: np.ndarray  #: (k, m) joint velocity command sent at the tick
    acc: np.ndarray  #: (k, 2) chassis accelerometer x, z [m/s^2]
    solve_times: np.ndarray  #: (s,) solver seconds per solve
    joints: tuple = ()
    bag: Path | None = None
    wall_time: float = 0.0


def _params(values: dict):
    from rclpy.parameter import Parameter

    return [Parameter(k, value=v) for k, v in values.items() if v is not None]


def closed_loop(
    sc: Scenario,
    hankel_file: str | Path,
    bag_dir: str | Path | None = None,
    *,
    name: str = "DeePC",
    solver_factory=None,
    pairing: str = "same",
    progress=None,
    wall_timeout: float | None = None,
) -> RunResult:
    """Track the scenario's circle with deepc_controller on m545_sim (lockstep, sim time).

    `bag_dir`: record joint_states, shovel_position, imu, joint_velocity_commands and
    reference_point there (None: no bag). `solver_factory(data, settings)` returns the
    solver the controller uses instead of DeePC (a baseline). `progress(t)` gets sim time.
    """
    import rclpy
    from geometry_msgs.msg import PointStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.lifecycle import TransitionCallbackReturn
    from sensor_msgs.msg import JointState

    from deepc_ros.nodes.common import destroy_all
    from deepc_ros.nodes.data_collector import DataCollector
    from deepc_ros.nodes.deepc_controller import DeePCController
    from deepc_ros.nodes.m545_sim import M545SimNode

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    wall_timeout = wall_timeout if wall_timeout is not None else 120.0 + 20.0 * sc.duration
    joints = ACTIVE_JOINTS[sc.dof]
    cp = sc.controller_params()
    ctrl_params = {
        "hankel_file": str(hankel_file),
        "joints": list(joints),
        "outputs": list(sc.outputs),
        "pairing": pairing,
        "use_sim_time": True,
        "reference.type": "circle",
        "reference.center": [float(v) for v in sc.center],
        "reference.radius": float(sc.radius),
        "reference.period": float(sc.period),
        "reference.lead_in": float(sc.lead_in),
        "reference.phase": 0.0,
        "time_limit": 0.045,
        **{
            k: (float(v) if isinstance(v, (int, float)) and k not in INT_PARAMS else v)
            for k, v in cp.items()
        },
    }
    for key in INT_PARAMS:
        ctrl_params[key] = int(ctrl_params[key])
    for key in ("Q", "R", "u_min", "u_max"):
        ctrl_params[key] = [float(v) for v in np.atleast_1d(ctrl_params[key])]
    for key in ("lambda_g", "lambda_y", "lambda_u", "lambda_a"):
        ctrl_params[key] = float(ctrl_params[key])

    ctx = Context()
    rclpy.init(context=ctx, args=[])
    nodes = []
    t_wall = time.monotonic()
    try:
        sim = M545SimNode(
            context=ctx,
            parameter_overrides=_params(
                {
                    "dof": sc.dof,
                    "lockstep": True,
                    "lockstep_timeout": 5.0,
                    "seed": sc.seed,
                    "noise_eta": float(sc.noise),
                    **sim_params(sc, tracking=True),
                }
            ),
        )
        nodes.append(sim)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(sim)
        collector = None
        if bag_dir is not None:
            collector = DataCollector(
                context=ctx,
                parameter_overrides=_params({"output": str(bag_dir), "use_sim_time": True}),
            )
            nodes.append(collector)
            executor.add_node(collector)
            for topic, type_name in (
                ("joint_states", "sensor_msgs/msg/JointState"),
                ("shovel_position", "geometry_msgs/msg/PointStamped"),
                ("imu", "sensor_msgs/msg/Imu"),
                ("joint_velocity_commands", "sensor_msgs/msg/JointState"),
                ("reference_point", "geometry_msgs/msg/PointStamped"),
            ):
                collector.subscribe(collector.resolve_topic_name(topic), type_name)

        # the monitor: what the controller sends and which reference it uses, per tick
        monitor = rclpy.create_node("deepc_pipeline_monitor", context=ctx)
        nodes.append(monitor)
        executor.add_node(monitor)
        cmds: dict[int, np.ndarray] = {}
        refs: dict[int, np.ndarray] = {}
        dt = sim.sim.dt

        def key(stamp) -> int:
            return int(round((stamp.sec + stamp.nanosec * 1e-9) / dt))

        def on_cmd(msg):
            idx = {n: i for i, n in enumerate(msg.name)}
            cmds[key(msg.header.stamp)] = np.array([msg.velocity[idx[j]] for j in joints])

        def on_ref(msg):
            refs[key(msg.header.stamp)] = np.array([msg.point.x, msg.point.z])

        monitor.create_subscription(JointState, "joint_velocity_commands", on_cmd, 50)
        monitor.create_subscription(PointStamped, "reference_point", on_ref, 50)

        ctrl = DeePCController(context=ctx, parameter_overrides=_params(ctrl_params))
        nodes.append(ctrl)
        if ctrl.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise PipelineError(f"deepc_controller: {ctrl.last_error or 'configure failed'}")
        if solver_factory is not None:
            ctrl.solver = solver_factory(ctrl.data, ctrl.settings)
        ctrl.solver = _Recording(ctrl.solver)
        executor.add_node(ctrl)
        deadline = time.monotonic() + 10.0
        while sim.count_subscribers("/joint_states") < (2 if collector else 1):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise PipelineError("deepc_controller did not connect to m545_sim within 10 s")
        if ctrl.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise PipelineError(f"deepc_controller: {ctrl.last_error or 'activate failed'}")
        # lockstep: the controller ticks on the next /clock, which comes with the next step
        for _ in range(5):
            executor.spin_once(timeout_sec=0.01)
        sim.advance(np.zeros(4))

        states: dict[int, tuple] = {}
        last_t = -1.0
        last_report = -1.0
        deadline = time.monotonic() + wall_timeout
        t_end = sc.duration
        while True:
            executor.spin_once(timeout_sec=0.05)
            meas = sim.last
            if meas.t != last_t:
                last_t = meas.t
                states[int(round(meas.t / dt))] = (
                    meas.true_shovel_xz.copy(),
                    meas.chassis_linear_acceleration.copy(),
                )
                if progress is not None and meas.t - last_report >= 1.0:
                    last_report = meas.t
                    progress(meas.t)
            if meas.t >= t_end + 1e-9:
                break
            if time.monotonic() > deadline:
                raise PipelineError(
                    f"closed loop not finished after {wall_timeout:.0f} s wall time "
                    f"(simulated {meas.t:.1f} s)"
                )
        ctrl.trigger_deactivate()
        for _ in range(20):
            executor.spin_once(timeout_sec=0.0)
        solve_times = np.asarray(ctrl.loop.solve_times, dtype=float)
        run = dict(ctrl.run_metrics)
        run["t_ini"] = int(ctrl_params["t_ini"])
        run["sigma_l1_avg"] = ctrl.solver.mean("sigma")
        run["g_l1_avg"] = ctrl.solver.mean("g")
        if collector is not None:
            collector.close()
    finally:
        destroy_all(nodes, ctx)

    ticks = sorted(k for k in cmds if k in states)
    t = np.array([k * dt for k in ticks])
    xz = np.array([states[k][0] for k in ticks]).reshape(-1, 2)
    acc = np.array([states[k][1] for k in ticks]).reshape(-1, 2)
    u = np.array([cmds[k] for k in ticks]).reshape(-1, len(joints))
    ref = np.array([refs.get(k, np.full(2, np.nan)) for k in ticks]).reshape(-1, 2)
    result = RunResult(
        name=name,
        metrics={},
        t=t,
        xz=xz,
        ref=ref,
        u=u,
        acc=acc,
        solve_times=solve_times,
        joints=joints,
        bag=Path(bag_dir) if bag_dir is not None else None,
        wall_time=time.monotonic() - t_wall,
    )
    result.metrics = run_metrics(result, run)
    return result


class _Recording:
    """Wraps a solver and keeps ||sigma||_1 and ||g||_1 of every good solution (tuning)."""

    def __init__(self, inner):
        self.inner = inner
        self.norms = {"sigma": [], "g": []}

    def solve(self, u_ini, y_ini, r, **kwargs):
        sol = self.inner.solve(u_ini, y_ini, r, **kwargs)
        if getattr(sol, "status", "") in GOOD_STATUSES:
            self.norms["sigma"].append(float(np.sum(np.abs(sol.sigma))))
            self.norms["g"].append(float(np.sum(np.abs(sol.g))))
        return sol

    def reset(self):
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()

    def mean(self, key) -> float:
        v = self.norms[key]
        return float(np.mean(v)) if v else float("nan")

    def __getattr__(self, name):  # u_min, u_max, ... of the inner solver
        return getattr(self.inner, name)


def run_metrics(res: RunResult, controller_metrics: dict) -> dict:
    """metrics.json content: c_prec/e_max on the true point, solver and safety figures."""
    ok = np.all(np.isfinite(res.ref), axis=1)
    # the first T_ini ticks fill the history with zero commands by design: not tracking yet
    ok[: int(controller_metrics.get("t_ini", 0))] = False
    y, r = res.xz[ok], res.ref[ok]
    out = metrics.summarize(y, r, [], res.solve_times)
    out["c_obj"] = float(controller_metrics.get("c_obj", float("nan")))
    out["c_prec_measured"] = float(controller_metrics.get("c_prec", float("nan")))
    out["e_max_measured"] = float(controller_metrics.get("e_max", float("nan")))
    for k in ("sigma_l1_avg", "g_l1_avg"):
        out[k] = float(controller_metrics.get(k, float("nan")))
    for k in ("ticks", "solves", "fallbacks", "zero_after_fallback", "stale", "statuses"):
        if k in controller_metrics:
            out[k] = controller_metrics[k]
    dt = float(np.median(np.diff(res.t))) if res.t.size > 1 else 0.05
    out["band_energy_1_2hz"] = metrics.band_energy(res.acc, dt) if res.acc.size else 0.0
    out["tracked_ticks"] = int(y.shape[0])
    out["wall_time_s"] = float(res.wall_time)
    out["budget_overruns"] = int(np.sum(res.solve_times > 0.05))
    return out


def run_scenario(sc: Scenario, out_dir, *, bags=None, progress=None, compare=False):
    """collect (unless `bags`) -> build -> closed loop (and the baselines) under `out_dir`.

    Returns (HankelData, [RunResult, ...]); the DeePC run first.
    """
    validate(sc)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if bags is None:
        step = progress("collect", sc.collect_duration) if progress else None
        bags = [collect(sc, out / "collect", step)]
    data = build(sc, bags, out / "hankel.npz")
    step = progress("DeePC", sc.duration) if progress else None
    runs = [closed_loop(sc, out / "hankel.npz", out / "closed_loop", progress=step)]
    if compare:
        from deepc_ros.core import baselines

        # the baselines' cost is (6.3)'s without g and sigma, whatever DeePC's problem
        base_sc = replace(sc, problem="thesis")
        for label, factory, sub in (
            ("ARX-MPC", baselines.arx_mpc_factory(), "closed_loop_arx"),
            ("PID", baselines.pid_factory(*frozen_joints(sc, True)), "closed_loop_pid"),
        ):
            step = progress(label, sc.duration) if progress else None
            runs.append(
                closed_loop(
                    base_sc,
                    out / "hankel.npz",
                    out / sub,
                    name=label,
                    solver_factory=factory,
                    pairing="same",
                    progress=step,
                )
            )
    return data, runs


__all__ = [
    "CONTROLLER_DEFAULTS",
    "PipelineError",
    "RunResult",
    "Scenario",
    "build",
    "check_reachable",
    "closed_loop",
    "collect",
    "replace",
    "run_scenario",
    "validate",
]

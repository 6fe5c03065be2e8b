"""deepc_controller: the lifecycle node (launch-free, sim time) and its executable.

The tests run the controller with its built-in defaults (the recommended profile) and a few
overrides, the m545_sim node and a probe node in one executor on simulated time. The
artifact is built from M545Sim data (smooth sums of sines of varying frequency plus a slowly
orbiting offset, the thesis's recommendation) with
HankelData.from_trajectories, in the row convention of build_hankel ('same': y_k is measured
before u_k acts).

Documented bound: the 2-DOF closed loop on a circle of radius 0.5 m, period 20 s about
(5.5, 0.5) m (4 s lead-in, one lap, T = 250, T_ini = N = 20, the profile's weights) reaches
c_prec < 0.10 m and e_max < 0.25 m over the run, lead-in included. Measured here: c_prec
0.028 m, e_max 0.120 m (deterministic in lockstep); 0.03-0.05 m on other data seeds.
"""

import math
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseStamped
from nav_msgs.msg import Path
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from deepc_ros.core.channels import JOINT_NAMES
from deepc_ros.core.control_loop import ERROR, OK, WARN
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.kinematics import inverse_kinematics_2dof
from deepc_ros.nodes.common import make_point, stamp_from_seconds
from deepc_ros.nodes.deepc_controller import DeePCController
from deepc_ros.nodes.m545_sim import M545SimNode
from deepc_ros.sim.m545 import M545Sim

DT, T_INI, N, T_DATA = 0.05, 20, 20, 250
JOINTS, OUTPUTS = ["boom", "dipper"], ["x", "z"]
CENTER, RADIUS, PERIOD, LEAD_IN = [5.5, 0.5], 0.5, 20.0, 4.0
U_MAX = 0.5


# --------------------------------------------------------------------------- data
def collect(T: int, seed: int = 1):
    """u (T, 2), y (T, 2) from M545Sim 2-DOF: sines of varying frequency + orbiting offset.

    The offset is a proportional pull towards a point circling the reference area (operational
    coverage); y_k is the shovel point measured before u_k is applied (build_hankel's rows).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    u = np.zeros((T, 2))
    for j in range(2):
        for _ in range(4):
            f0, f1 = rng.uniform(0.05, 0.6, size=2)
            f = f0 + (f1 - f0) * t / t[-1]
            u[:, j] += 0.05 * np.sin(2 * np.pi * np.cumsum(f) * DT + rng.uniform(0, 2 * np.pi))
        u[:, j] += 0.03 * np.sin(2 * np.pi * 0.03 * t + rng.uniform(0, 6))  # slow drift
        w = rng.standard_normal(T)
        for _ in range(3):
            w = np.convolve(w, np.ones(5) / 5, mode="same")
        u[:, j] += 0.04 * w / w.std()
    sim = M545Sim({"dof": 2}, seed=0)
    meas = sim.reset()
    y = np.zeros((T, 2))
    for k in range(T):
        angle = 2 * np.pi * t[k] / 8.0
        rad = 0.5 * (0.5 + 0.5 * np.sin(2 * np.pi * t[k] / 21.6))
        x, z = CENTER[0] + rad * np.cos(angle), CENTER[1] + rad * np.sin(angle)
        target = np.array(inverse_kinematics_2dof(x, z, 0.8, 0.0))
        u[k] = np.clip(u[k] + 0.5 * (target - meas.joint_positions[:2]), -0.4, 0.4)
        y[k] = meas.shovel_xz
        meas = sim.step(np.r_[u[k], 0.0, 0.0])
    return u, y


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    u, y = collect(T_DATA)
    data = HankelData.from_trajectories(
        u, y, T_INI, N, dt=DT, input_names=JOINTS, output_names=OUTPUTS
    )
    assert data.pe().is_pe
    return data.save(tmp_path_factory.mktemp("hankel") / "m545_2dof.npz")


def controller_params(path, **overrides) -> dict:
    """The built-in defaults (the recommended profile) plus these tests' circle and artifact;
    sizes and channels come from the artifact. No wall-clock deadline: lockstep waits."""
    params = {
        "hankel_file": str(path),
        "time_limit": 0.0,
        "reference.center": CENTER,
        "reference.radius": RADIUS,
        "reference.period": PERIOD,
        "reference.lead_in": LEAD_IN,
        "u_min": [-U_MAX],
        "u_max": [U_MAX],
        # the test is the clock: a pause of the test process must not look like a dead /clock
        "stale_timeout": 1.0,
        "use_sim_time": True,
    }
    params.update(overrides)
    return params


# ----------------------------------------------------------------------- ROS rig
@pytest.fixture
def ctx():
    context = Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


def level_of(status) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


def values_of(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


class Rig:
    """Controller + m545_sim + probe in one executor on the simulator's clock; the controller
    without a wall-clock budget (realtime=False) unless a test asks for it.

    lockstep=True: the sim node spins and advances one period per command (the real
    closed loop). lockstep=False: the test drives the sim node's simulator itself, so it
    can corrupt or withhold measurements (`drive`).
    """

    def __init__(self, ctx, params, lockstep=True, command_format="joint_state", realtime=False):
        self.ex = SingleThreadedExecutor(context=ctx)
        sim_params = {"dof": 2, "lockstep": True, "command_format": command_format}
        self.sim = M545SimNode(context=ctx, parameter_overrides=_params(sim_params))
        params = {**params, "command_format": command_format}
        self.ctrl = DeePCController(
            context=ctx, parameter_overrides=_params(params), realtime=realtime
        )
        self.probe = rclpy.create_node("probe", context=ctx)
        self.cmd_type = JointState if command_format == "joint_state" else Float64MultiArray
        self.commands, self.diags, self.refs, self._ticks = [], [], [], []
        sub = self.probe.create_subscription
        sub(self.cmd_type, "joint_velocity_commands", self.commands.append, 1000)
        sub(DiagnosticArray, "/diagnostics", self._on_diag, 1000)
        sub(PointStamped, "reference_point", self.refs.append, 1000)
        self.clock_pub = self.probe.create_publisher(ClockMsg, "/clock", 10)
        # a driver publishing with SensorDataQoS (best effort) and a reliable one
        self.joints_pub = self.probe.create_publisher(JointState, "joint_states",
                                                      qos_profile_sensor_data)  # fmt: skip
        self.point_pub = self.probe.create_publisher(PointStamped, "shovel_position", 10)
        self.nodes = [self.ctrl, self.probe] + ([self.sim] if lockstep else [])
        for node in self.nodes:
            self.ex.add_node(node)

    def spin_until(self, predicate, timeout=20.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError("timed out waiting for the controller")
            self.ex.spin_once(timeout_sec=0.01)

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def velocities(self, msg) -> np.ndarray:
        return np.array(msg.velocity if self.cmd_type is JointState else msg.data)

    @property
    def ticks(self) -> list:
        """The controller's per-tick statuses (not the steady-clock state reports)."""
        return self._ticks

    def _on_diag(self, msg):
        status = msg.status[0]
        self.diags.append(status)
        if any(kv.key == "solver_status" for kv in status.values):
            self._ticks.append(status)

    def drive(self, ticks, corrupt=None, stamp_offset=0.0):
        """Step the simulator `ticks` periods with the controller's commands.

        corrupt(i, meas) may change the measurement, return 'stale' to publish only the
        clock (no joint_states / shovel_position) for that period, or return a JointState
        to publish instead of the simulator's. The probe publishes the measurements (joint
        states best effort, the shovel point reliable), stamped `stamp_offset` s from the
        simulator's time.
        """
        cmd = np.zeros(4)
        for i in range(ticks):
            meas = self.sim.sim.step(cmd)
            what = corrupt(i, meas) if corrupt else None
            c0, d0 = len(self.commands), len(self.ticks)
            if what != "stale":
                stamp = stamp_from_seconds(meas.t + stamp_offset)
                js = (
                    what
                    if isinstance(what, JointState)
                    else JointState(
                        name=list(JOINT_NAMES), position=[float(v) for v in meas.joint_positions]
                    )
                )
                js.header.stamp = stamp
                self.joints_pub.publish(js)
                self.point_pub.publish(make_point(meas.shovel_xz, stamp))
            self.clock_pub.publish(ClockMsg(clock=stamp_from_seconds(meas.t)))
            self.spin_until(lambda c0=c0, d0=d0: len(self.commands) > c0 and len(self.ticks) > d0)
            cmd = np.zeros(4)
            cmd[:2] = self.velocities(self.commands[-1])

    def close(self):
        for node in self.nodes:
            self.ex.remove_node(node)
        self.ex.shutdown()
        for node in (self.ctrl, self.probe, self.sim):
            node.destroy_node()


def _params(d: dict):
    return [Parameter(k, value=v) for k, v in d.items()]


@pytest.fixture
def rig_factory(ctx):
    rigs = []

    def make(params, **kwargs):
        rig = Rig(ctx, params, **kwargs)
        rigs.append(rig)
        rig.spin_for(0.2)  # discovery inside the process
        return rig

    yield make
    for rig in rigs:
        rig.close()


def assert_safe(rig, n_min):
    """Every tick published one finite command inside the limits (checked on all)."""
    assert len(rig.commands) >= n_min
    for msg in rig.commands:
        v = rig.velocities(msg)
        assert v.shape == (2,) and np.all(np.isfinite(v)) and np.all(np.abs(v) <= U_MAX)


# ------------------------------------------------------------------ ROS: configure
@pytest.mark.ros
@pytest.mark.parametrize(
    ("overrides", "expect"),
    [
        ({"t_ini": 10}, "'t_ini' is 10 but the artifact has 20"),
        ({"n": 15}, "'n' is 15 but the artifact has 20"),
        ({"dt": 0.1}, "'dt' is 0.1 but the artifact has 0.05"),
        ({"outputs": ["x", "z", "boom"]}, "'outputs' is ['x', 'z', 'boom'] but the artifact"),
        ({"joints": ["boom", "telescope"]}, "'joints' is ['boom', 'telescope'] but the artifact"),
        ({"hankel_file": "/nonexistent/h.npz"}, "not found"),
        ({"hankel_file": ""}, "'hankel_file' is not set"),
        ({"Q": [1.0, 2.0, 3.0]}, "'Q' needs 1 or 2 values"),
        ({"reference.center": [20.0, 10.0]}, "leaves the machine's workspace at (20.50, 10.00)"),
        ({"u_max": [10.0]}, "'u_max' 10 for boom exceeds the machine's limit 0.6"),
        ({"stale_timeout": 0.01}, "'stale_timeout' must be >= dt"),
        ({"hold.joints": ["telescope"]}, "'hold.joints': ['telescope'] not among joints"),
        (
            {"hold.joints": ["dipper"], "hold.position": [0.1, 0.2]},
            "'hold.position' needs one value per hold joint (1)",
        ),
    ],
)
def test_configure_fails_with_a_message_naming_the_problem(ctx, artifact, overrides, expect):
    node = DeePCController(context=ctx, parameter_overrides=_params(
        controller_params(artifact, **overrides)))  # fmt: skip
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert expect in node.last_error, node.last_error
        assert node.controller is None and not node.is_active
    finally:
        node.destroy_node()


@pytest.mark.ros
@pytest.mark.parametrize(
    ("overrides", "expect"),
    [
        ({"command_format": "pwm"}, "'command_format' must be one of"),
        ({"problem": "l0"}, "'problem' must be one of thesis, quadratic"),
        ({"reference.radius": -1.0}, "reference.radius out of range"),
        ({"online.every": 0}, "online.every out of range"),
        ({"hold.gain": -1.0}, "hold.gain out of range"),
        ({"lambda_g": math.nan}, "lambda_g out of range"),
        ({"u_max": [math.nan]}, "'u_max' contains NaN"),
    ],
)
def test_values_outside_their_range_are_refused_when_declared(ctx, artifact, overrides, expect):
    """A params file or -p value outside its descriptor's range or choices never gets in."""
    with pytest.raises(InvalidParameterValueException, match=re.escape(expect)):
        DeePCController(context=ctx, parameter_overrides=_params(
            controller_params(artifact, **overrides)))  # fmt: skip


@pytest.mark.ros
def test_corrupt_artifact_fails_configure_and_a_good_one_then_works(ctx, artifact, tmp_path):
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(b"PK\x03\x04 this is not a zip archive")
    node = DeePCController(context=ctx, parameter_overrides=_params(
        controller_params(bad)))  # fmt: skip
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert "corrupt.npz" in node.last_error
        node.set_parameters([Parameter("hankel_file", value=str(artifact))])
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.controller is not None and node.last_error == ""
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_online_window_wraps_the_solver_for_online_data_updates(ctx, artifact):
    from deepc_ros.core.online import OnlineDeePC

    online = {"online.columns": 11, "online.every": 3}
    params = _params(controller_params(artifact, **online))
    node = DeePCController(context=ctx, parameter_overrides=params)
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        solver = node.controller.solver
        assert isinstance(solver, OnlineDeePC)
        assert (solver.window, solver.every) == (T_INI + N + 10, 3)
    finally:
        node.destroy_node()


def test_osqp_deadline_below_a_refactorization_fixes_rho_and_warns(ctx, artifact):
    """A rho update would overrun a deadline this short: configure fixes rho and warns."""
    params = _params(
        controller_params(artifact, problem="thesis", solver="osqp", time_limit=1.0e-6)
    )
    node = DeePCController(context=ctx, parameter_overrides=params)
    said = []

    class Log:
        def __getattr__(self, level):
            return lambda msg, **_: said.append((level, msg))

    node.get_logger = Log
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        solver = node.controller.solver
        assert solver.adaptive_rho is False and solver.refactor_time > 0
        warned = [m for lvl, m in said if lvl == "warning" and "adaptive rho is off" in m]
        assert len(warned) == 1 and "refactorization took" in warned[0]
    finally:
        node.destroy_node()


# -------------------------------------------------------------- ROS: closed loop
@pytest.mark.ros
@pytest.mark.slow
def test_closed_loop_circle_tracking_in_lockstep(rig_factory, artifact):
    rig = rig_factory(controller_params(artifact, autostart=True))
    assert rig.ctrl.is_active
    rig.sim.advance(np.zeros(4))  # first clock step: the controller's timer starts ticking
    duration = LEAD_IN + PERIOD  # one lap after the lead-in
    rig.spin_until(lambda: rig.sim.last.t >= duration, timeout=120.0)
    assert rig.ctrl.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    rig.spin_for(0.3)  # the zero command is the last one the controller sent
    m = rig.ctrl.run_metrics
    print(
        f"\nclosed loop 2-DOF: c_prec {m['c_prec']:.4f} m, e_max {m['e_max']:.4f} m, "
        f"t_solve avg {m['t_solve_avg'] * 1e3:.1f} ms p99 {m['t_solve_p99'] * 1e3:.1f} ms, "
        f"c_obj {m['c_obj']:.4g}, ticks {m['ticks']}, statuses {m['statuses']}"
    )
    assert m["tracked_ticks"] >= (duration / DT) - T_INI - 5
    assert m["c_prec"] < 0.10 and m["e_max"] < 0.25
    assert m["fallbacks"] == 0 and m["zero_after_fallback"] == 0  # no wall-clock budget
    np.testing.assert_array_equal(rig.velocities(rig.commands[-1]), [0.0, 0.0])  # deactivate
    assert_safe(rig, m["ticks"])
    lags = [float(values_of(s)["measurement_lag_s"]) for s in rig.ticks[5:]]
    assert np.mean(np.isclose(lags, 0.0)) > 0.95  # lockstep: each tick sees its measurement
    # no ERROR once the history is full (WARN marks a plan the solver could not certify)
    assert all(level_of(s) in (OK, WARN) for s in rig.ticks[T_INI + 2 :])
    assert len(rig.refs) >= m["tracked_ticks"]
    r0 = np.array([[p.point.x, p.point.z] for p in rig.refs])
    np.testing.assert_allclose(np.linalg.norm(r0[-50:] - CENTER, axis=1), RADIUS, atol=1e-9)


@pytest.mark.ros
def test_nan_and_stale_inputs_command_zero_then_recover(rig_factory, artifact):
    rig = rig_factory(controller_params(artifact, autostart=True, stale_timeout=0.1),
                      lockstep=False)  # fmt: skip
    rig.drive(T_INI + 8)
    assert values_of(rig.ticks[-1])["mode"] == "deepc"

    def nan_point(i, meas):
        if i == 0:
            meas.shovel_xz = np.array([np.nan, 0.3])

    rig.drive(1, nan_point)
    assert level_of(rig.ticks[-1]) == ERROR
    np.testing.assert_array_equal(rig.velocities(rig.commands[-1]), [0.0, 0.0])  # same tick
    rig.drive(T_INI + 2)
    assert values_of(rig.ticks[-1])["mode"] == "deepc"  # recovered after fresh history
    assert any(level_of(s) == WARN for s in rig.ticks[-T_INI - 2 :])  # while refilling

    n0 = len(rig.ticks)
    rig.drive(4, lambda i, meas: "stale")
    stale = rig.ticks[n0:]
    assert any("stale" in s.message and level_of(s) == ERROR for s in stale[:3])
    for s, msg in zip(stale[2:], rig.commands[-2:], strict=True):
        assert level_of(s) == ERROR
        np.testing.assert_array_equal(rig.velocities(msg), [0.0, 0.0])
    rig.drive(T_INI + 2)
    assert values_of(rig.ticks[-1])["mode"] == "deepc"
    assert_safe(rig, len(rig.ticks))


@pytest.mark.ros
def test_deactivate_commands_zero_and_keeps_run_metrics(rig_factory, artifact):
    rig = rig_factory(controller_params(artifact, autostart=True), lockstep=False)
    rig.drive(T_INI + 6)
    assert np.any(rig.velocities(rig.commands[-1]) != 0.0)
    n = len(rig.commands)
    assert rig.ctrl.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    rig.spin_until(lambda: len(rig.commands) > n)
    np.testing.assert_array_equal(rig.velocities(rig.commands[-1]), [0.0, 0.0])
    m = rig.ctrl.run_metrics
    assert m["ticks"] == T_INI + 6 and m["tracked_ticks"] == 6 and math.isfinite(m["c_prec"])
    rig.sim.publish_state(rig.sim.sim.step(np.zeros(4)))  # clock moves on: no more ticks
    rig.spin_for(0.2)
    assert len(rig.commands) == n + 1 and not rig.ctrl.is_active


@pytest.mark.ros
def test_tiny_time_budget_keeps_commands_finite_and_flowing(rig_factory, artifact):
    params = controller_params(artifact, autostart=True, time_limit=1.0e-6)
    rig = rig_factory(params, lockstep=False)
    ticks = T_INI + 10
    rig.drive(ticks)
    assert_safe(rig, ticks)  # one command every tick, none NaN or out of limits
    modes = [values_of(s)["mode"] for s in rig.ticks]
    first = modes.index(next(m for m in modes if m != "filling"))
    solving = [values_of(s) for s in rig.ticks[first:]]
    assert len(solving) >= 9
    assert all(v["solver_status"] == "time_limit" for v in solving)
    assert all(v["warnings"] for v in solving)  # WARN (fallback) or ERROR (no plan) each tick
    assert rig.ctrl.controller.loop.counts["solves"] == len(solving)
    # a missed deadline is no measurement fault: the history is kept, every tick solves again
    assert "filling" not in modes[first:] and rig.ctrl.controller.loop.history_ready


@pytest.mark.ros
def test_online_update_reports_its_columns_in_diagnostics(rig_factory, artifact):
    """online.columns: once the window has filled, the problem runs on the artifact's columns
    plus the window's, and /diagnostics says how many; commands stay safe throughout."""
    window = T_INI + N + 2
    online = {"online.columns": 3, "online.every": 2}
    rig = rig_factory(controller_params(artifact, autostart=True, **online), lockstep=False)
    ticks = T_INI + window + 5
    rig.drive(ticks)
    assert_safe(rig, ticks)
    cols = [int(values_of(s).get("online_columns", -1)) for s in rig.ticks]
    solving = [c for c in cols if c >= 0]
    assert solving and solving[0] == 0 and solving[-1] == window - T_INI - N + 1, cols
    assert rig.ctrl.controller.solver.rebuilds >= 2


@pytest.mark.ros
def test_float64_multi_array_commands_in_joint_order(rig_factory, artifact):
    rig = rig_factory(
        controller_params(artifact, autostart=True),
        lockstep=False,
        command_format="float64_multi_array",
    )
    rig.drive(T_INI + 6)
    assert all(isinstance(m, Float64MultiArray) for m in rig.commands)
    assert_safe(rig, T_INI + 6)
    assert np.any(rig.velocities(rig.commands[-1]) != 0.0)  # DeePC moves boom/dipper


@pytest.mark.ros
def test_reference_topic_path_sampled_by_time_and_last_pose_held(rig_factory, artifact):
    rig = rig_factory(
        # the test's clock stands still while the path is discovered: no watchdog trip
        controller_params(
            artifact, autostart=True, stale_timeout=1.0, **{"reference.type": "topic"}
        ),
        lockstep=False,
    )
    rig.drive(T_INI + 3)  # no path yet: history fills, then it waits commanding zero
    assert values_of(rig.ticks[-1])["mode"] == "waiting"
    assert level_of(rig.ticks[-1]) == WARN and not rig.refs
    assert all(not np.any(rig.velocities(m)) for m in rig.commands)
    t_now = rig.sim.sim.t
    times = t_now + np.array([0.0, 1.0])
    pts = np.array([[5.5, 0.5], [5.7, 0.6]])
    path = Path()
    for tk, (x, z) in zip(times, pts, strict=True):
        ps = PoseStamped()
        ps.header.stamp = stamp_from_seconds(tk)
        ps.pose.position.x, ps.pose.position.z = x, z
        path.poses.append(ps)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = rig.probe.create_publisher(Path, "reference", latched)
    pub.publish(path)
    rig.spin_until(lambda: rig.ctrl.controller._path is not None)
    rig.drive(30)  # 1.5 s: past the last pose, which is held
    assert values_of(rig.ticks[-1])["mode"] == "deepc"
    for msg in rig.refs:
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        want = [np.interp(t, times, pts[:, 0]), np.interp(t, times, pts[:, 1])]
        np.testing.assert_allclose([msg.point.x, msg.point.z], want, atol=1e-9)
    np.testing.assert_allclose([rig.refs[-1].point.x, rig.refs[-1].point.z], pts[-1])


# ------------------------------------------------------------ ROS: deploy checks
def spin_future(rig, future, timeout=10.0):
    rig.spin_until(future.done, timeout)
    return future.result()


@pytest.mark.ros
def test_every_parameter_has_a_value_a_range_and_the_profiles_default(ctx, artifact):
    """GetParameters for every declared name returns a value (ros2 param dump works), the
    structural ones are read-only, numbers carry their ranges, and the built-in defaults are
    config/m545_2dof.yaml."""
    from rclpy.parameter_client import AsyncParameterClient

    from deepc_ros.core.params import PARAMETERS
    from deepc_ros.profiles import read_profile

    node = DeePCController(context=ctx)
    probe = rclpy.create_node("param_probe", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(probe)

    class R:  # the rig's spin_until for this executor
        def spin_until(self, pred, timeout):
            end = time.monotonic() + timeout
            while not pred() and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.01)

    try:
        client = AsyncParameterClient(probe, "deepc_controller")
        assert client.wait_for_services(timeout_sec=10.0)
        names = list(spin_future(R(), client.list_parameters()).result.names)
        assert {s.name for s in PARAMETERS} <= set(names)
        got = spin_future(R(), client.get_parameters(names)).values
        assert len(got) == len(names)
        unset = [n for n, v in zip(names, got, strict=True) if v.type == 0]
        assert not unset, unset
        described = spin_future(R(), client.describe_parameters(names)).descriptors
        descs = {d.name: d for d in described}
        for spec in PARAMETERS:
            d = descs[spec.name]
            assert d.read_only == (spec.when == "fixed"), spec.name
            if spec.kind == "double" and spec.low is not None:
                assert d.floating_point_range[0].from_value == spec.low, spec.name
            if spec.kind == "int" and spec.high is not None:
                assert d.integer_range[0].to_value == spec.high, spec.name
        profile = read_profile("m545_2dof")
        for spec in PARAMETERS:
            want = profile.get(spec.name)
            have = node.get_parameter(spec.name).value
            want = [] if want is None else want
            assert list(have) == list(want) if spec.kind.endswith("_array") else have == want
    finally:
        ex.shutdown()
        probe.destroy_node()
        node.destroy_node()


@pytest.mark.ros
def test_runtime_changes_applied_at_the_next_tick_or_refused_with_a_reason(rig_factory, artifact):
    rig = rig_factory(controller_params(artifact, autostart=True), lockstep=False)
    rig.drive(T_INI + 5)
    ctrl = rig.ctrl
    solver = ctrl.controller.solver

    def refused(**values):
        params = [Parameter(k.replace("__", "."), value=v) for k, v in values.items()]
        res = ctrl.set_parameters_atomically(params)
        return res.reason if not res.successful else ""

    # refused, with the reason, and nothing changes
    assert "out of range" in refused(lambda_g=-1.0)
    assert "exceeds the machine's limit 0.6" in refused(u_max=[10.0])
    assert "out of range" in refused(reference__radius=50.0)
    assert "leaves the machine's workspace" in refused(reference__center=[20.0, 10.0])
    assert "read-only" in refused(t_ini=10)
    assert "read at configure" in refused(hankel_file="/tmp/other.npz")
    assert "read at configure" in refused(online__columns=4)
    before = ctrl.get_parameter("lambda_g").value
    assert before == solver.config.lambda_g
    assert ctrl.controller.solver is solver and ctrl._pending is None
    # accepted: applied at the next tick, history kept, reference re-anchored at the shovel
    assert refused(lambda_g=2 * before, u_max=[0.3], reference__radius=0.3) == ""
    assert ctrl.controller.solver is solver  # not yet: at the next tick
    rig.drive(1)
    c = ctrl.controller
    point = c._point.value  # the shovel's point at that tick
    assert c.solver is not solver and c.solver.config.lambda_g == 2 * before
    assert c.loop.cfg.u_max.tolist() == [0.3, 0.3] and c.loop.history_ready
    assert values_of(rig.ticks[-1])["mode"] == "deepc"  # no refill: the history stayed
    assert c._reference.radius == 0.3
    np.testing.assert_allclose(c._reference.start, point)  # lead-in from where the shovel was
    rig.drive(10)
    assert all(np.all(np.abs(rig.velocities(m)) <= 0.3 + 1e-12) for m in rig.commands[-10:])


@pytest.mark.ros
@pytest.mark.parametrize(
    ("make", "expect"),
    [
        (lambda q: JointState(name=["boom", "dipper"], position=[math.nan, q[1]]),
         "/joint_states: position of boom is not finite"),
        (lambda q: JointState(name=["bucket", "arm"], position=list(q[:2])),
         "/joint_states: name lacks boom, dipper (has: bucket, arm)"),
        (lambda q: JointState(name=list(JOINT_NAMES), position=list(q[:2])),
         "/joint_states: 2 values in position for 4 names in name"),
    ],
)  # fmt: skip
def test_bad_joint_states_give_error_naming_topic_and_field_and_zero(
    rig_factory, artifact, make, expect
):
    rig = rig_factory(controller_params(artifact, autostart=True), lockstep=False)
    rig.drive(T_INI + 3)
    assert values_of(rig.ticks[-1])["mode"] == "deepc"
    rig.drive(2, lambda i, meas: make(meas.joint_positions))
    for status, msg in zip(rig.ticks[-2:], rig.commands[-2:], strict=True):
        assert level_of(status) == ERROR and status.message.startswith(expect), status.message
        np.testing.assert_array_equal(rig.velocities(msg), [0.0, 0.0])
    rig.drive(T_INI + 2)  # good messages again: recovered
    assert values_of(rig.ticks[-1])["mode"] == "deepc"


@pytest.mark.ros
def test_measurement_lag_is_reported_only_when_the_clocks_agree(rig_factory, artifact):
    rig = rig_factory(controller_params(artifact, autostart=True), lockstep=False)
    rig.drive(5, stamp_offset=1.8e9)  # a driver stamping wall time, the controller on sim time
    assert {values_of(s)["measurement_lag_s"] for s in rig.ticks} == {"n/a (sensor clock differs)"}
    rig.drive(3)
    assert float(values_of(rig.ticks[-1])["measurement_lag_s"]) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.ros
def test_status_at_one_hertz_while_unconfigured_inactive_and_waiting_for_ros_time(
    rig_factory, artifact
):
    rig = rig_factory(controller_params("/nonexistent/h.npz"), lockstep=False)

    def statuses(n):
        n0 = len(rig.diags)
        rig.spin_until(lambda: len(rig.diags) >= n0 + n, timeout=10.0)
        return rig.diags[n0:]

    (s,) = statuses(1)
    assert (level_of(s), s.message) == (OK, "unconfigured: waiting for configure")
    assert s.name == "/deepc_controller: DeePC loop" and s.hardware_id == "m545"
    assert rig.ctrl.trigger_configure() == TransitionCallbackReturn.FAILURE
    (s,) = statuses(1)
    assert level_of(s) == ERROR and "configure failed" in s.message and "not found" in s.message
    rig.ctrl.set_parameters([Parameter("hankel_file", value=str(artifact))])
    assert rig.ctrl.trigger_configure() == TransitionCallbackReturn.SUCCESS
    (s,) = statuses(1)
    assert (level_of(s), values_of(s)["state"]) == (OK, "inactive")
    assert rig.ctrl.trigger_activate() == TransitionCallbackReturn.SUCCESS
    last = statuses(2)[-1]  # no /clock: sim time stands at 0, nothing ticks
    assert values_of(last)["state"] == "active" and "ROS time is not running" in last.message
    assert not rig.commands


@pytest.mark.ros
def test_stopped_clock_gives_zero_and_error_on_the_steady_clock_then_recovers(
    rig_factory, artifact
):
    rig = rig_factory(controller_params(artifact, autostart=True), lockstep=False)
    rig.drive(T_INI + 5)
    assert np.any(rig.velocities(rig.commands[-1]) != 0.0)
    frozen = rig.commands[-1].header.stamp
    n0, t0 = len(rig.commands), len(rig.ticks)
    # /clock stopped: the steady clock goes on
    rig.spin_until(lambda: len(rig.commands) >= n0 + 3 and len(rig.ticks) >= t0 + 3, 10.0)
    for msg in rig.commands[n0:]:
        np.testing.assert_array_equal(rig.velocities(msg), [0.0, 0.0])
        assert msg.header.stamp == frozen  # ROS time did not move
    stopped = rig.ticks[t0:]
    assert all(level_of(s) == ERROR and "ROS time stopped" in s.message for s in stopped)
    rig.drive(T_INI + 2)  # the clock runs again: the history refills and DeePC resumes
    assert values_of(rig.ticks[-1])["mode"] == "deepc"


@pytest.mark.ros
def test_budget_never_exceeds_the_period_or_time_limit(rig_factory, artifact):
    rig = rig_factory(controller_params(artifact, autostart=True, time_limit=0.03),
                      lockstep=False, realtime=True)  # fmt: skip
    rig.drive(T_INI + 10)
    margin = rig.ctrl._budget.margin * 1e3

    def solving(ticks):
        return [values_of(s) for s in ticks if values_of(s)["budget_ms"] != "none"]

    # each solve's budget: at most time_limit and at most the period less the tick's time
    # before the solve, the reserve (after the solve) and the margin
    def within_period(v):  # (or the least budget, when the tick was late already)
        b = float(v["budget_ms"])
        return b <= DT * 1e3 - float(v["reserve_ms"]) - margin + 0.05 or b == 0.5

    for v in solving(rig.ticks):
        assert float(v["budget_ms"]) <= 30.0 + 0.05 and within_period(v)
    rig.ctrl.set_parameters([Parameter("time_limit", value=0.0)])  # the period's cap only
    rig.drive(5)
    assert all(within_period(v) for v in solving(rig.ticks[-5:]))


@pytest.mark.ros
def test_best_effort_and_reliable_publishers_and_subscribers_all_connect(rig_factory, artifact):
    """Measurements from a SensorDataQoS (best effort) and a reliable publisher both reach
    the controller (the rig publishes joint_states best effort); the commands reach a
    reliable and a best-effort subscriber."""
    rig = rig_factory(controller_params(artifact, autostart=True), lockstep=False)
    got = {"reliable": [], "best_effort": []}
    rig.probe.create_subscription(JointState, "joint_velocity_commands",
                                  got["reliable"].append, 10)  # fmt: skip
    rig.probe.create_subscription(JointState, "joint_velocity_commands",
                                  got["best_effort"].append, qos_profile_sensor_data)  # fmt: skip
    rig.spin_for(0.2)
    rig.drive(T_INI + 3)
    c = rig.ctrl.controller
    assert c._joints.ros is not None and c._point.ros is not None
    assert values_of(rig.ticks[-1])["mode"] == "deepc"
    assert len(got["reliable"]) >= T_INI and len(got["best_effort"]) >= T_INI


# ------------------------------------------------------------- ROS-free front end
def test_tick_budget_keeps_the_measured_post_solve_time_and_the_solvers_overrun():
    from deepc_ros.core.controller import TickBudget

    b = TickBudget(0.05, margin=0.002)
    assert b.deadline(10.0) == pytest.approx(10.048)
    for k in range(50):  # 4 ms of work after each solve, no overrun
        b.record(solve_end=k + 0.02, tick_end=k + 0.024, deadline=k + 0.03)
    assert b.reserve == pytest.approx(0.004)
    assert b.deadline(10.0) == pytest.approx(10.044)
    assert b.deadline(10.0, available=0.03) == pytest.approx(10.024)  # a late tick
    for k in range(100):  # the solver overran its deadline by 6 ms
        b.record(solve_end=k + 0.046, tick_end=k + 0.050, deadline=k + 0.040)
    assert b.reserve == pytest.approx(0.010)
    assert b.deadline(10.0) == pytest.approx(10.038)
    for k in range(100):  # ... by 100 ms whatever its budget: at most a quarter period kept
        b.record(solve_end=k + 0.140, tick_end=k + 0.144, deadline=k + 0.040)
    assert b.reserve == pytest.approx(0.004 + 0.0125)


def test_each_solve_gets_the_time_left_to_the_deadline_at_most_time_limit(artifact):
    from deepc_ros.core.controller import MIN_BUDGET, _Budgeted

    class Solver:
        def solve(self, u_ini, y_ini, r, time_limit=None):
            self.got = time_limit
            return None

    s = Solver()
    b = _Budgeted(s)
    b.time_limit, b.deadline = 0.045, time.perf_counter() + 0.030
    b.solve(None, None, None)
    assert 0.0 < s.got <= 0.030 and b.given == s.got and b.ended is not None
    b.deadline = time.perf_counter() + 1.0
    b.solve(None, None, None)
    assert s.got == 0.045
    b.deadline = time.perf_counter() - 1.0  # already late: the least budget, never negative
    b.solve(None, None, None)
    assert s.got == MIN_BUDGET
    b.time_limit, b.deadline = None, None
    b.solve(None, None, None)
    assert s.got is None


def test_controller_prepare_refuses_and_apply_keeps_the_history(artifact):
    from deepc_ros.core.controller import Controller, artifact_facts
    from deepc_ros.core.params import ControllerSettings, ParameterError
    from deepc_ros.profiles import controller_values

    data = HankelData.load(artifact)
    values = controller_values(**{k: v for k, v in controller_params(artifact).items()
                                  if k != "use_sim_time"})  # fmt: skip

    def resolved(**changes):
        return ControllerSettings.from_values(
            {**values, **{k.replace("__", "."): v for k, v in changes.items()}}
        ).resolve(artifact_facts(data))

    ctrl = Controller(resolved(), data)
    u, y = collect(60, seed=3)
    for k in range(T_INI + 3):
        t = (k + 1) * DT
        ctrl.joint_state(["boom", "dipper"], [0.75, 0.03], now=t, steady=t)
        ctrl.shovel_point(y[k], now=t, steady=t)
        ctrl.tick(t, t)
    assert ctrl.loop.history_ready
    with pytest.raises(ParameterError, match="'hold.gain' is read at configure"):
        ctrl.prepare(resolved(hold__gain=1.0))
    with pytest.raises(ParameterError, match="workspace"):
        ctrl.prepare(resolved(reference__center=[0.0, 9.0]))
    old = ctrl.solver
    change = ctrl.prepare(resolved(stale_timeout=0.2))
    assert change.solver is None and change.changed == ("stale_timeout",) and ctrl.solver is old
    ctrl.apply(change)
    assert ctrl.loop.cfg.stale_timeout == 0.2 and ctrl.solver is old
    ctrl.apply(resolved(lambda_g=7.0, reference__radius=0.4))
    assert ctrl.solver is not old and ctrl.solver.config.lambda_g == 7.0
    assert ctrl.loop.history_ready and ctrl._reference is None  # re-anchored at the next tick
    t = (T_INI + 4) * DT
    tick = ctrl.tick(t, t)
    assert tick.mode == "deepc"
    np.testing.assert_allclose(tick.r_now, y[T_INI + 2])


# ---------------------------------------------------------------------- executable
@pytest.mark.ros
def test_executable_bad_artifact_one_line_and_exit_1(tmp_path):
    bad = tmp_path / "missing.npz"
    proc = subprocess.run(
        [sys.executable, "-m", "deepc_ros.nodes.deepc_controller", "--ros-args",
         "-p", "autostart:=true", "-p", f"hankel_file:={bad}"],
        capture_output=True, text=True, timeout=60, env=os.environ.copy(),
    )  # fmt: skip
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.splitlines() if "not found" in ln]
    assert len(lines) == 1 and lines[0].endswith(f"Hankel artifact not found: {bad}")
    assert "Traceback" not in proc.stderr

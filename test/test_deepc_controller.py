"""deepc_controller: the per-tick logic (no ROS) and the lifecycle node (launch-free, sim time).

The ROS tests run the controller, the m545_sim node and a probe node in one executor on
simulated time. The artifact is built from M545Sim data (smooth sums of sines of varying
frequency plus a slowly orbiting offset, the thesis's recommendation) with
HankelData.from_trajectories, in the row convention of build_hankel ('same': y_k is measured
before u_k acts).

Documented bound: the 2-DOF closed loop on a circle of radius 0.5 m, period 20 s about
(5.5, 0.5) m (4 s lead-in, one lap, T = 250, T_ini = N = 20, lambda_g = 30) reaches
c_prec < 0.10 m and e_max < 0.25 m over the run, lead-in included. Measured here: c_prec
0.028 m, e_max 0.120 m (deterministic in lockstep); 0.03-0.05 m on other data seeds.
"""

import math
import os
import pathlib
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseStamped
from nav_msgs.msg import Path
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from deepc_ros.core.control_loop import (
    ERROR,
    OK,
    WARN,
    ControlLoop,
    JointHold,
    LoopConfig,
    check_artifact,
)
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.kinematics import inverse_kinematics_2dof
from deepc_ros.nodes.common import stamp_from_seconds
from deepc_ros.nodes.deepc_controller import DeePCController
from deepc_ros.nodes.m545_sim import M545SimNode
from deepc_ros.sim.m545 import M545Sim
from deepc_ros.tools.tune import load_params_file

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


SOLVER = __import__("os").environ.get("DEEPC_TEST_SOLVER", "dense")


def controller_params(path, **overrides) -> dict:
    """Controller parameters of these tests (OSQP at 1e-4: fast enough for 2 cores)."""
    params = {
        "hankel_file": str(path),
        "joints": JOINTS,
        "outputs": OUTPUTS,
        "t_ini": T_INI,
        "n": N,
        "dt": DT,
        "Q": [1000.0],
        "R": [1.0],
        "lambda_g": 30.0,
        "lambda_y": 1.0e5,
        "lambda_u": 10.0,
        "lambda_a": 10.0,
        "u_min": [-U_MAX],
        "u_max": [U_MAX],
        "time_limit": 0.0,  # lockstep: the simulation waits, so no wall-clock deadline
        "solver": SOLVER,
        "reference.center": CENTER,
        "reference.radius": RADIUS,
        "reference.period": PERIOD,
        "reference.lead_in": LEAD_IN,
        "use_sim_time": True,
    }
    params.update(overrides)
    return params


# ------------------------------------------------------- control loop without ROS
class FakeSolver:
    """Returns plans whose rows are distinguishable; statuses scripted per call."""

    def __init__(self, m=2, n=4, t_ini=3, p=2, statuses=(), plan=None):
        self.m, self.n, self.t_ini, self.p = m, n, t_ini, p
        self.statuses = list(statuses)
        self.plan = plan
        self.calls = []
        self.u_refs = []
        self.resets = 0

    def solve(self, u_ini, y_ini, r, **kwargs):
        self.calls.append((u_ini.copy(), y_ini.copy(), r.copy()))
        self.u_refs.append(kwargs.pop("u_ref", None))
        assert not kwargs, kwargs
        status = self.statuses.pop(0) if self.statuses else "solved"
        if status == "raise":
            raise RuntimeError("solver crashed")
        k = len(self.calls)
        u = (
            self.plan
            if self.plan is not None
            else (0.01 * k + 0.001 * np.arange(self.n)[:, None] * np.ones((1, self.m)))
        )
        return SimpleNamespace(
            u=np.array(u, dtype=float), status=status, cost=2.0, solve_time=0.001,
            g=np.zeros(5), sigma=np.zeros((self.t_ini, self.p)),
        )  # fmt: skip

    def reset(self):
        self.resets += 1


def make_loop(pairing="same", statuses=(), max_fallback_ticks=2, plan=None, **kw):
    solver = FakeSolver(statuses=statuses, plan=plan)
    cfg = LoopConfig(
        m=2, p=2, t_ini=3, n=4, dt=DT, u_min=-U_MAX, u_max=U_MAX, stale_timeout=2 * DT,
        max_fallback_ticks=max_fallback_ticks, pairing=pairing, **kw,
    )  # fmt: skip
    return ControlLoop(solver, cfg), solver


def run_ticks(loop, k0, k1, y_of=lambda k: [k, -k], fresh=True):
    out = []
    for k in range(k0, k1):
        t = k * DT
        out.append(loop.tick(t, y_of(k), t if fresh else 0.0, np.zeros((4, 2))))
    return out


@pytest.mark.parametrize("pairing", ["same", "next"])
def test_loop_fills_history_with_zero_then_uses_the_commands_it_sent(pairing):
    loop, solver = make_loop(pairing)
    res = run_ticks(loop, 0, 3)
    assert [r.mode for r in res] == ["filling"] * 3
    assert all(r.level == OK and not np.any(r.u) for r in res)
    assert not solver.calls
    first = run_ticks(loop, 3, 5)
    assert [r.mode for r in first] == ["deepc", "deepc"]
    u_ini, y_ini, _ = solver.calls[0]
    np.testing.assert_array_equal(u_ini, np.zeros((3, 2)))  # the zeros actually sent
    # 'same': rows (u_i, y_i) of ticks 0..2; 'next': y one tick after each command, 1..3
    rows = [0, 1, 2] if pairing == "same" else [1, 2, 3]
    np.testing.assert_array_equal(y_ini, [[k, -k] for k in rows])
    u_ini2, _, _ = solver.calls[1]
    np.testing.assert_array_equal(u_ini2[-1], first[0].u)  # the command sent at tick 3
    assert loop.cfg.horizon_offset == (0 if pairing == "same" else 1)


def test_hold_pulls_held_joints_toward_the_pose_of_the_first_tick():
    """JointHold: u_ref = clip(gain (pose - q)) on the held inputs, 0 elsewhere; the pose is
    latched at the first tick; missing joint positions are a fault (zero, ERROR)."""
    hold = JointHold(inputs=(1,), gain=0.5, max_rate=0.1)
    loop, solver = make_loop(hold=hold)
    q_of = lambda k: np.array([0.0, 1.0 + 0.02 * k])  # noqa: E731  the held joint drifts
    for k in range(6):
        loop.tick(k * DT, [k, -k], k * DT, np.zeros((4, 2)), joints=q_of(k))
    assert loop.hold_position == (1.0,)
    assert len(solver.u_refs) == 3
    for k, u_ref in zip(range(3, 6), solver.u_refs, strict=True):
        np.testing.assert_allclose(u_ref, [0.0, 0.5 * (1.0 - q_of(k)[1])])
    far = loop.tick(6 * DT, [6, -6], 6 * DT, np.zeros((4, 2)), joints=[0.0, 3.0])
    np.testing.assert_allclose(solver.u_refs[-1], [0.0, -0.1])  # clipped at max_rate
    assert far.mode == "deepc"
    missing = loop.tick(7 * DT, [7, -7], 7 * DT, np.zeros((4, 2)), joints=[0.0, np.nan])
    assert missing.level == ERROR and not np.any(missing.u) and "held joints" in missing.message
    # a configured pose is used as given; without a hold the solver gets no u_ref at all
    fixed, solver2 = make_loop(hold=JointHold(inputs=(0,), position=(0.5,)))
    run = [fixed.tick(k * DT, [k, -k], k * DT, np.zeros((4, 2)), joints=[0.2, 0.0])
           for k in range(4)]  # fmt: skip
    assert run[-1].mode == "deepc" and fixed.hold_position == (0.5,)
    np.testing.assert_allclose(solver2.u_refs[-1], [0.3 * 0.3, 0.0])
    plain, solver3 = make_loop()
    run_ticks(plain, 0, 4)
    assert solver3.u_refs == [None]


@pytest.mark.parametrize(
    ("kw", "expect"),
    [
        (dict(inputs=()), "distinct input indices"),
        (dict(inputs=(1, 1)), "distinct input indices"),
        (dict(inputs=(0,), gain=-1.0), "gain must be >= 0"),
        (dict(inputs=(0,), max_rate=0.0), "max_rate must be > 0"),
        (dict(inputs=(0, 1), position=(0.1,)), "one finite value per hold joint \\(2\\)"),
    ],
)
def test_bad_hold_settings_are_named(kw, expect):
    with pytest.raises(ValueError, match=expect):
        JointHold(**kw)
    with pytest.raises(ValueError, match="exceed the 2 inputs"):
        make_loop(hold=JointHold(inputs=(2,)))


def test_stale_or_non_finite_input_gives_zero_error_and_recovers():
    loop, solver = make_loop()
    run_ticks(loop, 0, 6)
    assert loop.history_ready and solver.calls
    stale = loop.tick(6 * DT, [6, -6], 6 * DT - 3 * DT, np.zeros((4, 2)))  # 3 periods old
    assert stale.mode == "stopped" and stale.level == ERROR and "stale" in stale.message
    assert not np.any(stale.u) and not loop.history_ready and solver.resets == 1
    ok_age = loop.tick(7 * DT, [7, -7], 5 * DT, np.zeros((4, 2)))  # exactly 2 periods: fine
    assert ok_age.mode == "filling" and ok_age.level == WARN  # recovering
    nan = loop.tick(8 * DT, [np.nan, 1.0], 8 * DT, np.zeros((4, 2)))
    assert nan.mode == "stopped" and nan.level == ERROR and not np.any(nan.u)
    missing = loop.tick(9 * DT, [1.0, 1.0], None, np.zeros((4, 2)))
    assert missing.level == ERROR and "no measurement" in missing.message
    calls = len(solver.calls)
    rec = run_ticks(loop, 10, 14)
    assert [r.mode for r in rec] == ["filling"] * 3 + ["deepc"]  # fresh T_ini history
    assert rec[-1].level == OK and len(solver.calls) == calls + 1
    assert loop.counts["stale"] == 2 and loop.counts["non_finite"] == 1


def test_tracking_error_guard_latches_zero_command_until_a_new_loop():
    loop, solver = make_loop(max_tracking_error=0.5)
    ok = [loop.tick(k * DT, [k, -k], k * DT, np.zeros((4, 2)), point=[5.0, 0.0],
                    point_ref=[5.3, 0.0]) for k in range(6)]  # fmt: skip
    assert ok[-1].mode == "deepc" and np.any(ok[-1].u)  # 0.3 m: within the guard
    far = loop.tick(6 * DT, [6, -6], 6 * DT, np.zeros((4, 2)), point=[5.0, 0.0],
                    point_ref=[5.0, 0.6])  # fmt: skip
    assert far.mode == "stopped" and far.level == ERROR and not np.any(far.u)
    assert "tracking error 0.600 m" in far.message
    calls = len(solver.calls)
    # latched: back near the reference, fresh measurements, still zero and no solve
    later = [loop.tick(k * DT, [k, -k], k * DT, np.zeros((4, 2)), point=[5.0, 0.0],
                       point_ref=[5.0, 0.0]) for k in range(7, 15)]  # fmt: skip
    assert all(r.mode == "stopped" and not np.any(r.u) for r in later)
    assert len(solver.calls) == calls and loop.counts["tracking_error_stops"] == 1
    with pytest.raises(ValueError, match="max_tracking_error"):
        make_loop(max_tracking_error=0.0)


def test_fallback_walks_the_previous_plan_then_stops_with_error():
    statuses = ["solved", "time_limit", "raise", "failed", "infeasible", "solved"]
    loop, solver = make_loop(statuses=statuses, max_fallback_ticks=2)
    run_ticks(loop, 0, 3)
    res = run_ticks(loop, 3, 9)
    plan = 0.01 + 0.001 * np.arange(4)  # plan of call 1, per row (both joints equal)
    assert [r.mode for r in res] == ["deepc", "fallback", "fallback", "stopped", "stopped",
                                     "deepc"]  # fmt: skip
    assert [r.level for r in res] == [OK, WARN, WARN, ERROR, ERROR, OK]
    np.testing.assert_allclose(res[1].u, plan[1])
    np.testing.assert_allclose(res[2].u, plan[2])
    assert "RuntimeError" in res[2].message
    assert not np.any(res[3].u) and not np.any(res[4].u)
    assert loop.counts["fallbacks"] == 2 and loop.counts["zero_after_fallback"] == 2
    assert all(np.all(np.isfinite(r.u)) for r in res)


def test_commands_are_clipped_and_non_finite_plans_never_sent():
    loop, _ = make_loop(plan=np.full((4, 2), 7.0))
    run_ticks(loop, 0, 3)
    (res,) = run_ticks(loop, 3, 4)
    np.testing.assert_array_equal(res.u, [U_MAX, U_MAX])
    bad = np.full((4, 2), 0.1)
    bad[0, 1] = np.nan
    loop2, _ = make_loop(plan=bad, max_fallback_ticks=3)
    run_ticks(loop2, 0, 3)
    (res2,) = run_ticks(loop2, 3, 4)
    assert res2.mode == "stopped" and res2.level == ERROR and not np.any(res2.u)
    assert "non-finite plan" in res2.message


def test_clock_jump_back_restarts_history_and_log_covers_tracking_only():
    loop, _ = make_loop()
    for k in range(6):
        loop.tick(k * DT, [k, -k], k * DT, np.zeros((4, 2)), point=[1.0, 0.0], point_ref=[1, 1])
    m = loop.metrics()
    assert m["tracked_ticks"] == 3  # ticks 3..5: filling ticks are not tracking
    assert m["c_prec"] == pytest.approx(1.0) and m["e_max"] == pytest.approx(1.0)
    assert m["c_obj"] == pytest.approx(6.0) and m["solves"] == 3
    res = loop.tick(0.0, [0, 0], 0.0, np.zeros((4, 2)))  # simulation was reset
    assert res.mode == "filling"


@pytest.mark.parametrize(
    ("field", "meta"),
    [
        ("input_names", {"input_names": ["boom", "telescope"]}),
        ("output_names", {"output_names": ["x", "z", "boom"]}),
        ("t_ini", {"t_ini": 25}),
        ("n", {"n": 10}),
        ("dt", {"dt": 0.1}),
    ],
)
def test_check_artifact_names_the_mismatched_field(field, meta):
    good = {"input_names": JOINTS, "output_names": OUTPUTS, "t_ini": 20, "n": 20, "dt": 0.05}
    check_artifact(good, inputs=JOINTS, outputs=OUTPUTS, t_ini=20, n=20, dt=0.05)
    with pytest.raises(ValueError, match=f"artifact {field} is"):
        check_artifact({**good, **meta}, inputs=JOINTS, outputs=OUTPUTS, t_ini=20, n=20, dt=0.05)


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
    """Controller + m545_sim + probe in one executor on the simulator's clock.

    lockstep=True: the sim node spins and advances one period per command (the real
    closed loop). lockstep=False: the test drives the sim node's simulator itself, so it
    can corrupt or withhold measurements (`drive`).
    """

    def __init__(self, ctx, params, lockstep=True, command_format="joint_state"):
        self.ex = SingleThreadedExecutor(context=ctx)
        sim_params = {"dof": 2, "lockstep": True, "command_format": command_format}
        self.sim = M545SimNode(context=ctx, parameter_overrides=_params(sim_params))
        params = {**params, "command_format": command_format}
        self.ctrl = DeePCController(context=ctx, parameter_overrides=_params(params))
        self.probe = rclpy.create_node("probe", context=ctx)
        self.cmd_type = JointState if command_format == "joint_state" else Float64MultiArray
        self.commands, self.diags, self.refs = [], [], []
        sub = self.probe.create_subscription
        sub(self.cmd_type, "joint_velocity_commands", self.commands.append, 1000)
        sub(DiagnosticArray, "/diagnostics", lambda m: self.diags.append(m.status[0]), 1000)
        sub(PointStamped, "reference_point", self.refs.append, 1000)
        self.clock_pub = self.probe.create_publisher(ClockMsg, "/clock", 10)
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

    def drive(self, ticks, corrupt=None):
        """Step the simulator `ticks` periods with the controller's commands.

        corrupt(i, meas) may change the measurement or return 'stale' to publish only the
        clock (no joint_states / shovel_position) for that period.
        """
        cmd = np.zeros(4)
        for i in range(ticks):
            meas = self.sim.sim.step(cmd)
            what = corrupt(i, meas) if corrupt else None
            c0, d0 = len(self.commands), len(self.diags)
            if what == "stale":
                self.clock_pub.publish(ClockMsg(clock=stamp_from_seconds(meas.t)))
            else:
                self.sim.publish_state(meas)
            self.spin_until(lambda c0=c0, d0=d0: len(self.commands) > c0 and len(self.diags) > d0)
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
        ({"t_ini": 10}, "artifact t_ini is 20"),
        ({"n": 15}, "artifact n is 20"),
        ({"dt": 0.1}, "artifact dt is 0.05"),
        ({"outputs": ["x", "z", "boom"]}, "artifact output_names"),
        ({"joints": ["boom", "telescope"]}, "artifact input_names"),
        ({"hankel_file": "/nonexistent/h.npz"}, "not found"),
        ({"hankel_file": ""}, "'hankel_file' is not set"),
        ({"command_format": "pwm"}, "'command_format'"),
        ({"Q": [1.0, 2.0, 3.0]}, "'Q' needs 1 or 2 values"),
        ({"joints": ["boom", "stick"]}, "unknown joint 'stick'"),
        ({"outputs": ["boom", "dipper"]}, "must list x and z"),
        ({"reference.radius": -1.0}, "radius"),
        ({"stale_timeout": 0.01}, "'stale_timeout'"),
        ({"g_norm": "l0"}, "g_norm must be one of l1, l2"),
        ({"rate_norm": "l1"}, "rate_norm must be one of inf, l2"),
        ({"online.window": 5}, "'online.window' must be 0 (off) or >= t_ini + n"),
        ({"online.window": 200, "online.every": 0}, "'online.every' must be >= 1"),
        ({"hold.joints": ["telescope"]}, "'hold.joints': ['telescope'] not in 'joints'"),
        ({"hold.joints": ["dipper"], "hold.gain": -1.0}, "'hold.*': hold gain must be >= 0"),
        (
            {"hold.joints": ["dipper"], "hold.position": [0.1, 0.2]},
            "one finite value per hold joint (1)",
        ),
    ],
)
def test_configure_fails_with_a_message_naming_the_problem(ctx, artifact, overrides, expect):
    node = DeePCController(context=ctx, parameter_overrides=_params(
        controller_params(artifact, **overrides)))  # fmt: skip
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert expect in node.last_error
        assert node.loop is None and not node.is_active
    finally:
        node.destroy_node()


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
        assert node.loop is not None and node.last_error == ""
    finally:
        node.destroy_node()


@pytest.mark.ros
def test_online_window_wraps_the_solver_for_online_data_updates(ctx, artifact):
    from deepc_ros.core.online import OnlineDeePC

    online = {"online.window": T_INI + N + 10, "online.every": 3}
    params = _params(controller_params(artifact, **online))
    node = DeePCController(context=ctx, parameter_overrides=params)
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert isinstance(node.solver, OnlineDeePC)
        assert (node.solver.window, node.solver.every) == (T_INI + N + 10, 3)
    finally:
        node.destroy_node()


def test_osqp_deadline_below_a_refactorization_fixes_rho_and_warns(ctx, artifact):
    """A rho update would overrun a deadline this short: configure fixes rho and warns."""
    params = _params(controller_params(artifact, solver="osqp", time_limit=1.0e-6))
    node = DeePCController(context=ctx, parameter_overrides=params)
    said = []

    class Log:
        def __getattr__(self, level):
            return lambda msg, **_: said.append((level, msg))

    node.get_logger = Log
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.solver.adaptive_rho is False and node.solver.refactor_time > 0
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
    assert m["fallbacks"] == 0 and m["stale"] == 0
    np.testing.assert_array_equal(rig.velocities(rig.commands[-1]), [0.0, 0.0])  # deactivate
    assert_safe(rig, m["ticks"])
    lags = [float(values_of(s)["measurement_lag_s"]) for s in rig.diags[5:]]
    assert np.mean(np.isclose(lags, 0.0)) > 0.95  # lockstep: each tick sees its measurement
    # no ERROR once the history is full (WARN marks a plan the solver could not certify)
    assert all(level_of(s) in (OK, WARN) for s in rig.diags[T_INI + 2 :])
    assert len(rig.refs) >= m["tracked_ticks"]
    r0 = np.array([[p.point.x, p.point.z] for p in rig.refs])
    np.testing.assert_allclose(np.linalg.norm(r0[-50:] - CENTER, axis=1), RADIUS, atol=1e-9)


@pytest.mark.ros
def test_nan_and_stale_inputs_command_zero_then_recover(rig_factory, artifact):
    rig = rig_factory(controller_params(artifact, autostart=True), lockstep=False)
    rig.drive(T_INI + 8)
    assert values_of(rig.diags[-1])["mode"] == "deepc"

    def nan_point(i, meas):
        if i == 0:
            meas.shovel_xz = np.array([np.nan, 0.3])

    rig.drive(1, nan_point)
    assert level_of(rig.diags[-1]) == ERROR
    np.testing.assert_array_equal(rig.velocities(rig.commands[-1]), [0.0, 0.0])  # same tick
    rig.drive(T_INI + 2)
    assert values_of(rig.diags[-1])["mode"] == "deepc"  # recovered after fresh history
    assert any(level_of(s) == WARN for s in rig.diags[-T_INI - 2 :])  # while refilling

    n0 = len(rig.diags)
    rig.drive(4, lambda i, meas: "stale")
    stale = rig.diags[n0:]
    assert any("stale" in s.message and level_of(s) == ERROR for s in stale[:3])
    for s, msg in zip(stale[2:], rig.commands[-2:], strict=True):
        assert level_of(s) == ERROR
        np.testing.assert_array_equal(rig.velocities(msg), [0.0, 0.0])
    rig.drive(T_INI + 2)
    assert values_of(rig.diags[-1])["mode"] == "deepc"
    assert_safe(rig, len(rig.diags))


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
    solving = [values_of(s) for s in rig.diags if values_of(s)["mode"] != "filling"]
    assert len(solving) >= 9
    assert all(v["solver_status"] == "time_limit" for v in solving)
    assert all(v["warnings"] for v in solving)  # WARN (fallback) or ERROR (no plan) each tick
    assert rig.ctrl.loop.counts["solves"] == len(solving)


@pytest.mark.ros
def test_online_update_reports_its_columns_in_diagnostics(rig_factory, artifact):
    """online.window: once the window has filled, the problem runs on the artifact's columns
    plus the window's, and /diagnostics says how many; commands stay safe throughout."""
    window = T_INI + N + 2
    online = {"online.window": window, "online.every": 2}
    rig = rig_factory(controller_params(artifact, autostart=True, **online), lockstep=False)
    ticks = T_INI + window + 5
    rig.drive(ticks)
    assert_safe(rig, ticks)
    cols = [int(values_of(s).get("online_columns", -1)) for s in rig.diags]
    solving = [c for c in cols if c >= 0]
    assert solving and solving[0] == 0 and solving[-1] == window - T_INI - N + 1, cols
    assert rig.ctrl.solver.rebuilds >= 2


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
        controller_params(artifact, autostart=True, **{"reference.type": "topic"}),
        lockstep=False,
    )
    rig.drive(T_INI + 3)  # no path yet: history fills, then it waits commanding zero
    assert values_of(rig.diags[-1])["mode"] == "waiting"
    assert level_of(rig.diags[-1]) == WARN and not rig.refs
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
    rig.spin_until(lambda: rig.ctrl._path is not None)
    rig.drive(30)  # 1.5 s: past the last pose, which is held
    assert values_of(rig.diags[-1])["mode"] == "deepc"
    for msg in rig.refs:
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        want = [np.interp(t, times, pts[:, 0]), np.interp(t, times, pts[:, 1])]
        np.testing.assert_allclose([msg.point.x, msg.point.z], want, atol=1e-9)
    np.testing.assert_allclose([rig.refs[-1].point.x, rig.refs[-1].point.z], pts[-1])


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


@pytest.mark.ros
def test_executable_sigint_sends_zero_and_logs_metrics(artifact):
    proc = subprocess.Popen(
        [sys.executable, "-m", "deepc_ros.nodes.deepc_controller", "--ros-args",
         "-p", "autostart:=true", "-p", f"hankel_file:={artifact}",
         "-p", "t_ini:=20", "-p", "n:=20"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy(),
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        lines = []
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "no measurement yet" in line:  # ticking at 20 Hz wall time, zero commands
                break
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "run: c_prec" in text and "Traceback" not in text
    assert "could not publish the zero command" not in text  # context still up at SIGINT


# -------------------------------------------------------------------- config files
CONFIG = pathlib.Path(__file__).resolve().parents[1] / "config"


def _yaml_params(name: str) -> list:
    """The file's deepc_controller parameters (nested keys joined by '.') as rclpy Parameters.

    Not rclpy's parameter_dict_from_yaml_file: it re-parses str(value), which turns a double
    such as 1e-05 into a string (rcl's own --params-file parser reads it as a double).
    """
    return [Parameter(k, value=v) for k, v in load_params_file(CONFIG / name).items()]


def test_2dof_config_file_carries_the_pipelines_measured_settings():
    """config/m545_2dof.yaml = pipeline.CONTROLLER_DEFAULTS[2] (what the README measures)."""
    from deepc_ros.tools.pipeline import CONTROLLER_DEFAULTS

    values = {p.name: p.value for p in _yaml_params("m545_2dof.yaml")}
    for key, want in CONTROLLER_DEFAULTS[2].items():
        got = list(values[key]) if isinstance(want, list) else values[key]
        assert got == want, key
    assert values["time_limit"] == 0.045


def test_4dof_config_file_holds_the_redundant_joints_as_the_pipeline_does():
    """config/m545_4dof.yaml carries pipeline.HOLD_4DOF (R 100 and the hold.* parameters)."""
    from deepc_ros.tools.pipeline import CONTROLLER_DEFAULTS, HOLD_4DOF

    values = {p.name: p.value for p in _yaml_params("m545_4dof.yaml")}
    for key, want in HOLD_4DOF.items():
        got = list(values[key]) if isinstance(want, list) else values[key]
        assert got == want == CONTROLLER_DEFAULTS[4][key], key
    assert "hold.joints" not in CONTROLLER_DEFAULTS[2]


@pytest.mark.ros
def test_config_files_declare_known_parameters_and_validate(ctx, tmp_path):
    values = {p.name: p.value for p in _yaml_params("m545_2dof.yaml")}
    u, y = collect(T_DATA)
    artifact = HankelData.from_trajectories(
        u, y, values["t_ini"], values["n"], dt=DT, input_names=JOINTS, output_names=OUTPUTS
    ).save(tmp_path / "h.npz")
    two = DeePCController(
        context=ctx,
        parameter_overrides=[*_yaml_params("m545_2dof.yaml"),
                             Parameter("hankel_file", value=str(artifact))],
    )  # fmt: skip
    four = DeePCController(
        "deepc_4dof",
        context=ctx,
        parameter_overrides=[*_yaml_params("m545_4dof.yaml"),
                             Parameter("hankel_file", value=str(tmp_path / "none.npz"))],
    )  # fmt: skip
    try:
        for node, name in ((two, "m545_2dof.yaml"), (four, "m545_4dof.yaml")):
            for p in _yaml_params(name):  # every key is a declared parameter, same type
                assert node.has_parameter(p.name), p.name
                assert node.get_parameter(p.name).type_ == p.type_, p.name
        assert two.trigger_configure() == TransitionCallbackReturn.SUCCESS  # matches artifact
        assert four.get_parameter("joints").value == ["boom", "dipper", "telescope", "shovel"]
        assert four.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert "not found" in four.last_error  # every parameter before the artifact was fine
    finally:
        two.destroy_node()
        four.destroy_node()

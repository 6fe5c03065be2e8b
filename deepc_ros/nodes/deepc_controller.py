"""`deepc_controller`: the 20 Hz DeePC lifecycle node that drives the valve mapping.

configure loads and checks the Hankel artifact against the parameters and builds the solver
once; activate starts a timer on ROS time (sim time in simulation) that calls
`deepc_ros.core.control_loop.ControlLoop` every period and publishes the command, the
reference point in use and a diagnostics status; deactivate, shutdown and SIGINT/SIGTERM
publish a zero command and log the run metrics (also kept in `run_metrics`). All decisions
(history, staleness, fallback) live in the ControlLoop; this node only converts messages.

Parameters are read at configure: change them, then cleanup and configure again. Solver
settings are the remaining DeePCConfig fields under their own names (`solver_settings`).
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.exceptions import (
    NameValidationException,
    ParameterException,
    ParameterUninitializedException,
)
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.time import Time
from sensor_msgs.msg import JointState

from deepc_ros.core.channels import JOINT_NAMES, POINT_NAMES, joint_indices
from deepc_ros.core.control_loop import (
    PAIRINGS,
    ControlLoop,
    JointHold,
    LoopConfig,
    check_artifact,
)
from deepc_ros.core.deepc import RHO_UPDATE_SHARE, DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.online import DEFAULT_EVERY, OnlineDeePC, window_problem
from deepc_ros.core.reference import CircleReference, TimedPath, output_horizon
from deepc_ros.nodes.common import (
    COMMAND_FORMATS,
    command_type,
    flush,
    joint_state_positions,
    make_command,
    make_point,
    point_xz,
)

NODE_NAME = "deepc_controller"
REFERENCE_TYPES = ("circle", "topic")

_DOUBLE_ARRAY = Parameter.Type.DOUBLE_ARRAY
_STRING_ARRAY = Parameter.Type.STRING_ARRAY
#: (name, default, description). A Parameter.Type default declares a parameter that may stay
#: unset (read as None). Names of DeePCConfig fields are passed to DeePCConfig unchanged.
PARAMETERS = (
    ("autostart", False, "configure and activate at start-up (unattended runs)"),
    ("hankel_file", "", "Hankel artifact (.npz) written by build_hankel"),
    ("joints", ["boom", "dipper"], "active joints = DeePC inputs, in command order"),
    ("outputs", ["x", "z"], "DeePC outputs: shovel x, z (required) and optional joint angles"),
    ("command_format", "joint_state", "joint_state (names + velocities) or float64_multi_array"),
    ("pairing", "same", "u/y row convention: 'same' (build_hankel) or 'next' (y after u)"),
    ("t_ini", 25, "past horizon T_ini (periods); must match the artifact"),
    ("n", 25, "prediction horizon N (periods); must match the artifact"),
    ("dt", 0.05, "control period (s); must match the artifact"),
    ("Q", [1000.0], "output weights: one value (times I) or one per output"),
    ("R", [1.0], "input weights: one value (times I) or one per joint"),
    ("lambda_g", 100.0, "weight of ||g||_1 (regularization, thesis 5.2.2)"),
    ("lambda_y", 1.0e5, "weight of ||sigma||_1 (slack on y_ini; .inf = hard constraint)"),
    ("lambda_u", 10.0, "weight of the input slew rate ||du_k||_inf (6.1)"),
    ("lambda_a", 10.0, "weight of the output acceleration ||a_k||_inf (6.2)"),
    ("u_min", [-0.5], "lower velocity limit (rad/s, m/s): one value or one per joint"),
    ("u_max", [0.5], "upper velocity limit (rad/s, m/s): one value or one per joint"),
    ("y_min", _DOUBLE_ARRAY, "lower output bound, one value or one per output (unset: none)"),
    ("y_max", _DOUBLE_ARRAY, "upper output bound, one value or one per output (unset: none)"),
    ("time_limit", 0.04, "solver time budget per tick (s); 0 = no deadline"),
    ("stale_timeout", 0.1, "inputs older than this (s) are stale -> zero command"),
    ("max_fallback_ticks", 5, "ticks that may reuse the previous plan after a solver failure"),
    (
        "max_tracking_error",
        1.0,
        "shovel-reference distance (m) that stops the loop (zero, ERROR) until re-activated; "
        "0 = off",
    ),
    (
        "hold.joints",
        _STRING_ARRAY,
        "redundant joints pulled toward a hold pose through the input cost (4-DOF: telescope, "
        "shovel); unset: none",
    ),
    ("hold.gain", 0.3, "hold: velocity reference per unit of pose error (1/s)"),
    ("hold.max_rate", 0.1, "hold: largest velocity reference (rad/s, m/s)"),
    (
        "hold.position",
        _DOUBLE_ARRAY,
        "hold pose, one value per hold joint (unset: their position at activation)",
    ),
    (
        "online.window",
        0,
        "online data update: samples of the latest closed loop whose Hankel columns join the "
        "artifact's (>= t_ini + n; 0 = off; core/online.py)",
    ),
    (
        "online.every",
        DEFAULT_EVERY,
        "online data update: rebuild the problem every this many ticks",
    ),
    ("reference.type", "circle", "circle (built in) or topic (stamped nav_msgs/Path)"),
    ("reference.center", [5.5, 0.5], "circle centre [x, z] in the cabin frame (m)"),
    ("reference.radius", 0.5, "circle radius (m)"),
    ("reference.period", 20.0, "time for one lap (s)"),
    ("reference.phase", 0.0, "angle (rad) where the lead-in joins the circle; 0 = +x side"),
    ("reference.direction", 1, "1 = counter-clockwise in x-z (x forward, z up), -1 = clockwise"),
    ("reference.lead_in", 5.0, "seconds to blend from the shovel's position onto the circle"),
    ("frame_id", "cabin", "frame of reference_point"),
    ("topics.joint_states", "joint_states", "joint angles in (sensor_msgs/JointState)"),
    ("topics.shovel_position", "shovel_position", "shovel point in (PointStamped)"),
    ("topics.commands", "joint_velocity_commands", "joint velocity commands out"),
    ("topics.reference", "reference", "reference path in (nav_msgs/Path, reference.type=topic)"),
    ("topics.reference_point", "reference_point", "r_0 of each tick out (PointStamped)"),
    ("topics.diagnostics", "/diagnostics", "health out (diagnostic_msgs/DiagnosticArray)"),
)
#: Parameters above that are DeePCConfig fields of the same name.
DEEPC_FIELDS = (
    "t_ini", "n", "dt", "Q", "R", "lambda_g", "lambda_y", "lambda_u", "lambda_a",
    "u_min", "u_max", "y_min", "y_max", "time_limit",
)  # fmt: skip


def solver_settings() -> tuple[tuple[str, object], ...]:
    """The other scalar DeePCConfig fields (solver, max_iter, eps_abs, ...) with defaults.

    They become parameters of the same name, so a solver option added to DeePCConfig is
    settable from YAML without touching this node (one place for its default).
    """
    out = []
    for f in dataclasses.fields(DeePCConfig):
        if f.name in DEEPC_FIELDS or f.default is dataclasses.MISSING:
            continue
        if isinstance(f.default, (bool, int, float, str)):
            out.append((f.name, f.default))
    return tuple(out)


def _vector(name: str, values, size: int) -> np.ndarray | None:
    """A parameter given as one value or `size` values, as a (size,) array (None if unset)."""
    if values is None:
        return None
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.size == 1:
        a = np.full(size, a[0])
    if a.size != size:
        raise ValueError(f"parameter '{name}' needs 1 or {size} values, got {len(values)}")
    if np.any(np.isnan(a)):
        raise ValueError(f"parameter '{name}' contains NaN")
    return a


def _hold(s: dict, joints: list) -> JointHold | None:
    """The `hold.*` settings as a JointHold (None without hold joints); ValueError naming them."""
    held = list(s["hold.joints"] or [])
    if not held:
        return None
    bad = [j for j in held if j not in joints]
    if bad:
        raise ValueError(f"parameter 'hold.joints': {bad} not in 'joints' {joints}")
    try:
        return JointHold(
            inputs=tuple(joints.index(j) for j in held),
            gain=float(s["hold.gain"]),
            max_rate=float(s["hold.max_rate"]),
            position=None if s["hold.position"] is None else tuple(s["hold.position"]),
        )
    except ValueError as exc:
        raise ValueError(f"parameters 'hold.*': {exc}") from None


def _circle(s: dict, **kwargs) -> CircleReference:
    """The circle of the `reference.*` settings (ValueError naming a bad value)."""
    return CircleReference(
        s["reference.center"],
        s["reference.radius"],
        s["reference.period"],
        phase=s["reference.phase"],
        direction=s["reference.direction"],
        lead_in=s["reference.lead_in"],
        **kwargs,
    )


class DeePCController(Node):
    """Managed node running DeePC at 1/dt Hz on the arm's joint velocity commands."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        for name, default, description in PARAMETERS:
            self.declare_parameter(name, default, ParameterDescriptor(description=description))
        self._solver_fields = [name for name, _ in solver_settings()]
        for name, default in solver_settings():
            text = f"solver setting DeePCConfig.{name} (see deepc_ros.core.deepc)"
            self.declare_parameter(name, default, ParameterDescriptor(description=text))
        self.run_metrics: dict = {}
        self.last_error = ""
        self.loop: ControlLoop | None = None
        self._pubs: list = []
        self._subs: list = []
        self._timer = None
        self._active = False
        self._reset_inputs()
        if self.get_parameter("autostart").value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    # ------------------------------------------------------------------ params
    def _param(self, name: str):
        try:
            return self.get_parameter(name).value
        except ParameterUninitializedException:
            return None

    def _read_settings(self) -> dict:
        """All parameters, checked; ValueError with a message naming the bad one."""
        s = {name: self._param(name) for name, _, _ in PARAMETERS}
        s.update({name: self._param(name) for name in self._solver_fields})
        joints = list(s["joints"] or [])
        outputs = list(s["outputs"] or [])
        if not joints:
            raise ValueError("parameter 'joints' is empty")
        try:
            joint_indices(joints)
        except ValueError as exc:
            raise ValueError(f"parameter 'joints': {exc}") from None
        if len(set(joints)) != len(joints):
            raise ValueError(f"parameter 'joints' repeats a joint: {joints}")
        for name in outputs:
            if name not in POINT_NAMES and name not in JOINT_NAMES:
                known = ", ".join(POINT_NAMES + JOINT_NAMES)
                raise ValueError(f"parameter 'outputs': unknown channel '{name}' (known: {known})")
        if len(set(outputs)) != len(outputs) or not set(POINT_NAMES) <= set(outputs):
            raise ValueError(f"parameter 'outputs' must list x and z once each, got {outputs}")
        if s["command_format"] not in COMMAND_FORMATS:
            raise ValueError(
                f"parameter 'command_format' is '{s['command_format']}' "
                f"(use one of {', '.join(COMMAND_FORMATS)})"
            )
        if s["pairing"] not in PAIRINGS:
            raise ValueError(f"parameter 'pairing' must be one of {', '.join(PAIRINGS)}")
        if s["reference.type"] not in REFERENCE_TYPES:
            raise ValueError(
                f"parameter 'reference.type' is '{s['reference.type']}' "
                f"(use one of {', '.join(REFERENCE_TYPES)})"
            )
        if not s["hankel_file"]:
            raise ValueError("parameter 'hankel_file' is not set (path to a build_hankel .npz)")
        dt = float(s["dt"])
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"parameter 'dt' must be > 0 s, got {dt}")
        if not (s["stale_timeout"] >= dt):
            raise ValueError(f"parameter 'stale_timeout' must be >= dt ({dt} s)")
        m, p = len(joints), len(outputs)
        s["Q"] = _vector("Q", s["Q"], p)
        s["R"] = _vector("R", s["R"], m)
        for name, size in (("u_min", m), ("u_max", m), ("y_min", p), ("y_max", p)):
            s[name] = _vector(name, s[name], size)
        s["time_limit"] = float(s["time_limit"]) if s["time_limit"] > 0.0 else None
        s["joints"], s["outputs"] = joints, outputs
        s["hold"] = _hold(s, joints)
        window, every = int(s["online.window"]), int(s["online.every"])
        problem = window_problem(window, int(s["t_ini"]), int(s["n"]))
        if problem:
            raise ValueError(f"parameter 'online.window' {problem}")
        if every < 1:
            raise ValueError(f"parameter 'online.every' must be >= 1, got {every}")
        if s["reference.type"] == "circle":  # check now, not at the first tick
            _circle(s)
        return s

    # -------------------------------------------------------------- lifecycle
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Read parameters, load and check the artifact, build solver and loop once."""
        try:
            s = self._read_settings()
            data = HankelData.load(s["hankel_file"])
            facts = {
                "input_names": list(data.input_names),
                "output_names": list(data.output_names),
                "t_ini": data.t_ini,
                "n": data.n,
                "dt": data.dt,
            }
            check_artifact(
                facts,
                inputs=s["joints"],
                outputs=s["outputs"],
                t_ini=s["t_ini"],
                n=s["n"],
                dt=s["dt"],
            )
            pairing = data.meta.get("pairing")
            if pairing is not None and pairing != s["pairing"]:
                raise ValueError(f"artifact pairing is {pairing} but parameter is {s['pairing']}")
            cfg = DeePCConfig(**{k: s[k] for k in (*DEEPC_FIELDS, *self._solver_fields)})
            if s["online.window"]:
                solver = OnlineDeePC(data, cfg, s["online.window"], s["online.every"])
            else:
                solver = DeePC(data, cfg)
            loop_cfg = LoopConfig(
                m=len(s["joints"]),
                p=len(s["outputs"]),
                t_ini=cfg.t_ini,
                n=cfg.n,
                dt=cfg.dt,
                u_min=s["u_min"],
                u_max=s["u_max"],
                stale_timeout=s["stale_timeout"],
                max_fallback_ticks=s["max_fallback_ticks"],
                pairing=s["pairing"],
                max_tracking_error=s["max_tracking_error"] or math.inf,
                hold=s["hold"],
            )
            loop = ControlLoop(solver, loop_cfg)
            self.settings, self.data, self.solver, self.loop = s, data, solver, loop
            self._input_joints = list(joint_indices(s["joints"]))
            self._create_entities()
        except Exception as exc:  # any failure: one line naming it, state stays unconfigured
            self._destroy_entities()
            self.loop = None
            expected = (ValueError, TypeError, OSError, NameValidationException)
            self.last_error = str(exc) if isinstance(exc, expected) else repr(exc)
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.last_error = ""
        self.get_logger().info(
            f"configured: {len(s['joints'])} joints {s['joints']}, outputs {s['outputs']}, "
            f"T_ini={cfg.t_ini}, N={cfg.n}, {data.columns} columns (hr_y {data.hr_y:.2f}), "
            f"budget {f'{cfg.time_limit} s' if cfg.time_limit else 'none'}, "
            f"pairing {s['pairing']}, reference {s['reference.type']}"
            + (
                f", online update of the last {s['online.window']} samples every "
                f"{s['online.every']} ticks"
                if s["online.window"]
                else ""
            )
        )
        if getattr(solver, "adaptive_rho", True) is False:
            self.get_logger().warning(
                f"OSQP refactorization took {solver.refactor_time * 1e3:.1f} ms, more than "
                f"{RHO_UPDATE_SHARE:.0%} of time_limit: adaptive rho is off (a rho update "
                "refactors without checking the deadline)"
            )
        return super().on_configure(state)

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start the control timer (ROS time) with empty history and a fresh reference."""
        self.loop = ControlLoop(self.solver, self.loop.cfg)
        self.loop.reset()  # the solver must not warm-start from a previous run
        self._reference = None  # the circle starts from where the shovel is now
        self._last_report = None
        self.run_metrics = {}
        self._timer = self.create_timer(self.loop.cfg.dt, self._on_tick)
        self._active = True
        self.get_logger().info(f"active: DeePC at {1.0 / self.loop.cfg.dt:.0f} Hz")
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop the loop: zero command, run metrics logged."""
        self._stop()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Drop publishers, subscriptions and the solver."""
        self._destroy_entities()
        self.loop = None
        return super().on_cleanup(state)

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Zero command (if running) and release everything."""
        self._stop()
        self._destroy_entities()
        return super().on_shutdown(state)

    @property
    def is_active(self) -> bool:
        """True while the control timer runs (lifecycle state 'active')."""
        return self._active

    def stop(self) -> None:
        """Shut the node down cleanly from any state (used by main on SIGINT/SIGTERM)."""
        try:
            self.trigger_shutdown()
        except Exception:  # already finalized
            self._stop()

    # ---------------------------------------------------------------- plumbing
    def _create_entities(self) -> None:
        """Publishers and subscriptions of the configured node (tracked for cleanup)."""
        s = self.settings
        pub = self.create_lifecycle_publisher
        self._pubs.append(pub(command_type(s["command_format"]), s["topics.commands"], 10))
        self._cmd_pub = self._pubs[-1]
        self._pubs.append(pub(PointStamped, s["topics.reference_point"], 10))
        self._ref_pub = self._pubs[-1]
        self._pubs.append(pub(DiagnosticArray, s["topics.diagnostics"], 10))
        self._diag_pub = self._pubs[-1]
        sub = self.create_subscription
        self._subs.append(sub(JointState, s["topics.joint_states"], self._on_joints, 10))
        self._subs.append(sub(PointStamped, s["topics.shovel_position"], self._on_point, 10))
        if s["reference.type"] == "topic":
            latched = QoSProfile(
                depth=1,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL,
            )
            self._subs.append(sub(Path, s["topics.reference"], self._on_path, latched))

    def _destroy_entities(self) -> None:
        while self._pubs:
            self.destroy_lifecycle_publisher(self._pubs.pop())
        while self._subs:
            self.destroy_subscription(self._subs.pop())

    def _reset_inputs(self, keep_path: bool = False) -> None:
        self._joints = np.full(len(JOINT_NAMES), np.nan)
        self._joints_time = None
        self._point = np.full(2, np.nan)
        self._point_time = None
        self._joints_stamp = self._point_stamp = math.nan
        self._reference = None
        if not keep_path:
            self._path = None
        self._last_report = None

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_joints(self, msg: JointState) -> None:
        self._joints = joint_state_positions(msg, JOINT_NAMES)
        self._joints_time = self._now()
        self._joints_stamp = Time.from_msg(msg.header.stamp).nanoseconds * 1e-9

    def _on_point(self, msg: PointStamped) -> None:
        self._point = point_xz(msg)
        self._point_time = self._now()
        self._point_stamp = Time.from_msg(msg.header.stamp).nanoseconds * 1e-9

    def _on_path(self, msg: Path) -> None:
        times = [Time.from_msg(ps.header.stamp).nanoseconds * 1e-9 for ps in msg.poses]
        points = [(ps.pose.position.x, ps.pose.position.z) for ps in msg.poses]
        try:
            if times and not any(times):
                raise ValueError("poses carry no stamps")
            self._path = TimedPath(times, np.array(points).reshape(-1, 2))
        except ValueError as exc:
            self.get_logger().warning(f"ignoring reference path: {exc}")

    # -------------------------------------------------------------------- tick
    def _measurement(self) -> tuple[np.ndarray, float | None]:
        """Outputs y (p,) in `outputs` order and the age reference time (oldest topic)."""
        y = np.empty(len(self.settings["outputs"]))
        for j, name in enumerate(self.settings["outputs"]):
            if name in POINT_NAMES:
                y[j] = self._point[POINT_NAMES.index(name)]
            else:
                y[j] = self._joints[JOINT_NAMES.index(name)]
        times = (self._joints_time, self._point_time)
        return y, None if None in times else min(times)

    def _current_reference(self, t: float):
        """The reference in use: the circle is anchored at the first good shovel point."""
        s = self.settings
        if s["reference.type"] == "topic":
            return self._path
        if self._reference is not None and t < self._reference.t0:
            self._reference = None  # the clock went back (simulation reset): start again
        if self._reference is None and np.all(np.isfinite(self._point)):
            self._reference = _circle(s, start=self._point, t0=t)
        return self._reference

    def _on_tick(self) -> None:
        """One control period: measure, decide (ControlLoop), publish. Never skips a command."""
        stamp = self.get_clock().now()
        try:
            self._control(stamp)
        except Exception as exc:  # a bug must not leave the last command standing
            self._publish_command(self.loop.zero, stamp)
            self.get_logger().error(f"control tick failed, zero command sent: {exc!r}")

    def _control(self, stamp) -> None:
        t = stamp.nanoseconds * 1e-9
        cfg = self.loop.cfg
        y, y_time = self._measurement()
        ref = self._current_reference(t)
        r = r_now = None
        if ref is not None and np.all(np.isfinite(y)):
            r = output_horizon(
                ref, t, cfg.n, cfg.dt, self.settings["outputs"], y, cfg.horizon_offset
            )
            r_now = ref.points([t])[0]
        q = self._joints[self._input_joints]
        res = self.loop.tick(t, y, y_time, r, point=self._point, point_ref=r_now, joints=q)
        self._publish_command(res.u, stamp)
        if r is not None:
            outputs = self.settings["outputs"]
            r0 = (r[0, outputs.index("x")], r[0, outputs.index("z")])
            ahead = stamp + Duration(nanoseconds=int(round(cfg.horizon_offset * cfg.dt * 1e9)))
            self._ref_pub.publish(make_point(r0, ahead.to_msg(), self.settings["frame_id"]))
        self._publish_diagnostics(res, stamp, y_time, t)
        self._log_change(res)

    def _publish_command(self, u, stamp) -> None:
        self._cmd_pub.publish(
            make_command(
                self.settings["joints"], u, stamp.to_msg(), self.settings["command_format"]
            )
        )

    def _publish_diagnostics(self, res, stamp, y_time, t) -> None:
        sol = res.solution
        sigma_l1 = g_l1 = cost = float("nan")
        status = "none"
        if sol is not None:
            status = sol.status
            cost = float(sol.cost)
            sigma_l1 = float(np.sum(np.abs(sol.sigma)))
            g_l1 = float(np.sum(np.abs(sol.g)))
        age = float("inf") if y_time is None else t - y_time
        lag = t - min(self._joints_stamp, self._point_stamp, key=_nan_low)  # sensor -> tick
        values = {
            "mode": res.mode,
            "solver_status": status,
            "solve_time_ms": f"{res.solve_time * 1e3:.3f}",
            "cost": f"{cost:.6g}",
            "sigma_l1": f"{sigma_l1:.6g}",
            "g_l1": f"{g_l1:.6g}",
            "fallback_count": str(res.fallback_count),
            "input_age_s": f"{age:.3f}",
            "measurement_lag_s": f"{lag:.3f}",
            "stale_inputs": str(age > self.loop.cfg.stale_timeout).lower(),
            "command": " ".join(f"{v:.4f}" for v in res.u),
            "warnings": res.message if res.level > 0 else "",
        }
        info = getattr(sol, "info", None) or {}
        if "online_columns" in info:  # the online data update (online.*)
            values["online_columns"] = str(info["online_columns"])
        if info.get("online_error"):
            values["warnings"] = "; ".join(
                w for w in (values["warnings"], info["online_error"]) if w
            )
            self.get_logger().warning(info["online_error"])
        status_msg = DiagnosticStatus(
            level=bytes([res.level]),
            name=f"{self.get_name()}: DeePC loop",
            message=res.message,
            hardware_id="m545",
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        array = DiagnosticArray(status=[status_msg])
        array.header.stamp = stamp.to_msg()
        self._diag_pub.publish(array)

    def _log_change(self, res) -> None:
        """Log WARN/ERROR when the loop's mode or level changes (not every tick)."""
        key = (res.mode, res.level)
        if key == self._last_report:
            return
        self._last_report = key
        if res.level >= 2:
            self.get_logger().error(res.message)
        elif res.level == 1:
            self.get_logger().warning(res.message)
        else:
            self.get_logger().info(f"{res.mode}: {res.message}")

    def _stop(self) -> None:
        """Cancel the timer, publish a zero command, keep and log the run metrics."""
        if not self._active:
            return
        self._active = False
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None
        try:
            self._publish_command(self.loop.zero, self.get_clock().now())
            flush(self._cmd_pub)  # delivered before the node may exit
        except Exception as exc:  # context already gone: nothing more can be sent
            self.get_logger().error(f"could not publish the zero command: {exc}")
        self.run_metrics = self.loop.metrics()
        m = self.run_metrics
        self.get_logger().info(
            f"run: c_prec {m['c_prec']:.4f} m, e_max {m['e_max']:.4f} m, "
            f"t_solve_avg {m['t_solve_avg'] * 1e3:.2f} ms (p99 {m['t_solve_p99'] * 1e3:.2f}), "
            f"c_obj {m['c_obj']:.6g}, {m['ticks']} ticks, {m['fallbacks']} fallbacks"
        )


def _nan_low(value: float) -> float:
    """Sort key putting NaN first, so min() of stamps is NaN while one is missing."""
    return -math.inf if math.isnan(value) else value


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    """Run the controller until SIGINT/SIGTERM; exit 1 with one error line if it cannot start.

    rclpy's own signal handlers would shut the context down before we could send the zero
    command, so SIGINT/SIGTERM are turned into KeyboardInterrupt here instead.
    """
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    node = None
    code = 0
    try:
        node = DeePCController()
        if node.get_parameter("autostart").value and not node.is_active:
            if not node.last_error:  # a configure failure has been logged already
                print(f"{NODE_NAME}: could not activate", file=sys.stderr)
            code = 1
        else:
            while rclpy.ok():
                rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterException as exc:
        print(f"{NODE_NAME}: bad parameter: {exc}", file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())

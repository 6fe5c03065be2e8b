"""`deepc_controller`: the 20 Hz DeePC lifecycle node that drives the valve mapping.

A thin wrapper of `deepc_ros.core.controller.Controller`, which the ROS-free closed loop runs
too: this node declares the parameters of `deepc_ros.core.params` (ranges, read-only for the
structural ones) with the recommended profile's values as defaults (deepc_ros.profiles),
converts messages to arrays, and publishes what the controller decides. configure loads and
checks the Hankel artifact against the parameters and builds the solver once; activate starts
a timer on ROS time (sim time in simulation) that ticks the controller every period and
publishes the command, the reference point in use and a diagnostics status; deactivate,
shutdown and SIGINT/SIGTERM publish a zero command and log the run metrics (also kept in
`run_metrics`).

Runtime parameters (weights, limits, reference, safety settings) are checked by a
set-parameters callback (registered before the parameters are declared, so a params file is
checked too) and applied at the next tick; anything else is refused while configured, with
the reason. Every tick the solver gets min(time_limit, the time to the next tick minus the
measured per-tick overhead and a margin). A steady-clock watchdog commands zero (ERROR) when
ROS time stops (a dead /clock) and a steady-clock status reports the node's state at 1 Hz
while it is not ticking (unconfigured, inactive, waiting for ROS time).
"""

from __future__ import annotations

import math
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import JointState

from deepc_ros.core.control_loop import ERROR, OK, WARN
from deepc_ros.core.controller import (
    FIRST_MEASUREMENT_WARN,
    Controller,
    TickBudget,
    artifact_facts,
)
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.params import (
    PARAMETERS,
    SPECS,
    ControllerSettings,
    ParameterError,
    check_value,
)
from deepc_ros.nodes.common import (
    command_qos,
    command_type,
    flush,
    help_text,
    make_command,
    make_point,
    sensor_qos,
    spin_until_stopped,
    start_process,
)
from deepc_ros.profiles import default_values

NODE_NAME = "deepc_controller"
_TYPES = {
    "bool": Parameter.Type.BOOL,
    "int": Parameter.Type.INTEGER,
    "double": Parameter.Type.DOUBLE,
    "string": Parameter.Type.STRING,
    "double_array": Parameter.Type.DOUBLE_ARRAY,
    "string_array": Parameter.Type.STRING_ARRAY,
}
#: Seconds between /diagnostics statuses while the node is not ticking.
STATUS_PERIOD = 1.0
#: Seconds between log lines of a loop whose state keeps changing at the same level.
LOG_PERIOD = 1.0


def descriptor_of(spec, read_only: bool | None = None) -> ParameterDescriptor:
    """The ROS descriptor of a parameter: description, range, choices, read-only."""
    d = ParameterDescriptor(
        type=_TYPES[spec.kind].value,
        description=spec.description,
        read_only=spec.when == "fixed" if read_only is None else read_only,
    )
    notes = [f"takes effect: {spec.when}"]
    if spec.choices:
        notes.append("one of: " + ", ".join(repr(c) for c in spec.choices))
    if spec.kind == "int" and (spec.low is not None or spec.high is not None):
        lo = -(2**63) if spec.low is None else int(spec.low)
        hi = 2**63 - 1 if spec.high is None else int(spec.high)
        d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
    if spec.kind == "double" and (spec.low is not None or spec.high is not None):
        lo = -math.inf if spec.low is None else float(spec.low)
        hi = math.inf if spec.high is None else float(spec.high)
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    d.additional_constraints = "; ".join(notes)
    return d


class DeePCController(Node):
    """Managed node running DeePC at 1/dt Hz on the arm's joint velocity commands.

    `solver_factory(data, fields)`: an in-process caller (the baselines' comparison) may
    inject the solver the controller uses instead of DeePC. `realtime=False`: no wall-clock
    budget per tick (the solver runs to time_limit, or to its iteration cap with time_limit
    0), for in-process lockstep runs whose simulator waits for every command, so that their
    result does not depend on how busy the machine is; `ros2 run` always runs in real time.
    """

    def __init__(self, node_name: str = NODE_NAME, *, solver_factory=None, realtime=True,
                 **kwargs):  # fmt: skip
        super().__init__(node_name, **kwargs)
        self._realtime = bool(realtime)
        self.run_metrics: dict = {}
        self.last_error = ""
        self.controller: Controller | None = None
        self._declared = False
        self._pending = None  # (settings, Change) of a runtime change, applied at the next tick
        # Before declaring (ros2/demos set_parameters_callback.py): overrides are checked too.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        defaults = default_values()
        for spec in PARAMETERS:
            self._declare(spec, defaults.get(spec.name))
        self._declared = True
        self._solver_factory = solver_factory
        self._pubs: list = []
        self._subs: list = []
        self._timer = None
        self._watchdog = None
        self._active = False
        self._finalized = False
        self._last_report = None
        self._logged, self._logged_at, self._changes = ("", -1), -math.inf, 0
        self._last_tick: float | None = None  # steady time the last tick ended
        self._clock_stopped = False  # the watchdog is commanding zero every period
        self._activated_at = 0.0
        self._budget: TickBudget | None = None
        self._topics = {"joint_states": "joint_states", "shovel_position": "shovel_position"}
        self._diag_pub = self.create_publisher(
            DiagnosticArray, self.get_parameter("topics.diagnostics").value, 10
        )
        self._last_diag = -math.inf
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(STATUS_PERIOD / 4, self._on_status, clock=self._steady)
        if self.get_parameter("autostart").value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    def _declare(self, spec, default) -> None:
        """Declare with a readable value: arrays typed and set (empty if nothing is given),
        then made read-only when fixed (a read-only parameter cannot be set after declaring)."""
        kind = _TYPES[spec.kind]
        if not spec.kind.endswith("_array"):
            self.declare_parameter(spec.name, default, descriptor_of(spec))
            return
        param = self.declare_parameter(spec.name, kind, descriptor_of(spec, read_only=False))
        if param.type_ == Parameter.Type.NOT_SET:
            self.set_parameters([Parameter(spec.name, kind, list(default or []))])
        if spec.when == "fixed":
            self.set_descriptor(spec.name, descriptor_of(spec))

    # ------------------------------------------------------------------ params
    def _values(self) -> dict:
        return {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Check a change; while configured prepare a runtime one for the next tick or
        refuse it with the reason (the value stays as it was)."""
        try:
            for p in params:
                if p.name in SPECS and p.type_ != Parameter.Type.NOT_SET:
                    check_value(p.name, p.value)
            if self._declared and self.controller is not None:
                mine = [p for p in params if p.name in SPECS]
                if mine:
                    self._pending = self._prepare(mine)
        except (ParameterError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _prepare(self, params):
        """(settings, Change) of the current values with `params` changed."""
        values = self._values()
        values.update({p.name: p.value for p in params})
        settings = ControllerSettings.from_values(values)
        resolved = settings.resolve(artifact_facts(self.data))
        return settings, self.controller.prepare(resolved)

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        settings, change = self._pending
        self._pending = None
        self.controller.apply(change)
        self.settings = settings
        self.get_logger().info(f"applied: {', '.join(change.changed) or 'no change'}")

    # -------------------------------------------------------------- lifecycle
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Read parameters, load and check the artifact, build solver and loop once."""
        try:
            settings = ControllerSettings.from_values(self._values())
            if not settings["hankel_file"]:
                raise ParameterError(
                    "parameter 'hankel_file' is not set (path to a build_hankel .npz)"
                )
            data = HankelData.load(settings["hankel_file"])
            resolved = settings.resolve(artifact_facts(data))
            solver = None
            if self._solver_factory is not None:
                fields = {**resolved.deepc_fields(), "joints": list(resolved.joints),
                          "pairing": resolved.pairing}  # fmt: skip
                solver = self._solver_factory(data, fields)
            controller = Controller(resolved, data, solver)
            self.settings, self.data, self.controller = settings, data, controller
            self._pending = None
            self._budget = TickBudget(resolved.dt)
            self._create_entities()
        except Exception as exc:  # any failure: one line naming it, state stays unconfigured
            self._destroy_entities()
            self.controller = None
            expected = (ValueError, TypeError, OSError, NameValidationException)
            self.last_error = str(exc) if isinstance(exc, expected) else repr(exc)
            self.get_logger().error(f"configure failed: {self.last_error}")
            return TransitionCallbackReturn.FAILURE
        self.last_error = ""
        r = resolved
        online = r.online_window
        self.get_logger().info(
            f"configured: joints {list(r.joints)}, outputs {list(r.outputs)}, problem "
            f"{settings['problem']}, T_ini={r.t_ini}, N={r.n}, {data.columns} columns "
            f"(hr_y {data.hr_y:.2f}), budget min({settings['time_limit'] or 'none'}, period "
            f"- overhead) s, reference {settings['reference.type']}, BLAS "
            f"{_blas_threads(settings['blas_threads'])}"
            + (f", online update of the last {online} samples" if online else "")
        )
        if controller.coverage is not None:
            warning = controller.coverage.warning()
            if warning:
                self.get_logger().warning(f"the artifact may not serve the reference: {warning}")
        if getattr(controller.solver, "adaptive_rho", True) is False:
            self.get_logger().warning(
                f"OSQP refactorization took {controller.solver.refactor_time * 1e3:.1f} ms, "
                "more than the share of time_limit a rho update may take: adaptive rho is off"
            )
        return super().on_configure(state)

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start the control timer (ROS time) with empty history and a fresh reference,
        and the steady-clock watchdog of ROS time."""
        self._apply_pending()
        self.controller.start(self._now(), time.monotonic())
        self._last_report = None
        self._logged, self._logged_at, self._changes = ("", -1), -math.inf, 0
        self._last_tick = None
        self._activated_at = time.monotonic()
        self.run_metrics = {}
        dt = self.controller.resolved.dt
        self._timer = self.create_timer(dt, self._on_tick)
        self._watchdog = self.create_timer(
            self._watchdog_after(), self._on_watchdog, clock=self._steady
        )
        self._clock_stopped = False
        self._active = True
        self.get_logger().info(f"active: DeePC at {1.0 / dt:.0f} Hz")
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop the loop: zero command, run metrics logged."""
        self._stop()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Drop publishers, subscriptions and the solver."""
        self._destroy_entities()
        self.controller = None
        self._pending = None
        return super().on_cleanup(state)

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """Zero command (if running) and release everything."""
        self._stop()
        self._destroy_entities()
        self._finalized = True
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
        cmd_type = command_type(s["command_format"])
        self._pubs.append(pub(cmd_type, s["topics.commands"], command_qos()))
        self._cmd_pub = self._pubs[-1]
        self._pubs.append(pub(PointStamped, s["topics.reference_point"], 10))
        self._ref_pub = self._pubs[-1]
        sub = self.create_subscription
        qos = sensor_qos()
        self._subs.append(sub(JointState, s["topics.joint_states"], self._on_joints, qos))
        self._subs.append(sub(PointStamped, s["topics.shovel_position"], self._on_point, qos))
        self._topics = {
            "joint_states": self._subs[0].topic_name,
            "shovel_position": self._subs[1].topic_name,
        }
        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        # always subscribed: reference.type may change to 'topic' at runtime
        self._subs.append(sub(Path, s["topics.reference"], self._on_path, latched))

    def _destroy_entities(self) -> None:
        while self._pubs:
            self.destroy_lifecycle_publisher(self._pubs.pop())
        while self._subs:
            self.destroy_subscription(self._subs.pop())

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_joints(self, msg: JointState) -> None:
        if self.controller is None:
            return
        self.controller.joint_state(
            msg.name, msg.position, now=self._now(), steady=time.monotonic(),
            stamp=Time.from_msg(msg.header.stamp).nanoseconds * 1e-9,
            topic=self._topics["joint_states"],
        )  # fmt: skip

    def _on_point(self, msg: PointStamped) -> None:
        if self.controller is None:
            return
        self.controller.shovel_point(
            (msg.point.x, msg.point.z), now=self._now(), steady=time.monotonic(),
            stamp=Time.from_msg(msg.header.stamp).nanoseconds * 1e-9,
            topic=self._topics["shovel_position"],
        )  # fmt: skip

    def _on_path(self, msg: Path) -> None:
        if self.controller is None:
            return
        times = [Time.from_msg(ps.header.stamp).nanoseconds * 1e-9 for ps in msg.poses]
        points = [(ps.pose.position.x, ps.pose.position.z) for ps in msg.poses]
        problem = self.controller.reference_path(times, points)
        if problem:
            self.get_logger().warning(problem)

    # -------------------------------------------------------------------- tick
    def _available(self) -> float | None:
        """Seconds to the next tick on the system clock (a late tick has less); None on
        sim time, whose next tick comes with the next /clock."""
        if self.get_clock().ros_time_is_active:
            return None
        ns = self._timer.time_until_next_call() if self._timer is not None else None
        return None if ns is None else max(ns * 1e-9, 0.0)

    def _on_tick(self) -> None:
        """One control period: decide (Controller), publish. Never skips a command."""
        start = time.perf_counter()
        stamp = self.get_clock().now()
        self._apply_pending()
        deadline = self._budget.deadline(start, self._available()) if self._realtime else None
        tick = self._run_tick(stamp, start=start, deadline=deadline)
        self._last_tick = time.monotonic()
        if self._clock_stopped:  # ROS time runs again
            self._clock_stopped = False
            self._watchdog.timer_period_ns = int(self._watchdog_after() * 1e9)
        self._watchdog.reset()  # it fires only when ticks stop
        ended = self.controller.solve_ended
        if tick is not None and deadline is not None and ended is not None:
            self._budget.record(ended, time.perf_counter(), deadline)

    def _watchdog_after(self) -> float:
        """Wall seconds without a tick after which ROS time counts as stopped: a zero
        command then goes out within stale_timeout of the last tick."""
        dt = self.controller.resolved.dt
        stale = float(self.settings["stale_timeout"])
        return max(stale - min(dt, stale) / 4, 1e-3)

    def _on_watchdog(self) -> None:
        """Steady clock, reset by every tick: no tick for about stale_timeout of wall time
        while active means ROS time stopped (e.g. the simulator's /clock): a zero command
        and ERROR, then one every period of wall time until ticks resume."""
        if not self._active or self._last_tick is None:
            return
        gap = time.monotonic() - self._last_tick
        if not self._clock_stopped:
            if gap < self._watchdog_after() - 1e-3:
                return
            self._clock_stopped = True
            self._watchdog.timer_period_ns = int(self.controller.resolved.dt * 1e9)
            self._watchdog.reset()
        self._run_tick(
            self.get_clock().now(),
            fault=f"no control tick for {gap:.2f} s of wall time: ROS time stopped "
            f"(use_sim_time: is /clock published?)",
        )

    def _run_tick(self, stamp, start=None, **kwargs):
        """Tick the controller at ROS time `stamp` and publish; a bug commands zero."""
        start = time.perf_counter() if start is None else start
        try:
            tick = self.controller.tick(stamp.nanoseconds * 1e-9, time.monotonic(), **kwargs)
        except Exception as exc:  # a bug must not leave the last command standing
            self._publish_command(self.controller.zero, stamp)
            self.get_logger().error(f"control tick failed, zero command sent: {exc!r}")
            return None
        self._publish_command(tick.u, stamp)
        if tick.r0 is not None:
            offset = self.controller.loop_config.horizon_offset * self.controller.resolved.dt
            ahead = stamp + Duration(nanoseconds=int(round(offset * 1e9)))
            self._ref_pub.publish(make_point(tick.r0, ahead.to_msg(), self.settings["frame_id"]))
        values = dict(tick.values)
        values["tick_ms"] = f"{(time.perf_counter() - start) * 1e3:.3f}"  # up to here
        values["steady_s"] = f"{time.monotonic():.6f}"  # when the command went out (wall)
        if self._budget is not None:
            values["reserve_ms"] = f"{self._budget.reserve * 1e3:.3f}"
        values["warnings"] = tick.message if tick.level > 0 else ""
        if values.get("online_error"):
            self.get_logger().warning(values["online_error"])
        self._publish_status(tick.level, tick.message, values, stamp)
        self._log_change(tick)
        return tick

    def _publish_command(self, u, stamp) -> None:
        self._cmd_pub.publish(
            make_command(
                self.controller.resolved.joints, u, stamp.to_msg(),
                self.settings["command_format"],
            )
        )  # fmt: skip

    def _publish_status(self, level: int, message: str, values: dict, stamp=None) -> None:
        status = DiagnosticStatus(
            level=bytes([level]),
            name=f"{self.get_fully_qualified_name()}: DeePC loop",
            message=message,
            hardware_id=self.get_parameter("hardware_id").value,
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
        )
        array = DiagnosticArray(status=[status])
        array.header.stamp = (stamp or self.get_clock().now()).to_msg()
        try:
            self._diag_pub.publish(array)
        except Exception:  # context shut down under us: nothing more can be said
            return
        self._last_diag = time.monotonic()

    def _on_status(self) -> None:
        """Steady clock: the node's state in /diagnostics when no tick has reported for
        STATUS_PERIOD (unconfigured, inactive, active but ROS time not running)."""
        now = time.monotonic()
        if self._finalized or now - self._last_diag < STATUS_PERIOD:
            return
        if self.controller is None:
            state = "unconfigured"
            if self.last_error:
                level, msg = ERROR, f"unconfigured: configure failed: {self.last_error}"
            else:
                level, msg = OK, "unconfigured: waiting for configure"
        elif not self._active:
            state, level, msg = "inactive", OK, "inactive: configured, waiting for activate"
        else:
            state = "active"
            waited = now - self._activated_at
            level = WARN if waited > FIRST_MEASUREMENT_WARN else OK
            msg = (
                f"active, no control tick for {waited:.1f} s: ROS time is not running "
                "(use_sim_time: is /clock published?)"
            )
        self._publish_status(level, msg, {"state": state, "mode": state})

    def _log_change(self, tick) -> None:
        """Log when the loop's mode or level changes: at once when the level rises, else at
        most one line per LOG_PERIOD (a flapping loop gives a line a second saying how
        often it changed, and its latest state)."""
        key = (tick.mode, tick.level)
        if key != self._last_report:
            self._last_report = key
            self._changes += 1
        if key == self._logged:
            return
        now = time.monotonic()
        if tick.level <= self._logged[1] and now - self._logged_at < LOG_PERIOD:
            return
        more = self._changes - 1
        text = tick.message + (f" ({more} more changes since the last line)" if more else "")
        self._logged, self._logged_at, self._changes = key, now, 0
        if tick.level >= 2:
            self.get_logger().error(text)
        elif tick.level == 1:
            self.get_logger().warning(text)
        else:
            self.get_logger().info(f"{tick.mode}: {text}")

    def _stop(self) -> None:
        """Cancel the timers, publish a zero command, keep and log the run metrics."""
        if not self._active:
            return
        self._active = False
        for timer in (self._timer, self._watchdog):
            if timer is not None:
                self.destroy_timer(timer)
        self._timer = self._watchdog = None
        try:
            self._publish_command(self.controller.zero, self.get_clock().now())
            flush(self._cmd_pub)  # delivered before the node may exit
        except Exception as exc:  # context already gone: nothing more can be sent
            self.get_logger().error(f"could not publish the zero command: {exc}")
        self.run_metrics = self.controller.metrics()
        m = self.run_metrics
        self.get_logger().info(
            f"run: c_prec {m['c_prec']:.4f} m, e_max {m['e_max']:.4f} m, "
            f"t_solve_avg {m['t_solve_avg'] * 1e3:.2f} ms (p99 {m['t_solve_p99'] * 1e3:.2f}), "
            f"c_obj {m['c_obj']:.6g}, {m['ticks']} ticks, {m['fallbacks']} fallbacks"
        )


def _blas_threads(threads: int) -> str:
    """What the solver's BLAS limit gives in this process (threadpoolctl), for the log."""
    try:
        from threadpoolctl import threadpool_info

        from deepc_ros.core.deepc import blas_limit

        with blas_limit(int(threads)):
            pools = [p for p in threadpool_info() if p.get("user_api") == "blas"]
        return ", ".join(f"{p['internal_api']} {p['num_threads']} thread(s)" for p in pools)
    except Exception as exc:  # informational only
        return f"unknown ({exc})"


def usage() -> str:
    """--help: the parameters with their descriptions and built-in defaults."""
    defaults = default_values()
    rows = [
        (s.name, s.kind + ("" if s.when == "runtime" else f", {s.when}"),
         defaults.get(s.name), s.description)
        for s in PARAMETERS
    ]  # fmt: skip
    return help_text(
        NODE_NAME,
        "DeePC lifecycle node: joint velocity commands at 1/dt Hz from a Hankel artifact "
        "(build_hankel). Defaults = the recommended profile config/m545_2dof.yaml; other "
        "profiles: config/m545_*.yaml (--params-file). 'fixed' parameters are read-only, "
        "'configure' ones change only while unconfigured, the others at the next tick.",
        rows,
        "example: deepc_controller --ros-args --params-file config/m545_2dof.yaml "
        "-p hankel_file:=hankel.npz -p autostart:=true",
    )


def main(argv=None) -> int:
    """Run the controller until SIGINT/SIGTERM; exit 1 with one error line if it cannot start.

    rclpy's own signal handlers would shut the context down before we could send the zero
    command, so SIGINT/SIGTERM only raise a flag here (common.StopSignals) and the loop
    stops the node with the context still up.
    """
    stop = start_process(argv, usage)
    if stop is None:  # --help
        return 0
    node = None
    code = 0
    try:
        node = DeePCController()
        if node.get_parameter("autostart").value and not node.is_active:
            if not node.last_error:  # a configure failure has been logged already
                print(f"{NODE_NAME}: could not activate", file=sys.stderr)
            code = 1
        else:
            spin_until_stopped(node, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterException as exc:
        print(f"{NODE_NAME}: bad parameter: {' '.join(str(exc).split())}", file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())

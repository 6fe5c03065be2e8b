"""`deepc_controller`: the 20 Hz DeePC lifecycle node that drives the valve mapping.

A thin wrapper of `deepc_ros.core.controller.Controller`, which the ROS-free closed loop runs
too: this node declares the parameters of `deepc_ros.core.params` with the recommended
profile's values as defaults (deepc_ros.profiles), converts messages to arrays, and publishes
what the controller decides. configure loads and checks the Hankel artifact against the
parameters and builds the solver once; activate starts a timer on ROS time (sim time in
simulation) that ticks the controller every period and publishes the command, the reference
point in use and a diagnostics status; deactivate, shutdown and SIGINT/SIGTERM publish a zero
command and log the run metrics (also kept in `run_metrics`).
"""

from __future__ import annotations

import signal
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import Node, State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.time import Time
from sensor_msgs.msg import JointState

from deepc_ros.core.controller import Controller, artifact_facts
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.params import PARAMETERS, ControllerSettings, ParameterError
from deepc_ros.nodes.common import command_type, flush, make_command, make_point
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


class DeePCController(Node):
    """Managed node running DeePC at 1/dt Hz on the arm's joint velocity commands.

    `solver_factory(data, fields)`: an in-process caller (the baselines' comparison) may
    inject the solver the controller uses instead of DeePC.
    """

    def __init__(self, node_name: str = NODE_NAME, *, solver_factory=None, **kwargs):
        super().__init__(node_name, **kwargs)
        defaults = default_values()
        for spec in PARAMETERS:
            self._declare(spec, defaults.get(spec.name))
        self.run_metrics: dict = {}
        self.last_error = ""
        self.controller: Controller | None = None
        self._solver_factory = solver_factory
        self._pubs: list = []
        self._subs: list = []
        self._timer = None
        self._active = False
        self._last_report = None
        if self.get_parameter("autostart").value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    def _declare(self, spec, default) -> None:
        kind = _TYPES[spec.kind]
        descriptor = ParameterDescriptor(description=spec.description)
        if spec.kind.endswith("_array"):
            param = self.declare_parameter(spec.name, kind, descriptor)
            if param.type_ == Parameter.Type.NOT_SET:  # every parameter has a readable value
                self.set_parameters([Parameter(spec.name, kind, list(default or []))])
            return
        self.declare_parameter(spec.name, default, descriptor)

    # ------------------------------------------------------------------ params
    def _values(self) -> dict:
        return {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}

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
            f"(hr_y {data.hr_y:.2f}), budget {settings['time_limit'] or 'period'} s, "
            f"reference {settings['reference.type']}"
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
        """Start the control timer (ROS time) with empty history and a fresh reference."""
        self.controller.start(self._now(), time.monotonic())
        self._last_report = None
        self.run_metrics = {}
        self._timer = self.create_timer(self.controller.resolved.dt, self._on_tick)
        self._active = True
        self.get_logger().info(f"active: DeePC at {1.0 / self.controller.resolved.dt:.0f} Hz")
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop the loop: zero command, run metrics logged."""
        self._stop()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Drop publishers, subscriptions and the solver."""
        self._destroy_entities()
        self.controller = None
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

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_joints(self, msg: JointState) -> None:
        if self.controller is None:
            return
        self.controller.joint_state(
            msg.name, msg.position, now=self._now(), steady=time.monotonic(),
            stamp=Time.from_msg(msg.header.stamp).nanoseconds * 1e-9,
        )  # fmt: skip

    def _on_point(self, msg: PointStamped) -> None:
        if self.controller is None:
            return
        self.controller.shovel_point(
            (msg.point.x, msg.point.z), now=self._now(), steady=time.monotonic(),
            stamp=Time.from_msg(msg.header.stamp).nanoseconds * 1e-9,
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
    def _on_tick(self) -> None:
        """One control period: decide (Controller), publish. Never skips a command."""
        stamp = self.get_clock().now()
        try:
            tick = self.controller.tick(stamp.nanoseconds * 1e-9, time.monotonic())
        except Exception as exc:  # a bug must not leave the last command standing
            self._publish_command(self.controller.zero, stamp)
            self.get_logger().error(f"control tick failed, zero command sent: {exc!r}")
            return
        self._publish_command(tick.u, stamp)
        if tick.r0 is not None:
            offset = self.controller.loop_config.horizon_offset * self.controller.resolved.dt
            ahead = stamp + Duration(nanoseconds=int(round(offset * 1e9)))
            self._ref_pub.publish(make_point(tick.r0, ahead.to_msg(), self.settings["frame_id"]))
        self._publish_diagnostics(tick, stamp)
        self._log_change(tick)

    def _publish_command(self, u, stamp) -> None:
        self._cmd_pub.publish(
            make_command(
                self.controller.resolved.joints, u, stamp.to_msg(),
                self.settings["command_format"],
            )
        )  # fmt: skip

    def _publish_diagnostics(self, tick, stamp) -> None:
        values = dict(tick.values)
        values["warnings"] = tick.message if tick.level > 0 else ""
        if values.get("online_error"):
            self.get_logger().warning(values["online_error"])
        status = DiagnosticStatus(
            level=bytes([tick.level]),
            name=f"{self.get_fully_qualified_name()}: DeePC loop",
            message=tick.message,
            hardware_id=self.settings["hardware_id"],
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        array = DiagnosticArray(status=[status])
        array.header.stamp = stamp.to_msg()
        self._diag_pub.publish(array)

    def _log_change(self, tick) -> None:
        """Log WARN/ERROR when the loop's mode or level changes (not every tick)."""
        key = (tick.mode, tick.level)
        if key == self._last_report:
            return
        self._last_report = key
        if tick.level >= 2:
            self.get_logger().error(tick.message)
        elif tick.level == 1:
            self.get_logger().warning(tick.message)
        else:
            self.get_logger().info(f"{tick.mode}: {tick.message}")

    def _stop(self) -> None:
        """Cancel the timer, publish a zero command, keep and log the run metrics."""
        if not self._active:
            return
        self._active = False
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None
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

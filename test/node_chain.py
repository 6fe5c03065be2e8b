"""Test-only: the closed loop through the real nodes in one process on simulated time.

m545_sim (lockstep: one period per command) + deepc_controller (+ data_collector) in one
executor, as the integration tests run the whole chain through ROS. Everything else (demo,
tuner, suite, performance tests) uses the ROS-free loop of deepc_ros.experiment, which runs
the same per-tick code; tests compare the two.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from deepc_ros.experiment.scenario import Scenario
from deepc_ros.nodes.common import destroy_all
from deepc_ros.nodes.data_collector import DataCollector
from deepc_ros.nodes.deepc_controller import DeePCController
from deepc_ros.nodes.m545_sim import M545SimNode


def _params(values: dict) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in values.items() if v is not None]


def node_closed_loop(
    sc: Scenario, hankel_file, overrides: dict, bag_dir: Path | None = None,
    wall_timeout: float = 300.0,
) -> dict:  # fmt: skip
    """Track the scenario's reference with deepc_controller on m545_sim; returns per tick
    {'t', 'u', 'xz' (true), 'ref'} arrays and the controller's run metrics.

    `overrides`: controller parameters on top of its built-in defaults (the recommended
    profile); the scenario's reference is added, and no wall-clock deadline (lockstep).
    """
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctrl_params = {
        "hankel_file": str(hankel_file),
        "use_sim_time": True,
        "time_limit": 0.0,
        **sc.controller_overrides(),
        **overrides,
    }
    sim_params = {
        **{k: v for k, v in sc.sim_params(tracking=True).items() if k != "initial_pose"},
        "initial_pose": [float(v) for v in sc.start_pose()],
        "lockstep": True,
        "lockstep_timeout": 5.0,
        "seed": sc.seed,
    }
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    nodes = []
    try:
        sim = M545SimNode(context=ctx, parameter_overrides=_params(sim_params))
        nodes.append(sim)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(sim)
        if bag_dir is not None:
            collector = DataCollector(
                context=ctx,
                parameter_overrides=_params({"output": str(bag_dir), "use_sim_time": True}),
            )
            nodes.append(collector)
            executor.add_node(collector)
        monitor = rclpy.create_node("node_chain_monitor", context=ctx)
        nodes.append(monitor)
        executor.add_node(monitor)
        cmds: dict[int, np.ndarray] = {}
        refs: dict[int, np.ndarray] = {}
        dt = sim.sim.dt

        def key(stamp) -> int:
            return int(round((stamp.sec + stamp.nanosec * 1e-9) / dt))

        def on_cmd(msg):
            idx = {n: i for i, n in enumerate(msg.name)}
            cmds[key(msg.header.stamp)] = np.array([msg.velocity[idx[j]] for j in sc.joints])

        def on_ref(msg):
            refs[key(msg.header.stamp)] = np.array([msg.point.x, msg.point.z])

        monitor.create_subscription(JointState, "joint_velocity_commands", on_cmd, 100)
        monitor.create_subscription(PointStamped, "reference_point", on_ref, 100)
        ctrl = DeePCController(context=ctx, parameter_overrides=_params(ctrl_params))
        nodes.append(ctrl)
        if ctrl.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise RuntimeError(f"deepc_controller: {ctrl.last_error}")
        executor.add_node(ctrl)
        deadline = time.monotonic() + 10.0
        while sim.count_subscribers("/joint_states") < (2 if bag_dir else 1):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError("deepc_controller did not connect to m545_sim within 10 s")
        if ctrl.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise RuntimeError(f"deepc_controller: {ctrl.last_error}")
        for _ in range(5):
            executor.spin_once(timeout_sec=0.01)
        sim.advance(np.zeros(4))
        states: dict[int, np.ndarray] = {}
        deadline = time.monotonic() + wall_timeout
        while True:
            executor.spin_once(timeout_sec=0.05)
            meas = sim.last
            states.setdefault(int(round(meas.t / dt)), meas.true_shovel_xz.copy())
            if meas.t >= sc.duration + 1e-9:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"closed loop not finished after {wall_timeout:.0f} s")
        ctrl.trigger_deactivate()
        for _ in range(20):
            executor.spin_once(timeout_sec=0.0)
        metrics = dict(ctrl.run_metrics)
        if bag_dir is not None:
            collector.close()
    finally:
        destroy_all(nodes, ctx)
    ticks = sorted(k for k in cmds if k in states)
    return {
        "t": np.array([k * dt for k in ticks]),
        "u": np.array([cmds[k] for k in ticks]),
        "xz": np.array([states[k] for k in ticks]),
        "ref": np.array([refs.get(k, np.full(2, np.nan)) for k in ticks]),
        "metrics": metrics,
    }

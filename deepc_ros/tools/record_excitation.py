"""Record an excitation data set from the simulator: m545_sim + excitation + data_collector.

`record_excitation()` runs the three real nodes in one process on simulated time, the simulator
in lockstep (one period per command, as fast as the CPU allows, deterministic), and returns the
bag directory. The demo uses it for its data collection; the command line reproduces the sample
bags (see bags/README.md):

    python -m deepc_ros.tools.record_excitation --dof 2 --duration 60 --seed 1 --out bags/m545_2dof
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState

from deepc_ros.bagio import BagError
from deepc_ros.core.channels import ACTIVE_JOINTS
from deepc_ros.experiment.collect import cover_excitation
from deepc_ros.nodes.common import command_type, destroy_all
from deepc_ros.nodes.data_collector import DataCollector
from deepc_ros.nodes.excitation import ExcitationNode
from deepc_ros.nodes.m545_sim import M545SimNode


def _params(values: dict) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in values.items()]


def _type_name(cls) -> str:
    module = cls.__module__.split(".")
    return f"{module[0]}/{module[1]}/{cls.__name__}"


def _node_parameters(config: dict) -> dict:
    """ExcitationConfig fields (cover_excitation) as excitation node parameters."""
    out = dict(config)
    if "waypoints" in out:
        out["waypoints"] = [float(v) for row in out["waypoints"] for v in row]
    for key in ("box_lower", "box_upper", "offset_segment"):
        if key in out:
            out[key] = [float(v) for v in out[key]]
    return out


def record_excitation(
    out_dir: str | Path,
    dof: int = 2,
    duration: float = 60.0,
    seed: int = 0,
    *,
    noise_eta: float = 0.0,
    sim_params: dict | None = None,
    excitation_params: dict | None = None,
    collector_params: dict | None = None,
    command_format: str = "joint_state",
    cover: tuple | None = None,
    wall_timeout: float | None = None,
    progress=None,
) -> Path:
    """Excite the simulated M545 for `duration` s and record it to the bag `out_dir`.

    `dof` 2 excites boom and dipper, 4 all joints. `cover` ((x, z), radius) steers the data
    around that shovel circle (`cover_excitation`); otherwise the box is centred on the
    nominal pose. The dicts override node parameters by name (m545_sim, excitation,
    data_collector). `progress(t)` is called with the simulated time.
    Returns the bag directory (BagError if the output exists or cannot be written).
    RuntimeError if the run does not finish within `wall_timeout` wall seconds.
    """
    if dof not in ACTIVE_JOINTS:
        raise ValueError(f"dof must be 2 or 4, got {dof}")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    wall_timeout = wall_timeout if wall_timeout is not None else 120.0 + 10.0 * duration
    # before anything is recorded: a ring out of reach is a ValueError callers retry on with
    # a smaller ring (experiment.collect), which must not find a half-written bag at out_dir
    covering = (
        _node_parameters(cover_excitation(cover[0], cover[1], dof)) if cover is not None else {}
    )
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    nodes = []
    try:
        sim = M545SimNode(
            context=ctx,
            parameter_overrides=_params(
                {
                    "dof": dof,
                    "lockstep": True,
                    "lockstep_timeout": 0.5,
                    "seed": seed,
                    "noise_eta": float(noise_eta),
                    "command_format": command_format,
                    **(sim_params or {}),
                }
            ),
        )
        nodes.append(sim)
        collector = DataCollector(
            context=ctx,
            parameter_overrides=_params(
                {"output": str(out_dir), "use_sim_time": True, **(collector_params or {})}
            ),
        )
        nodes.append(collector)
        # Subscribe before anything moves, so discovery loses no message.
        known = {  # the m545_sim interface (docs/design.md section 8)
            "joint_states": JointState,
            "shovel_position": PointStamped,
            "imu": Imu,
            "joint_velocity_commands": command_type(command_format),
        }
        for topic, cls in known.items():
            collector.subscribe(collector.resolve_topic_name(topic), _type_name(cls))
        executor = SingleThreadedExecutor(context=ctx)
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + 10.0
        while sim.count_subscribers("/joint_states") < 1 or sim.count_subscribers("/clock") < 1:
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError("data_collector did not connect to m545_sim within 10 s")
        excitation = ExcitationNode(
            context=ctx,
            parameter_overrides=_params(
                {
                    **covering,
                    "joints": list(ACTIVE_JOINTS[dof]),
                    "duration": float(duration),
                    "seed": seed,
                    "publish_on": "joint_states",
                    "command_format": command_format,
                    "use_sim_time": True,
                    **(excitation_params or {}),
                }
            ),
        )
        nodes.append(excitation)
        executor.add_node(excitation)
        deadline = time.monotonic() + wall_timeout
        last_report = -1.0
        while not excitation.done:
            executor.spin_once(timeout_sec=0.05)
            if progress is not None and sim.last.t - last_report >= 1.0:
                last_report = sim.last.t
                progress(sim.last.t)
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"excitation not finished after {wall_timeout:.0f} s wall time "
                    f"(simulated {sim.last.t:.1f} s)"
                )
        # The final zero command advances the simulator once more; let that state and the
        # command itself reach the bag.
        t_done = sim.last.t
        deadline = time.monotonic() + 2.0
        while sim.last.t <= t_done and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(20):
            executor.spin_once(timeout_sec=0.0)
        collector.close()
        return collector.path
    finally:
        destroy_all(nodes, ctx)


def main(argv=None) -> int:
    """Command line: record one excitation bag from the simulator."""
    parser = argparse.ArgumentParser(
        prog="python -m deepc_ros.tools.record_excitation", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--out", required=True, help="bag directory to create")
    parser.add_argument("--dof", type=int, choices=(2, 4), default=2)
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.0, help="measurement noise eta (5.9)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    parser.add_argument(
        "--cover",
        nargs=3,
        type=float,
        metavar=("X", "Z", "R"),
        help="steer the data around this shovel circle (centre X Z, radius R in m)",
    )
    args = parser.parse_args(argv)
    t0 = time.monotonic()
    try:
        bag = record_excitation(
            args.out,
            dof=args.dof,
            duration=args.duration,
            seed=args.seed,
            noise_eta=args.noise,
            collector_params={"storage": args.storage},
            cover=((args.cover[0], args.cover[1]), args.cover[2]) if args.cover else None,
        )
    except (BagError, ValueError, RuntimeError) as err:
        print(f"record_excitation: {err}", file=sys.stderr)
        return 1
    print(f"{bag}: {args.duration:.0f} s simulated in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

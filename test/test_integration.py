"""The whole chain through the real nodes in one process on simulated time (launch-free).

Everything else runs on the ROS-free loop (test_closed_loop.py); these tests check that the
node chain is the same thing: the ROS-free loop gives the node's commands, and a collection
through the excitation and data_collector nodes, build_hankel on its bag and the controller
node on the simulator node meet the 2-DOF targets.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from node_chain import node_closed_loop  # noqa: I001  (test helper next to this file)

from deepc_ros.bagio import read_series
from deepc_ros.core.hankel import HankelData
from deepc_ros.experiment import closed_loop
from deepc_ros.experiment.chain import build, read_bags
from deepc_ros.experiment.scenario import Scenario
from deepc_ros.profiles import controller_values
from deepc_ros.tools.record_excitation import record_excitation

ROOT = Path(__file__).resolve().parents[1]
BAG_2DOF = ROOT / "bags" / "m545_2dof"
C_PREC_2DOF, E_MAX_2DOF = 0.05, 0.15
#: Commands of the node chain and of the ROS-free loop agree to this [rad/s]: the messages
#: carry float64 exactly; what differs is rounding in the solver (measured ~6e-7).
SAME_COMMANDS = 1e-5

pytestmark = pytest.mark.ros


@pytest.mark.slow
def test_the_ros_free_loop_gives_the_node_chains_commands(tmp_path):
    """The same artifact, scenario and profile: the node chain (m545_sim in lockstep,
    deepc_controller with its built-in defaults) and the ROS-free loop command the same
    velocities at the same ticks, and see the same shovel path."""
    sc = Scenario(duration=8.0)
    values = controller_values(None, **sc.controller_overrides())
    path = tmp_path / "h.npz"
    build(sc, *read_bags([BAG_2DOF]), values, path)
    free = closed_loop.run(sc, HankelData.load(path), values)
    node = node_closed_loop(sc, path, {})
    k = len(node["t"]) - 1  # the node's last message is the zero of its deactivation
    np.testing.assert_allclose(node["t"][:k], free.t[:k], atol=1e-9)
    assert np.any(free.u[:k] != 0.0)
    np.testing.assert_allclose(node["u"][:k], free.u[:k], atol=SAME_COMMANDS)
    np.testing.assert_allclose(node["xz"][:k], free.xz[:k], atol=1e-4)
    np.testing.assert_array_equal(node["u"][k], np.zeros(2))


@pytest.mark.slow
def test_whole_chain_through_the_nodes_meets_the_2dof_targets(tmp_path):
    """m545_sim + excitation + data_collector -> bag -> build_hankel (the executable, its
    defaults and a reference) -> m545_sim + deepc_controller (+ data_collector) -> targets."""
    bag = record_excitation(tmp_path / "collect", dof=2, duration=60.0, seed=3,
                            cover=((5.5, 0.5), 0.5))  # fmt: skip
    art = tmp_path / "h.npz"
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    exe = Path(sys.executable).parent / "build_hankel"
    done = subprocess.run(
        [str(exe), str(bag), "--out", str(art), "--auto-windows", "1", "--ref-center", "5.5",
         "0.5", "--ref-radius", "0.5", "--ref-period", "20", "--no-progress"],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    sc = Scenario(duration=20.0)
    run = node_closed_loop(sc, art, {}, bag_dir=tmp_path / "closed_loop")
    ok = np.all(np.isfinite(run["ref"]), axis=1)
    ok[: HankelData.load(art).t_ini] = False
    e = np.linalg.norm(run["xz"][ok] - run["ref"][ok], axis=1)
    assert e.mean() <= C_PREC_2DOF and e.max() <= E_MAX_2DOF, (e.mean(), e.max())
    assert np.all(np.isfinite(run["u"])) and np.all(np.abs(run["u"]) <= 0.4 + 1e-9)
    recorded = read_series([tmp_path / "closed_loop"])
    assert len(recorded["commands"]) >= len(run["t"]) - 1

"""deepc_tune: the thesis procedure and the Optuna search (two workers on one SQLite file),
both on the ROS-free closed loop; the best.yaml they write configures the real node."""

import contextlib
import json
import math
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context
from rclpy.lifecycle import TransitionCallbackReturn

from deepc_ros.experiment.chain import build, read_bags
from deepc_ros.experiment.scenario import Scenario
from deepc_ros.experiment.tuning import BUDGET_CONSTRAINT, delay_horizon
from deepc_ros.nodes.deepc_controller import DeePCController
from deepc_ros.profiles import controller_values, read_profile
from deepc_ros.tools import tune

ROOT = Path(__file__).resolve().parents[1]
BAG_2DOF = ROOT / "bags" / "m545_2dof"


def test_delay_horizon_covers_the_valve_delay():
    k = delay_horizon()
    assert 10 <= k <= 30 and k % 5 == 0
    assert k * 0.05 >= 0.7  # longer than dead time + lag time constant


@contextlib.contextmanager
def _configured_from(params_file):
    """A deepc_controller started with --params-file `params_file`, configured (asserted)."""
    ctx = Context()
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", str(params_file)])
    try:
        node = DeePCController(context=ctx)
        try:
            assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS, node.last_error
            yield node
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.ros
def test_best_yaml_is_a_params_file_the_controller_runs(tmp_path):
    """best.yaml: the tuned values (T_ini 15, an infinite lambda_y) and the artifact, read by
    rcl's parser exactly as written, and the node configures from it."""
    sc = Scenario()
    values = controller_values(None, t_ini=15, n=15)
    data = build(sc, *read_bags([BAG_2DOF]), values, tmp_path / "h.npz")
    assert data.t_ini == 15
    params = {"t_ini": 15, "n": 15, "lambda_g": 5.0, "lambda_y": math.inf, "R": [2.0]}
    rec = {"params": params, "metrics": {"c_prec": 0.02}, "artifact": str(tmp_path / "h.npz")}
    path = tune.write_best(tmp_path, rec)
    back = read_profile(path)
    assert {k: back[k] for k in params} == params
    with _configured_from(path) as node:
        assert node.get_parameter("lambda_y").value == math.inf
        assert node.get_parameter("hankel_file").value == str((tmp_path / "h.npz").resolve())
        assert node.controller.resolved.t_ini == 15


def test_bad_bag_gives_one_line(tmp_path, capsys):
    code = tune.main(["procedure", "--bag", str(tmp_path / "nope"), "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "does not exist" in err[0]


@pytest.mark.slow
def test_procedure_on_the_sample_bag_writes_best_and_sweeps(tmp_path):
    out = tmp_path / "t"
    code = tune.main([
        "procedure", "--bag", str(BAG_2DOF), "--duration", "6", "--out", str(out), "--quiet",
        "--lambda-y", "1e2,1e8", "--lambda-g", "0.001,3", "--hr-y", "2.5", "--r-values", "1",
    ])  # fmt: skip
    assert code == 0
    doc = json.loads((out / "tune.json").read_text())
    stages = [e["stage"] for e in doc["evaluations"]]
    assert stages.count("lambda_y") == 2 and stages.count("lambda_g") == 2
    # both horizon candidates (the delay rule's T_ini = N and the builder's defaults)
    hor = {(e["params"]["t_ini"], e["params"]["n"]) for e in doc["evaluations"]
           if e["stage"] == "horizon"}  # fmt: skip
    assert (delay_horizon(), delay_horizon()) in hor and len(hor) == 2
    lg = {e["params"]["lambda_g"]: e["metrics"]["c_prec"] for e in doc["evaluations"]
          if e["stage"] == "lambda_g"}  # fmt: skip
    # under-regularization (lambda_g 0.001) tracks worse than the profile's 3 (Fig. 5.6)
    assert lg[3.0] < lg[0.001], lg
    best = read_profile(out / "best.yaml")
    assert best["lambda_g"] == 3.0 and Path(best["hankel_file"]).exists()
    for png in ("sweep_lambda_g", "sweep_lambda_y", "sweep_hr_y"):
        assert (out / f"{png}.png").stat().st_size > 5_000


@pytest.mark.slow
def test_optuna_two_workers_share_one_sqlite_study(tmp_path):
    import optuna  # pinned dependency: optuna==5.1.0

    out = tmp_path / "o"
    code = tune.main([
        "optuna", "--bag", str(BAG_2DOF), "--duration", "5", "--out", str(out), "--quiet",
        "--workers", "2", "--trials", "1", "--t-ini", "10,15",
    ])  # fmt: skip
    assert code == 0
    study = optuna.load_study(study_name="deepc_tune", storage=f"sqlite:///{out / 'optuna.db'}")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 2
    assert len({t.user_attrs["pid"] for t in done}) == 2  # two worker processes
    assert all(BUDGET_CONSTRAINT in t.constraints for t in done)
    best = read_profile(out / "best.yaml")
    assert best["t_ini"] in (10, 15) and best["n"] == best["t_ini"]
    assert Path(best["hankel_file"]).exists()

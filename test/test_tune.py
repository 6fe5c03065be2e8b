"""deepc_tune: the thesis procedure and the Optuna search (two workers on one SQLite file)."""

import contextlib
import json
import math
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.lifecycle import TransitionCallbackReturn

from deepc_ros.nodes.deepc_controller import DeePCController
from deepc_ros.tools import tune
from deepc_ros.tools.pipeline import Scenario, build

ROOT = Path(__file__).resolve().parents[1]
BAG_2DOF = ROOT / "bags" / "m545_2dof"

pytestmark = pytest.mark.ros


def test_delay_horizon_covers_the_valve_delay():
    k = tune.delay_horizon()
    assert 10 <= k <= 30 and k % 5 == 0
    assert k * 0.05 >= 0.7  # longer than dead time + lag time constant


def test_best_yaml_nests_the_hold_parameters_and_reads_them_back(tmp_path):
    """4-DOF: best.yaml carries hold.* as a nested block (how rcl reads dotted names)."""
    params = Scenario(dof=4).controller_params()
    path = tune.write_best(tmp_path, params, None, {"c_prec": 0.03, "t_solve_avg": 0.02})
    doc = yaml.safe_load(path.read_text())["deepc_controller"]["ros__parameters"]
    assert doc["hold"] == {"joints": ["telescope", "shovel"], "gain": 0.3, "max_rate": 0.1}
    back = tune.load_params_file(path)
    assert back["hold.joints"] == ["telescope", "shovel"] and back["R"] == [1.0, 1.0, 100.0, 100.0]
    two = tune.load_params_file(
        tune.write_best(tmp_path, Scenario().controller_params(), None, {})
    )
    assert not any(k.startswith("hold.") for k in two)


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


def test_best_yaml_is_loaded_by_the_controller_params_file(tmp_path):
    art = tmp_path / "h.npz"
    build(Scenario(controller={"t_ini": 15, "n": 15}), [BAG_2DOF], art)
    params = {**Scenario().controller_params(), "t_ini": 15, "n": 15, "lambda_y": math.inf}
    path = tune.write_best(tmp_path, params, str(art), {"c_prec": 0.02, "t_solve_avg": 0.01})
    assert tune.load_params_file(path)["t_ini"] == 15
    with _configured_from(path) as node:
        assert node.get_parameter("t_ini").value == 15
        assert node.get_parameter("lambda_y").value == math.inf
        assert node.get_parameter("hankel_file").value == str(art.resolve())
        # the QP method and tolerance the tuning measured with, not the node's defaults
        cfg = node.solver.config
        want = ("osqp", params["eps_abs"], params["refine_eps"])
        assert (cfg.solver, cfg.eps_abs, cfg.refine_eps) == want, cfg


def test_quadratic_problem_tunes_into_a_best_yaml_the_controller_runs(tmp_path):
    """--problem quadratic: the scenario carries it, and its best.yaml (squared norms, dense
    solver, the online window as an integer) configures a controller with the update on."""
    from deepc_ros.core.online import OnlineDeePC

    args = tune.make_parser().parse_args(["procedure", "--problem", "quadratic", "--dof", "2"])
    sc = tune.scenario_from_args(args)
    assert sc.problem == "quadratic"
    art = tmp_path / "h.npz"
    build(sc, [BAG_2DOF], art)
    params = sc.controller_params()
    path = tune.write_best(tmp_path, params, str(art), {"c_prec": 0.01, "t_solve_avg": 0.001})
    with _configured_from(path) as node:
        assert isinstance(node.solver, OnlineDeePC)
        assert node.solver.window == params["online.window"] > 0
        cfg = node.solver.config
        assert (cfg.solver, cfg.sigma_norm, cfg.g_norm, cfg.rate_norm) == (
            "dense", "l2", "l2", "l2"
        )  # fmt: skip


def test_bad_bag_gives_one_line(tmp_path, capsys):
    code = tune.main(["procedure", "--bag", str(tmp_path / "nope"), "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "does not exist" in err[0]


@pytest.mark.slow
def test_procedure_on_the_sample_bag_writes_best_and_sweeps(tmp_path):
    out = tmp_path / "t"
    code = tune.main([
        "procedure", "--bag", str(BAG_2DOF), "--duration", "6", "--out", str(out), "--quiet",
        "--lambda-y", "1e2,1e5", "--lambda-g", "1,100", "--hr-y", "2.5", "--r-values", "1",
    ])  # fmt: skip
    assert code == 0
    doc = json.loads((out / "tune.json").read_text())
    stages = [e["stage"] for e in doc["evaluations"]]
    assert stages.count("lambda_y") == 2 and stages.count("lambda_g") == 2
    # both horizon candidates (the delay rule's T_ini = N and the defaults) were tried
    hor = {(e["params"]["t_ini"], e["params"]["n"]) for e in doc["evaluations"]
           if e["stage"] == "horizon"}  # fmt: skip
    assert hor == {(tune.delay_horizon(), tune.delay_horizon()), (10, 20)}
    lg = {e["params"]["lambda_g"]: e["metrics"]["c_prec"] for e in doc["evaluations"]
          if e["stage"] == "lambda_g"}  # fmt: skip
    # over-regularisation (lambda_g = 100) tracks worse than lambda_g = 1 (thesis Fig. 5.6)
    assert lg[1.0] < lg[100.0]
    best = tune.load_params_file(out / "best.yaml")
    assert best["lambda_g"] == 1.0
    for png in ("sweep_lambda_g", "sweep_lambda_y", "sweep_hr_y"):
        assert (out / f"{png}.png").stat().st_size > 5_000


@pytest.mark.slow
def test_optuna_two_workers_share_one_sqlite_study(tmp_path):
    import optuna  # pinned dependency: optuna==5.1.0

    out = tmp_path / "o"
    code = tune.main([
        "optuna", "--bag", str(BAG_2DOF), "--duration", "5", "--out", str(out), "--quiet",
        "--workers", "2", "--trials", "1", "--t-ini", "15,20",
    ])  # fmt: skip
    assert code == 0
    study = optuna.load_study(study_name="deepc_tune", storage=f"sqlite:///{out / 'optuna.db'}")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 2
    assert len({t.user_attrs["pid"] for t in done}) == 2  # two worker processes
    # the solve-time budget is an Optuna trial constraint (no deprecated constraints_func)
    assert all(tune.BUDGET_CONSTRAINT in t.constraints for t in done)
    best = tune.load_params_file(out / "best.yaml")
    assert best["t_ini"] in (15, 20) and best["n"] == best["t_ini"]
    assert Path(best["hankel_file"]).exists()

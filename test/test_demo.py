"""deepc_demo: the command line over the ROS-free chain (collect -> build -> closed loop)."""

import json

import numpy as np
import pytest

from deepc_ros.bagio import bag_infos
from deepc_ros.profiles import config_dir, read_profile
from deepc_ros.tools import demo

C_PREC_2DOF, E_MAX_2DOF = 0.05, 0.15


def test_demo_rejects_a_circle_outside_the_workspace(tmp_path, capsys):
    code = demo.main(["--center", "9.5", "0.5", "--radius", "0.5", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "leaves the workspace" in err[0]
    assert not (tmp_path / "o").exists()


CONFIG = config_dir()


@pytest.mark.parametrize(
    "args, word",
    [(["--radius", "-1"], "--radius"), (["--period", "2"], "--period"),
     (["--noise", "nan"], "--noise"), (["--profile", "nope"], "profile 'nope' not found"),
     (["--param", "lambda_g"], "not NAME=VALUE"),
     (["--param", "lambda_g=-1.0"], "'lambda_g' must be >= 0"),
     (["--param", "no_such=1.0"], "unknown parameter 'no_such'"),
     (["--param", "lambda_g=abc"], "'lambda_g' must be a number, got 'abc'"),
     (["--param", "t_ini=2.5"], "'t_ini' must be an integer"),
     (["--param", "Q=[1.0, 'a']"], "cannot parse Q=[1.0, 'a']"),  # rcl's own log line held
     (["--profile", str(CONFIG / "sim.yaml")], "sets no deepc_controller parameters")],
)  # fmt: skip
def test_demo_rejects_bad_settings_with_one_line(tmp_path, capfd, args, word):
    code = demo.main([*args, "--duration", "1", "--collect-duration", "5",
                      "--out", str(tmp_path / "o")])  # fmt: skip
    err = capfd.readouterr().err.strip().splitlines()  # fd 2 too: what rcl writes itself
    assert code == 1 and len(err) == 1 and word in err[0], err


def test_demo_rejects_an_unknown_problem_with_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        demo.main(["--problem", "cvxpy", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "--problem" in err[0]


def test_demo_refuses_to_overwrite_a_foreign_directory(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("mine")
    assert demo.main(["--out", str(tmp_path)]) == 1
    assert "not a deepc_demo output" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").exists()


def test_the_problem_flag_picks_the_named_profiles():
    args = demo.make_parser().parse_args([])
    sc, values, profile = demo.scenario_and_values(args)
    assert profile == "m545_2dof" and values["problem"] == "quadratic"
    args = demo.make_parser().parse_args(["--problem", "thesis"])
    assert demo.scenario_and_values(args)[2] == "m545_2dof_thesis"
    args = demo.make_parser().parse_args(["--dof", "4", "--param", "lambda_g=2.0"])
    sc, values, profile = demo.scenario_and_values(args)
    assert profile == "m545_4dof" and values["lambda_g"] == 2.0
    assert values["hold.joints"] == ["telescope", "shovel"]


@pytest.mark.slow
def test_demo_full_chain_from_fresh_collection(tmp_path, capsys):
    """deepc_demo end to end: collect -> bag -> hankel.npz -> closed loop -> metrics + plots."""
    out = tmp_path / "demo"
    code = demo.main(["--duration", "20", "--collect-duration", "60", "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("c_prec", "e_max", "c_obj", "t_solve_avg", "t_solve_p99", "ticks", "fallbacks"):
        assert key in m
    assert m["c_prec"] <= C_PREC_2DOF and m["e_max"] <= E_MAX_2DOF, m
    assert m["ticks"] == round(20 / 0.05)
    assert "| DeePC |" in printed
    for png in ("trajectory_xz", "tracking_error", "joint_velocity_commands",
                "solve_time_histogram", "chassis_acceleration_spectrum"):  # fmt: skip
        assert (out / f"{png}.png").stat().st_size > 10_000
    (info,) = bag_infos([out / "closed_loop"])
    for topic in ("/joint_states", "/shovel_position", "/joint_velocity_commands",
                  "/reference_point"):  # fmt: skip
        assert info.topics[topic][1] == m["ticks"], (topic, info.topics[topic])
    (collected,) = bag_infos([out / "collect"])
    assert collected.duration >= 59.0
    assert np.isfinite(m["band_energy_1_2hz"])


@pytest.mark.parametrize(
    ("argv", "profile"),
    [
        ([], "m545_2dof"),
        (["--noise", "0.02"], "m545_2dof_noisy"),  # the product profile diverges there
        (["--noise", "0.02", "--profile", "m545_2dof"], "m545_2dof"),  # a named one is kept
        (["--problem", "thesis"], "m545_2dof_thesis"),
        (["--dof", "4", "--noise", "0.02"], "m545_4dof"),
    ],
)
def test_demo_picks_the_profile_for_its_scenario(argv, profile):
    _, values, chosen = demo.scenario_and_values(demo.make_parser().parse_args(argv))
    assert chosen == profile
    assert values["lambda_y"] == read_profile(profile).get("lambda_y", values["lambda_y"])

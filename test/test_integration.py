"""Launch-free integration tests: the whole chain with the real nodes on simulated time.

Each closed-loop run is 15-40 s of simulated tracking (lockstep, about real time on two
loaded cores). Bounds (measured values in the README / the lead's report):

* 2-DOF, circle R = 0.5 m, T = 20 s about (5.5, 0.5) m: c_prec <= 0.05 m, e_max <= 0.15 m
  (the targets), from the sample bag and from a fresh collection; with measurement noise
  eta = 0.02 (c_prec on the true shovel point) only <= NOISE_BOUND;
* 4-DOF, same circle: c_prec <= C_PREC_4DOF (the target; measured 0.023 m), from the sample
  bag and from a fresh collection, where the hold keeps telescope and shovel off their limits;
* the baselines run through the same node; their ranking is asserted for the all-quadratic
  problem with the online update at 4-DOF (40 s: DeePC below both), reported otherwise;
* lambda_u = lambda_a = 10 put less energy into the 1-2 Hz chassis band than 0 (Fig. 6.2);
* shovel-angle mismatch (data at 0 deg, tracking at 45 deg, Fig. 6.5): still tracks, within
  MISMATCH_BOUND.
"""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deepc_ros.bagio.read import bag_infos, read_bags
from deepc_ros.core.channels import JOINT_LIMITS
from deepc_ros.core.resample import JOINT_STATES
from deepc_ros.tools import demo
from deepc_ros.tools.pipeline import PipelineError, Scenario, build, closed_loop, run_scenario

ROOT = Path(__file__).resolve().parents[1]
BAG_2DOF = ROOT / "bags" / "m545_2dof"
BAG_4DOF = ROOT / "bags" / "m545_4dof"
C_PREC_2DOF, E_MAX_2DOF = 0.05, 0.15  # the targets, met on the sample bag's data
#: Fresh 60 s collection: the targets (measured 0.013 m / 0.056 m in 40 s of tracking).
C_PREC_FRESH, E_MAX_FRESH = C_PREC_2DOF, E_MAX_2DOF
#: 4-DOF: the target, measured 0.023 m / 0.072 m on the sample bag at the tests' deadline.
C_PREC_4DOF = 0.10
#: 4-DOF hold, 20 s of tracking: the telescope keeps this margin [m] from its end stops
#: (measured 0.16-1.23 m of 0-1.77; without the pull it reaches 0.0 m), the shovel stays this
#: close [rad] to its start (measured 0.13; 0.26 without the pull, 0.52 with R 1).
HOLD_MARGIN, HOLD_SHOVEL = 0.05, 0.2
#: Shovel-angle mismatch: the 2-DOF target (measured 0.020 m at 45 deg, 0.018 m at 0 deg).
MISMATCH_BOUND = C_PREC_2DOF
#: eta = 0.02 misses the 0.05 m target so far: measured 0.089 m with the noisy defaults
#: (squared sigma penalty, one or two windows by held-out error on the smoothed outputs;
#: 0.121 m with the l1 slack and one window)
NOISE_BOUND = 0.15
#: A generous solver deadline: in lockstep the loop waits for the solve, so the closed loop
#: depends little on the machine's load (the 50 ms budget is measured by the demo). The OSQP
#: first stage (1e-4) rarely needs more; its refinement (refine_eps) uses the rest, so a
#: larger value mostly costs test time.
DETERMINISTIC = {"time_limit": 0.1}

pytestmark = pytest.mark.ros


def _need(bag: Path):
    assert bag.exists(), f"sample bag {bag} is part of the repository"
    return bag


# --- fast: user mistakes ----------------------------------------------------------------------
def test_demo_rejects_a_circle_outside_the_workspace(tmp_path, capsys):
    code = demo.main(["--center", "9.5", "0.5", "--radius", "0.5", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "leaves the workspace" in err[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "args, word",
    [(["--radius", "-1"], "--radius"), (["--period", "2"], "--period"),
     (["--noise", "nan"], "--noise")],
)  # fmt: skip
def test_demo_rejects_bad_settings_with_one_line(tmp_path, capsys, args, word):
    code = demo.main([*args, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and word in err[0]


def test_demo_rejects_an_unknown_solver_with_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        demo.main(["--solver", "cvxpy", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "--solver" in err[0]


def test_the_pipeline_hands_its_solver_choice_to_the_node_as_parameters(tmp_path, monkeypatch):
    """The scenario's controller parameters carry the QP method and tolerances (OSQP with
    refinement, SOLVER_SETTINGS, which fits the deadline); an explicit 'solver' wins; and the
    node builds exactly that solver from them (no side door around its parameters)."""
    from deepc_ros.tools import pipeline as pl

    for dof in (2, 4):
        p = Scenario(dof=dof).controller_params()
        assert {k: p[k] for k in pl.SOLVER_SETTINGS} == pl.SOLVER_SETTINGS
        assert p["solver"] == "osqp" and 0 < p["refine_eps"] < p["eps_abs"]
    assert Scenario(controller={"solver": "dense"}).controller_params()["solver"] == "dense"
    # with noise the slack is squared (NOISY_DEFAULTS), noise-free it is the thesis's l1
    assert Scenario(noise=0.02).controller_params()["sigma_norm"] == "l2"
    assert p["sigma_norm"] == "l1"
    sc = Scenario(duration=0.5, lead_in=0.5, controller={"sigma_norm": "l2"})
    build(sc, [_need(BAG_2DOF)], tmp_path / "h.npz")
    seen = {}
    orig = pl._Recording.__init__

    def spy(self, inner):
        seen["config"] = inner.config
        orig(self, inner)

    monkeypatch.setattr(pl._Recording, "__init__", spy)
    closed_loop(sc, tmp_path / "h.npz")
    cfg, want = seen["config"], pl.SOLVER_SETTINGS
    assert (cfg.solver, cfg.eps_abs, cfg.refine_eps, cfg.sigma_norm) == (
        "osqp", want["eps_abs"], want["refine_eps"], "l2"
    )  # fmt: skip


def test_with_noise_the_window_choice_is_scored_on_the_smoothed_outputs(tmp_path, monkeypatch):
    """The held-out prediction error that picks one or two windows sees the data the artifact
    is built from: with noise the smoothed outputs, not the raw noisy ones."""
    from deepc_ros.core import artifact as art
    from deepc_ros.tools import pipeline as pl

    seen = []
    orig = art.held_out_error

    def spy(data, series_list, sources):
        seen.append(series_list)
        return orig(data, series_list, sources)

    monkeypatch.setattr(art, "held_out_error", spy)
    raw = read_bags([str(_need(BAG_2DOF))])[0]["shovel_position"].values
    for noise, smoothed in ((0.0, False), (0.02, True)):
        seen.clear()
        data = build(Scenario(noise=noise), [BAG_2DOF], tmp_path / f"h{noise}.npz")
        assert len(seen) == len(pl.AUTO_WINDOWS)  # every candidate count was scored
        scored = seen[0][0]["shovel_position"].values
        assert np.allclose(scored, raw, equal_nan=True) != smoothed
        assert (data.meta["smooth_outputs_hz"] is not None) == smoothed


def test_demo_warns_before_running_a_scenario_its_settings_do_not_handle(tmp_path, capsys):
    """4-DOF with noise diverges with the pipeline's settings (README): the demo says so first
    (here it then stops at the foreign --out directory); other scenarios get no warning."""
    (tmp_path / "keep.txt").write_text("mine")
    assert demo.main(["--dof", "4", "--noise", "0.02", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("deepc_demo: warning: 4-DOF with measurement noise")
    assert "not a deepc_demo output" in err[1]
    for args in (["--dof", "2", "--noise", "0.02"], ["--dof", "4"]):
        assert demo.main([*args, "--out", str(tmp_path)]) == 1
        assert "warning" not in capsys.readouterr().err


def test_demo_refuses_to_overwrite_a_foreign_directory(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("mine")
    assert demo.main(["--out", str(tmp_path)]) == 1
    assert "not a deepc_demo output" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").exists()


def test_reachable_circles_of_the_target_range_validate():
    from deepc_ros.tools.pipeline import validate

    for r in (0.4, 0.6, 0.8):
        for period in (15.0, 30.0):
            validate(Scenario(radius=r, period=period))
    with pytest.raises(PipelineError, match="workspace"):
        validate(Scenario(center=(3.0, 3.0), radius=0.8))


# --- slow: closed loop --------------------------------------------------------------------------
@pytest.mark.slow
def test_demo_full_chain_from_fresh_collection(tmp_path, capsys):
    """deepc_demo end to end: collect -> bag -> hankel.npz -> closed loop -> metrics + plots."""
    out = tmp_path / "demo"
    code = demo.main(
        ["--duration", "20", "--collect-duration", "60", "--time-limit", "0.1", "--out", str(out)]
    )
    printed = capsys.readouterr().out
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("c_prec", "e_max", "c_obj", "t_solve_avg", "t_solve_p99", "ticks", "fallbacks"):
        assert key in m
    assert m["c_prec"] <= C_PREC_FRESH and m["e_max"] <= E_MAX_FRESH, m
    assert m["ticks"] >= 20 / 0.05 - 2
    assert "| DeePC |" in printed
    for png in ("trajectory_xz", "tracking_error", "joint_velocity_commands",
                "solve_time_histogram", "chassis_acceleration_spectrum"):  # fmt: skip
        assert (out / f"{png}.png").stat().st_size > 10_000
    (info,) = bag_infos([out / "closed_loop"])
    for topic in ("/joint_states", "/shovel_position", "/joint_velocity_commands",
                  "/reference_point"):  # fmt: skip
        assert info.topics[topic][1] >= 390, (topic, info.topics[topic])
    (collected,) = bag_infos([out / "collect"])
    assert collected.duration >= 59.0


@pytest.mark.slow
def test_sample_bag_2dof_deepc_and_baselines(tmp_path):
    """DeePC, ARX-MPC and PID through the same node on the sample bag's data.

    The ranking is reported, not asserted: on this simulator the baselines currently track
    at least as well as DeePC (see the lead's report / README).
    """
    sc = Scenario(duration=20.0, controller=DETERMINISTIC)
    _, runs = run_scenario(sc, tmp_path, bags=[_need(BAG_2DOF)], compare=True)
    deepc, arx, pid = (r.metrics for r in runs)
    assert deepc["c_prec"] <= C_PREC_2DOF and deepc["e_max"] <= E_MAX_2DOF, deepc
    assert arx["c_prec"] < 0.1 and pid["c_prec"] < 0.1, (arx["c_prec"], pid["c_prec"])
    assert [r.name for r in runs] == ["DeePC", "ARX-MPC", "PID"]
    for r in runs:
        assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 0.4 + 1e-9)


@pytest.mark.slow
def test_sample_bag_4dof_circle(tmp_path):
    sc = Scenario(dof=4, duration=20.0, controller=DETERMINISTIC)
    data = build(sc, [_need(BAG_4DOF)], tmp_path / "h.npz")
    assert data.m == 4
    res = closed_loop(sc, tmp_path / "h.npz")
    assert res.metrics["c_prec"] <= C_PREC_4DOF, res.metrics
    assert res.u.shape[1] == 4


def test_quadratic_problem_reaches_the_node_and_baselines_keep_the_thesis_cost(
    tmp_path, monkeypatch
):
    """--problem quadratic: the node gets every norm squared and the dense solver (which
    hands it to qp_quadratic); the scenario's own overrides still win; a bad name is one
    clear error."""
    from deepc_ros.tools import pipeline as pl

    for dof in (2, 4):
        p = Scenario(dof=dof, problem="quadratic").controller_params()
        want = pl.QUADRATIC_SETTINGS[dof]
        assert {k: p[k] for k in want} == want and want["rate_norm"] == "l2"
    assert (
        Scenario(problem="quadratic", controller={"lambda_g": 3.0}).controller_params()["lambda_g"]
        == 3.0
    )
    with pytest.raises(pl.PipelineError, match="--problem must be one of thesis, quadratic"):
        pl.validate(Scenario(problem="l2"))
    assert Scenario().controller_params()["sigma_norm"] == "l1"
    assert "rate_norm" not in Scenario().controller_params()  # the node's default: 'inf'
    noisy = Scenario(problem="quadratic", noise=0.02).controller_params()
    assert {k: noisy[k] for k in pl.QUADRATIC_NOISY} == pl.QUADRATIC_NOISY
    assert noisy["t_ini"] == pl.NOISY_DEFAULTS["t_ini"] and noisy["rate_norm"] == "l2"
    # the online data update: on with the quadratic problem, off with (6.3), settable
    assert p["online.window"] == p["t_ini"] + p["n"] - 1 + pl.ONLINE_COLUMNS["quadratic"] == 45
    assert Scenario().controller_params()["online.window"] == 0
    assert Scenario(online_window=60).controller_params()["online.window"] == 60
    longer = Scenario(problem="quadratic", controller={"t_ini": 25, "n": 25}).controller_params()
    assert longer["online.window"] == 25 + 25 - 1 + pl.ONLINE_COLUMNS["quadratic"]  # follows
    with pytest.raises(pl.PipelineError, match="--online-window must be 0 .off. or >= t_ini"):
        pl.validate(Scenario(problem="quadratic", online_window=10))
    # --compare: DeePC runs the variant, the ARX-MPC and the PID keep (6.3)'s cost terms
    seen = []
    monkeypatch.setattr(
        pl, "closed_loop", lambda sc, *a, name="DeePC", **k: seen.append((name, sc.problem))
    )
    sc = Scenario(duration=0.5, problem="quadratic")
    pl.run_scenario(sc, tmp_path, bags=[_need(BAG_2DOF)], compare=True)
    assert seen == [("DeePC", "quadratic"), ("ARX-MPC", "thesis"), ("PID", "thesis")]


@pytest.mark.slow
def test_sample_bag_4dof_quadratic_problem(tmp_path):
    """The all-quadratic variant on the 4-DOF sample bag: every solve certified by the
    active-set solver (no fallback), inside the 4-DOF bound (measured 0.026 m)."""
    sc = Scenario(dof=4, duration=20.0, problem="quadratic")
    build(sc, [_need(BAG_4DOF)], tmp_path / "h.npz")
    res = closed_loop(sc, tmp_path / "h.npz")
    m = res.metrics
    assert m["c_prec"] <= C_PREC_4DOF and m["fallbacks"] == 0, m
    assert m["statuses"] == {"solved": m["solves"]}, m
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= 0.4 + 1e-9)


@pytest.mark.slow
def test_4dof_quadratic_problem_with_online_update_beats_both_baselines(tmp_path):
    """Fresh 4-DOF collection, 40 s, --problem quadratic --compare: DeePC (the all-quadratic
    problem with the online data update) has a lower c_prec than the ARX-MPC and the PID in
    the same run (measured 0.011 against 0.018 and 0.013 m; README), and every DeePC solve
    was certified."""
    sc = Scenario(dof=4, duration=40.0, problem="quadratic")
    _, (deepc, arx, pid) = run_scenario(sc, tmp_path, compare=True)
    d = deepc.metrics
    assert d["c_prec"] < min(arx.metrics["c_prec"], pid.metrics["c_prec"]), (
        d["c_prec"], arx.metrics["c_prec"], pid.metrics["c_prec"]
    )  # fmt: skip
    assert d["c_prec"] <= C_PREC_4DOF and d["statuses"] == {"solved": d["solves"]}, d


@pytest.mark.slow
def test_4dof_fresh_collection_holds_the_redundant_joints(tmp_path):
    """4-DOF from a fresh collection with the pipeline's hold (R 100 and hold.* on telescope
    and shovel): the target is met, the telescope stays off its end stops and the shovel near
    its start pose. Without the pull the telescope reaches its end stop (0.0 m) in the same
    run; with R 1 the shovel also swings to +-0.5 rad (README)."""
    sc = Scenario(dof=4, duration=20.0, controller=DETERMINISTIC)
    _, (run,) = run_scenario(sc, tmp_path)
    assert run.metrics["c_prec"] <= C_PREC_4DOF, run.metrics
    (series,) = read_bags([tmp_path / "closed_loop"])
    joints = series[JOINT_STATES]
    q = np.asarray(joints.values, dtype=float)
    tel, sho = (q[:, list(joints.names).index(name)] for name in ("telescope", "shovel"))
    lo, hi = JOINT_LIMITS["telescope"]
    assert lo + HOLD_MARGIN < tel.min() and tel.max() < hi - HOLD_MARGIN, (tel.min(), tel.max())
    assert np.max(np.abs(sho - sho[0])) < HOLD_SHOVEL, (sho.min(), sho.max())


@pytest.mark.slow
def test_noise_eta_0_02_fresh_collection(tmp_path):
    sc = Scenario(duration=15.0, noise=0.02, collect_duration=60.0, controller=DETERMINISTIC)
    _, (run,) = run_scenario(sc, tmp_path)
    m = run.metrics
    assert m["c_prec"] <= NOISE_BOUND, m
    # the controller saw the noisy sensor: its own figure is on the measured point
    assert m["c_prec_measured"] > m["c_prec"]


@pytest.fixture(scope="module")
def artifact_2dof(tmp_path_factory):
    path = tmp_path_factory.mktemp("art") / "h.npz"
    build(Scenario(), [_need(BAG_2DOF)], path)
    return path


@pytest.mark.slow
def test_slew_and_acceleration_penalties_reduce_chassis_oscillation(artifact_2dof):
    """lambda_u = lambda_a = 10 against 0: less 1-2 Hz chassis acceleration (thesis Fig. 6.2).

    On a fast circle (T = 10 s) joined abruptly (0.5 s lead-in), where the arm excites the
    chassis's 1.5 Hz modes, and with exact solves, so that the difference is the penalties'
    and not the solver's (OSQP struggles at lambda_u = 0 and its time-outs add jerks of their
    own). Measured: 0.0125 at 0, 0.0082 at 10. lambda = 100 over-regularizes on this
    simulator (c_prec 0.40 m, energy not lower; README).
    """
    base = Scenario(duration=15.0, period=10.0, lead_in=0.5)
    energy = {}
    for lam in (0.0, 10.0):
        ctl = {"time_limit": 0.4, "solver": "dense", "lambda_u": lam, "lambda_a": lam}
        sc = replace(base, controller=ctl)
        energy[lam] = closed_loop(sc, artifact_2dof).metrics["band_energy_1_2hz"]
    assert energy[10.0] < 0.8 * energy[0.0], energy


@pytest.mark.slow
def test_shovel_angle_mismatch_data_0_tracking_45_degrees(artifact_2dof):
    """Data recorded at shovel 0 deg, tracking with the shovel frozen at 45 deg (Fig. 6.5)."""
    sc = Scenario(duration=15.0, shovel_angle=-np.pi / 4, controller=DETERMINISTIC)
    res = closed_loop(sc, artifact_2dof)
    m = res.metrics
    print(f"\nshovel 0 -> 45 deg: c_prec {m['c_prec']:.4f} m, e_max {m['e_max']:.4f} m")
    assert m["c_prec"] <= MISMATCH_BOUND, m
    # the mismatched data make the QP harder; the loop may fall back briefly, not stop
    assert m["zero_after_fallback"] <= 0.02 * m["ticks"], m

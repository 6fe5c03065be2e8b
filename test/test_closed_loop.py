"""The ROS-free closed loop (deepc_ros.experiment): the controller's per-tick code on the
simulator, deterministic, for the performance claims of the profiles.

Bounds are the targets (2-DOF: c_prec <= 0.05 m, e_max <= 0.15 m; 4-DOF: c_prec <= 0.10 m)
or documented limits; the measured values are in docs/results/. Every run is deterministic
(no wall-clock deadline), so a bound holds on any machine however busy it is.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deepc_ros.bagio import read_series
from deepc_ros.core.kinematics import JOINT_LIMITS
from deepc_ros.experiment import closed_loop
from deepc_ros.experiment.chain import build, read_bags, run_scenario
from deepc_ros.experiment.scenario import Scenario
from deepc_ros.profiles import controller_values

ROOT = Path(__file__).resolve().parents[1]
BAG_2DOF = ROOT / "bags" / "m545_2dof"
BAG_4DOF = ROOT / "bags" / "m545_4dof"
C_PREC_2DOF, E_MAX_2DOF = 0.05, 0.15
C_PREC_4DOF = 0.10
#: 4-DOF hold: the telescope keeps this margin [m] from its end stops, the shovel stays this
#: close [rad] to its start pose (without the pull the telescope reaches its end stop).
HOLD_MARGIN, HOLD_SHOVEL = 0.05, 0.2
#: eta = 0.02 with the noisy profile: the bound documented in docs/results (target 0.08 m
#: mean over the held-out suite, issue 21)
NOISE_BOUND = 0.15


def values(sc: Scenario, profile=None, **overrides) -> dict:
    return controller_values(profile, **sc.controller_overrides(), **overrides)


@pytest.fixture(scope="module")
def sample_2dof():
    return read_bags([BAG_2DOF])


@pytest.fixture(scope="module")
def artifact_2dof(sample_2dof):
    sc = Scenario()
    return build(sc, *sample_2dof, values(sc))


def test_the_loop_is_deterministic_and_commands_stay_inside_the_limits(artifact_2dof):
    """Same inputs, same run: the result does not depend on the machine or its load."""
    sc = Scenario(duration=6.0)
    a = closed_loop.run(sc, artifact_2dof, values(sc))
    b = closed_loop.run(sc, artifact_2dof, values(sc))
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.xz, b.xz)
    assert np.all(np.isfinite(a.u)) and np.all(np.abs(a.u) <= 0.4 + 1e-12)
    assert a.t[0] == pytest.approx(0.05) and len(a.t) == round(6.0 / 0.05)


@pytest.mark.slow
def test_sample_bag_2dof_meets_the_targets(tmp_path, sample_2dof):
    """The recommended profile on the sample bag's data; the run's bag reads back."""
    sc = Scenario(duration=20.0)
    _, (run,) = run_scenario(sc, values(sc), tmp_path, bags=sample_2dof)
    m = run.metrics
    assert m["c_prec"] <= C_PREC_2DOF and m["e_max"] <= E_MAX_2DOF, m
    assert np.all(np.isfinite(run.u)) and np.all(np.abs(run.u) <= 0.4 + 1e-9)
    series = read_series([tmp_path / "closed_loop"])
    assert len(series["commands"]) == len(run.t) == len(series["reference_point"])


@pytest.mark.slow
def test_sample_bag_4dof_meets_the_target_with_certified_solves():
    sc = Scenario(dof=4, duration=20.0)
    v = values(sc, "m545_4dof")
    data = build(sc, *read_bags([BAG_4DOF]), v)
    assert data.m == 4
    res = closed_loop.run(sc, data, v)
    m = res.metrics
    assert m["c_prec"] <= C_PREC_4DOF and m["fallbacks"] == 0, m
    assert m["statuses"] == {"solved": m["solves"]}, m
    assert res.u.shape[1] == 4


@pytest.mark.slow
def test_4dof_fresh_collection_holds_the_redundant_joints(tmp_path):
    """The 4-DOF profile's hold keeps the telescope off its end stops and the shovel near its
    start pose, read back from the run's bag."""
    sc = Scenario(dof=4, duration=20.0)
    _, (run,) = run_scenario(sc, values(sc, "m545_4dof"), tmp_path)
    assert run.metrics["c_prec"] <= C_PREC_4DOF, run.metrics
    joints = read_series([tmp_path / "closed_loop"])["joint_states"]
    q = np.asarray(joints.values, dtype=float)
    tel, sho = (q[:, list(joints.names).index(name)] for name in ("telescope", "shovel"))
    lo, hi = JOINT_LIMITS[2]
    assert lo + HOLD_MARGIN < tel.min() and tel.max() < hi - HOLD_MARGIN, (tel.min(), tel.max())
    assert np.max(np.abs(sho - sho[0])) < HOLD_SHOVEL, (sho.min(), sho.max())


@pytest.mark.slow
def test_noise_eta_0_02_with_the_noisy_profile(tmp_path):
    sc = Scenario(duration=15.0, noise=0.02)
    _, (run,) = run_scenario(sc, values(sc, "m545_2dof_noisy"), tmp_path)
    m = run.metrics
    assert m["c_prec"] <= NOISE_BOUND, m
    # the controller saw the noisy sensor: its own figure is on the measured point
    assert m["c_prec_measured"] > m["c_prec"]


@pytest.mark.slow
def test_the_acceleration_penalty_reduces_chassis_oscillation(artifact_2dof):
    """lambda_a 10 against 0: less 1-2 Hz chassis acceleration (thesis Fig. 6.2), on a fast
    circle (T = 10 s) joined abruptly (0.5 s lead-in). The profile's lambda_a 1 buys less
    (about 10 %, docs/results) for tracking's sake; this checks the mechanism."""
    sc = Scenario(duration=15.0, period=10.0, lead_in=0.5)
    energy = {
        lam: closed_loop.run(sc, artifact_2dof, values(sc, lambda_a=lam)).metrics[
            "band_energy_1_2hz"
        ]
        for lam in (0.0, 10.0)
    }
    assert energy[10.0] < 0.8 * energy[0.0], energy


@pytest.mark.slow
def test_shovel_angle_mismatch_data_0_tracking_45_degrees(artifact_2dof):
    """Data recorded at shovel 0 deg, tracking with the shovel frozen at 45 deg (Fig. 6.5)."""
    sc = Scenario(duration=15.0, shovel_angle=-np.pi / 4)
    m = closed_loop.run(sc, artifact_2dof, values(sc)).metrics
    assert m["c_prec"] <= C_PREC_2DOF, m
    assert m["zero_after_fallback"] <= 0.02 * m["ticks"], m


@pytest.mark.slow
def test_4dof_fresh_collection_tracks_with_both_baselines_in_the_same_loop(tmp_path):
    """Fresh 4-DOF collection, 30 s: DeePC (the product problem), ARX-MPC and PID in the same
    loop (limits, reference); DeePC meets the 4-DOF target with every solve certified and
    stays within 1.5x of the better baseline (on the suite DeePC is ahead of both on 20 % of
    4-DOF scenarios: PID has the model's inverse kinematics, docs/results); all commands
    finite and inside the limits."""
    sc = Scenario(dof=4, duration=30.0)
    _, (deepc, arx, pid) = run_scenario(sc, values(sc, "m545_4dof"), tmp_path, compare=True)
    d = deepc.metrics
    best = min(arx.metrics["c_prec"], pid.metrics["c_prec"])
    assert d["c_prec"] <= 1.5 * best, (d["c_prec"], arx.metrics["c_prec"], pid.metrics["c_prec"])
    assert d["c_prec"] <= C_PREC_4DOF and d["statuses"] == {"solved": d["solves"]}, d
    for r in (deepc, arx, pid):
        assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 0.4 + 1e-9), r.name


def test_a_timed_path_is_tracked_as_reference_type_topic(artifact_2dof):
    """reference.type topic: the loop follows a stamped path (a digging stroke), ends held."""
    path = ((0.0, 6.0, 0.5), (4.0, 5.5, 0.2), (8.0, 5.1, 0.6))
    sc = Scenario(duration=10.0, path=path)
    res = closed_loop.run(sc, artifact_2dof, values(sc))
    ok = np.all(np.isfinite(res.ref), axis=1)
    np.testing.assert_allclose(res.ref[ok][-1], (5.1, 0.6))  # the last pose held
    assert res.metrics["c_prec"] < 0.1, res.metrics
    assert replace(sc, path=None).reference_points().shape == (72, 2)


def test_data_that_cannot_serve_the_reference_stop_the_chain_with_one_line(sample_2dof):
    """A circle far from where the sample bag's data are (coverage 0 %) is refused after the
    build, before any closed loop runs, naming the coverage."""
    from deepc_ros.experiment.scenario import ScenarioError

    sc = Scenario(center=(6.5, 1.6), radius=0.3)
    with pytest.raises(ScenarioError, match="cannot serve this reference: only 0% of the ref"):
        run_scenario(sc, values(sc), bags=sample_2dof)


@pytest.mark.slow
def test_encoder_sensors_meet_the_2dof_targets(tmp_path):
    """The machine's sensor model (joint encoder noise and quantization, the shovel point by
    forward kinematics of the measured joints) on the default circle."""
    sc = Scenario(duration=20.0, encoders=True)
    _, (run,) = run_scenario(sc, values(sc), tmp_path)
    m = run.metrics
    assert m["c_prec"] <= C_PREC_2DOF and m["e_max"] <= E_MAX_2DOF, m
    assert m["c_prec_measured"] != m["c_prec"]  # the controller saw the sensors, not the truth

"""Baselines: ARX identification and its MPC, and the joint-space PID on inverse kinematics."""

import math

import numpy as np
import pytest

from deepc_ros.core.baselines import ARXMPC, ARXModel, JointPID, arx_mpc_factory, trajectories
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.kinematics import forward_kinematics, inverse_kinematics_2dof, nominal_pose
from deepc_ros.sim.m545 import M545Sim

A1 = np.array([[1.2, 0.1], [0.0, 0.9]])
A2 = np.array([[-0.3, 0.0], [0.05, 0.0]])
B1 = np.array([[0.0, 0.0], [0.0, 0.0]])
B2 = np.array([[0.5, 0.0], [0.1, 0.3]])
B3 = np.array([[0.1, 0.0], [0.0, 0.2]])
BIAS = np.array([0.2, -0.1])


def _simulate(u, y0=None):
    """The test ARX system: y_k = sum A_i y_{k-i} + sum B_i u_{k-i} + b."""
    T = u.shape[0]
    y = np.zeros((T, 2)) if y0 is None else np.array(y0, float)
    for k in range(3, T):
        y[k] = A1 @ y[k - 1] + A2 @ y[k - 2] + B1 @ u[k - 1] + B2 @ u[k - 2] + B3 @ u[k - 3] + BIAS
    return y


@pytest.fixture(scope="module")
def arx_data():
    rng = np.random.default_rng(0)
    u = rng.standard_normal((400, 2))
    y = _simulate(u)
    return HankelData.from_trajectories(u, y, 6, 8, dt=0.05)


def test_trajectories_are_the_hankel_columns(arx_data):
    u, y = trajectories(arx_data)
    assert u.shape == (arx_data.columns, 14, 2)
    np.testing.assert_allclose(u[0, 6:].reshape(-1), arx_data.Uf[:, 0])
    np.testing.assert_allclose(y[3, :6].reshape(-1), arx_data.Yp[:, 3])


def test_identify_recovers_the_true_arx_model(arx_data):
    model = ARXModel.identify(arx_data, na=2, nb=3)
    np.testing.assert_allclose(model.A[0], A1, atol=1e-6)
    np.testing.assert_allclose(model.A[1], A2, atol=1e-6)
    np.testing.assert_allclose(model.B[1], B2, atol=1e-6)
    np.testing.assert_allclose(model.b, BIAS, atol=1e-6)
    assert model.rmse < 1e-8


@pytest.mark.parametrize("pairing", ["same", "next"])
def test_mpc_prediction_matches_the_model(arx_data, pairing):
    """O x0 + G u reproduces a simulation of the model in both data conventions."""
    model = ARXModel.identify(arx_data, na=2, nb=3)
    n, t_ini = 8, 6
    mpc = ARXMPC(model, n=n, dt=0.05, Q=1.0, R=0.0, pairing=pairing)
    rng = np.random.default_rng(1)
    u = rng.standard_normal((t_ini + n + 1, 2))
    y = _simulate(u)
    # 'same': rows (u_k, y_k); 'next': rows (u_k, y_{k+1})
    s = 1 if pairing == "next" else 0
    u_ini, y_ini = u[:t_ini], y[s : t_ini + s]
    u_f = u[t_ini : t_ini + n]
    x0 = (
        model.state(y_ini, u_ini)
        if pairing == "same"
        else model.state(y_ini, np.vstack((u_ini, np.zeros((1, 2)))))
    )
    pred = (mpc.O @ x0 + mpc.G @ u_f.reshape(-1)).reshape(n, 2)
    np.testing.assert_allclose(pred, y[t_ini + s : t_ini + n + s], atol=1e-6)


def test_mpc_tracks_better_than_zero_and_respects_limits(arx_data):
    model = ARXModel.identify(arx_data, na=2, nb=3)
    mpc = ARXMPC(model, n=8, dt=0.05, Q=[10.0, 10.0], R=[0.1, 0.1], lambda_u=1.0,
                 lambda_a=0.01, u_min=-0.5, u_max=0.5)  # fmt: skip
    u_ini = np.zeros((6, 2))
    y_ini = _simulate(np.zeros((6, 2)))
    r = np.tile(y_ini[-1] + [0.5, -0.3], (8, 1))
    plan = mpc.solve(u_ini, y_ini, r)
    assert plan.status in ("solved", "solved_inaccurate")
    assert np.all(plan.u <= 0.5 + 1e-6) and np.all(plan.u >= -0.5 - 1e-6)
    zero = mpc.O @ model.state(y_ini, u_ini)
    err_zero = np.sum((zero.reshape(8, 2) - r) ** 2)
    assert np.sum((plan.y - r) ** 2) < 0.8 * err_zero
    assert math.isfinite(plan.cost) and plan.cost >= 0


def test_mpc_input_reference_pulls_the_plan_like_deepc(arx_data):
    """ARX-MPC gets the same input cost ||u - u_ref||_R^2 as DeePC (the 4-DOF hold)."""
    model = ARXModel.identify(arx_data, na=2, nb=3)
    mpc = ARXMPC(model, n=8, dt=0.05, Q=[1.0, 1.0], R=[50.0, 50.0], lambda_u=1e-6,
                 lambda_a=1e-6, u_min=-0.5, u_max=0.5)  # fmt: skip
    u_ini = np.zeros((6, 2))
    y_ini = _simulate(np.zeros((6, 2)))
    r = np.tile(y_ini[-1], (8, 1))
    plain = mpc.solve(u_ini, y_ini, r)
    held = mpc.solve(u_ini, y_ini, r, u_ref=np.array([0.2, -0.1]))
    shift = held.u.mean(axis=0) - plain.u.mean(axis=0)
    assert shift[0] > 0.05 and shift[1] < -0.02, shift
    e, du = held.y.reshape(-1) - r.reshape(-1), (held.u - [0.2, -0.1]).reshape(-1)
    assert held.status == "solved"
    assert math.isclose(held.cost, e @ e + 50.0 * du @ du, rel_tol=1e-4)  # lambda's ~ 0


def test_arx_factory_uses_controller_settings(arx_data):
    settings = {"n": 8, "dt": 0.05, "Q": np.ones(2), "R": np.ones(2), "lambda_u": 0.0,
                "lambda_a": 0.0, "u_min": -np.ones(2), "u_max": np.ones(2), "pairing": "same",
                "time_limit": None}  # fmt: skip
    solver = arx_mpc_factory(na=2, nb=3)(arx_data, settings)
    assert solver.n == 8 and solver.m == 2


def test_ik_inverts_fk_over_the_recommended_circle():
    for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        x, z = 5.5 + 0.8 * np.cos(a), 0.5 + 0.8 * np.sin(a)
        q = inverse_kinematics_2dof(x, z, 0.8, 0.0)
        assert q is not None
        np.testing.assert_allclose(forward_kinematics([q[0], q[1], 0.8, 0.0]), [x, z], atol=1e-9)
    assert inverse_kinematics_2dof(20.0, 0.0) is None


def test_joint_pid_moves_the_simulated_arm_onto_a_setpoint():
    """The PID on the real simulator (no ROS) brings the shovel 0.3 m over within 10 s."""
    sim = M545Sim({"dof": 2})
    meas = sim.reset(nominal_pose())
    target = meas.shovel_xz + np.array([0.3, 0.2])

    def ik(x, z):
        return inverse_kinematics_2dof(x, z, 0.8, 0.0)

    pid = JointPID(ik, m=2, n=10, dt=0.05, u_min=-0.4, u_max=0.4)
    r = np.tile(target, (10, 1))
    y_hist = [meas.shovel_xz]
    for _ in range(200):
        plan = pid.solve(np.zeros((1, 2)), np.array(y_hist[-1:]), r)
        assert plan.status == "solved"
        assert np.all(np.abs(plan.u) <= 0.4 + 1e-12)
        meas = sim.step(np.concatenate((plan.u[0], [0.0, 0.0])))
        y_hist.append(meas.shovel_xz)
    assert np.linalg.norm(meas.true_shovel_xz - target) < 0.02


def test_joint_pid_reports_failure_out_of_reach():
    pid = JointPID(lambda x, z: None, m=2, n=5)
    plan = pid.solve(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((5, 2)))
    assert plan.status == "failed"
    assert np.all(plan.u == 0)

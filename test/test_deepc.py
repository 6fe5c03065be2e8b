"""DeePC core: exactness against an independent CVXPY/Clarabel formulation, the LTI
equivalence with MPC (thesis Fig. 4.4), validation, and the effect of lambda_g (Fig. 5.6)."""

import math

import numpy as np
import pytest
from deepc_reference import assert_matches_reference, random_lti_trajectory

from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.mpc import LinearMPC
from deepc_ros.sim.two_link import LinearTwoLink


def _random_lti_data(seed, m=2, p=2, nx=4, T=90, t_ini=4, n=6, noise=0.01):
    u, y, rng = random_lti_trajectory(seed, m, p, nx, T, noise)
    return HankelData.from_trajectories(u, y, t_ini, n, dt=0.05), u, y, rng


QUADRATIC = dict(
    lambda_g=0.5, lambda_y=30.0, lambda_u=5.0, lambda_a=1e-3, ub=0.3, problem="quadratic"
)
CASES = [
    # lambda_g, lambda_y, lambda_u, lambda_a, u_bound, y_bounds
    dict(lambda_g=0.5, lambda_y=3.0, lambda_u=1.0, lambda_a=1e-3, ub=0.3),
    dict(lambda_g=2.0, lambda_y=5.0, lambda_u=0.2, lambda_a=1e-2, ub=0.5),
    dict(lambda_g=0.0, lambda_y=math.inf, lambda_u=0.5, lambda_a=0.0, ub=0.01, T=90),
    dict(lambda_g=1.0, lambda_y=0.0, lambda_u=0.0, lambda_a=5e-3, ub=0.3),
    dict(lambda_g=0.3, lambda_y=20.0, lambda_u=0.5, lambda_a=1e-3, ub=1.0, yb=(-0.5, 1.2)),
    # every term squared: the quadratic active-set solver, also with output bounds
    QUADRATIC,
    dict(QUADRATIC, lambda_g=2.0, lambda_u=0.2, lambda_a=1e-2, ub=0.5),
    dict(QUADRATIC, yb=(-0.5, 1.2)),
]


@pytest.mark.parametrize("case", range(len(CASES)))
@pytest.mark.parametrize("seed", [0, 1])
def test_solution_matches_the_independent_formulation(case, seed):
    c = CASES[case]
    # tall data (36 columns for 40 rows) unless the case says otherwise: g cannot fit
    # everything, so sigma is exercised; hard sigma = 0 needs wide data to stay feasible
    d, u, y, rng = _random_lti_data(seed, T=c.get("T", 45))
    yb = c.get("yb")
    cfg = DeePCConfig(
        t_ini=4,
        n=6,
        dt=0.05,
        Q=[10.0, 5.0],
        R=np.array([[1.0, 0.2], [0.2, 2.0]]),
        lambda_g=c["lambda_g"],
        lambda_y=c["lambda_y"],
        lambda_u=c["lambda_u"],
        lambda_a=c["lambda_a"],
        u_min=-c["ub"],
        u_max=c["ub"],
        y_min=None if yb is None else yb[0],
        y_max=None if yb is None else yb[1],
        problem=c.get("problem", "thesis"),
    )
    ctrl = DeePC(d, cfg)
    u_ini, y_ini = u[-4:], y[-4:]
    r = np.tile(rng.uniform(1.0, 2.0, size=2), (6, 1))
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.status == "solved"
    quadratic = c.get("problem") == "quadratic"
    assert (sol.info.get("quadratic") == "solved") == quadratic  # the active-set solver
    assert sol.u.shape == (6, 2) and sol.y.shape == (6, 2) and sol.sigma.shape == (4, 2)
    assert sol.g.shape == (d.columns,) and sol.solve_time > 0
    # not worse than the oracle's (exactly feasible) point, not better than its optimum
    ref = assert_matches_reference(
        ctrl, sol, (u_ini, y_ini, r), rtol=1e-6, output_bounds=yb is not None
    )
    # the cost function itself is the section-4 objective: it reproduces CVXPY's value
    if ref.status == "optimal":
        assert ref.upper == pytest.approx(ref.value, rel=1e-6)
    # the instance really exercises the terms under test
    assert np.any(np.isclose(np.abs(sol.u), c["ub"], atol=1e-6)), "no active input bound"
    if 0 < c["lambda_y"] < math.inf:
        assert np.abs(sol.sigma).sum() > 1e-6, "sigma is zero: slack not exercised"
    if c["lambda_y"] == math.inf:
        assert np.abs(sol.sigma).max() < 1e-6
    assert np.all(sol.u <= c["ub"] + 1e-9) and np.all(sol.u >= -c["ub"] - 1e-9)
    if yb is not None:
        assert np.all(sol.y >= yb[0] - 1e-5) and np.all(sol.y <= yb[1] + 1e-5)
    # consistency of the returned plan with the data equations
    np.testing.assert_allclose(d.Uf @ sol.g, sol.u.reshape(-1), atol=1e-4)
    np.testing.assert_allclose(d.Yf @ sol.g, sol.y.reshape(-1), atol=1e-4)


def test_fig_4_4_deepc_equals_mpc_with_true_model_on_linear_two_link():
    """Noise-free PE data, lambda_g = lambda_u = lambda_a = 0, lambda_y = inf: the closed-loop
    inputs of DeePC and of MPC (4.2) with the true model coincide (thesis Fig. 4.4)."""
    dt, t_ini, n = 0.05, 6, 15
    rng = np.random.default_rng(1)
    plant = LinearTwoLink(dt)
    T = 200
    u_d, y_d = rng.uniform(-5, 5, size=(T, 2)), np.zeros((T, 2))
    plant.reset()
    for k in range(T):
        y_d[k] = plant.output()
        plant.step(u_d[k])
    data = HankelData.from_trajectories(u_d, y_d, t_ini, n, dt=dt)
    assert data.pe().is_pe
    Q, R, ub = np.diag([100.0, 100.0]), np.diag([0.01, 0.01]), 8.0
    cfg = DeePCConfig(t_ini=t_ini, n=n, dt=dt, Q=Q, R=R, u_min=-ub, u_max=ub)
    deepc = DeePC(data, cfg)
    mpc = LinearMPC(plant.Ad, plant.Bd, plant.C, plant.D, n, Q, R, -ub, ub, eps=1e-6)
    p_deepc, p_mpc = LinearTwoLink(dt), LinearTwoLink(dt)
    p_deepc.reset()
    p_mpc.reset()
    hist_u, hist_y = [np.zeros(2)] * t_ini, [np.zeros(2)] * t_ini  # at rest: a true trajectory
    target = np.tile([0.3, 0.5], (n, 1))
    U_deepc, U_mpc = [], []
    for _ in range(50):
        y_now = p_deepc.output()
        sol = deepc.solve(np.array(hist_u[-t_ini:]), np.array(hist_y[-t_ini:]), target)
        assert sol.status == "solved"
        hist_u.append(sol.u[0])
        hist_y.append(y_now)
        p_deepc.step(sol.u[0])
        u_m = mpc.solve(p_mpc.x, target)[0]
        p_mpc.step(u_m)
        U_deepc.append(sol.u[0])
        U_mpc.append(u_m)
    U_deepc, U_mpc = np.array(U_deepc), np.array(U_mpc)
    assert np.any(np.isclose(np.abs(U_mpc), ub)), "input bounds never active"
    assert np.abs(U_deepc - U_mpc).max() <= 1e-3 * np.abs(U_mpc).max()
    np.testing.assert_allclose(p_deepc.output(), p_mpc.output(), atol=1e-4)
    np.testing.assert_allclose(p_mpc.output(), [0.3, 0.5], atol=0.02)


def test_validation_errors_name_the_problem():
    d, u, y, _ = _random_lti_data(0)
    with pytest.raises(ValueError, match="do not match the data"):
        DeePC(d, DeePCConfig(t_ini=5, n=6))
    with pytest.raises(ValueError, match="dt"):
        DeePC(d, DeePCConfig(t_ini=4, n=6, dt=0.1))
    with pytest.raises(ValueError, match="u_min must be <= u_max"):
        DeePC(d, DeePCConfig(t_ini=4, n=6, u_min=[0.0, 1.0], u_max=[0.5, 0.5]))
    with pytest.raises(ValueError, match="Q has 3 entries"):
        DeePC(d, DeePCConfig(t_ini=4, n=6, Q=[1, 2, 3]))
    with pytest.raises(ValueError, match="positive semidefinite"):
        DeePC(d, DeePCConfig(t_ini=4, n=6, R=[[1.0, 0.0], [0.0, -1.0]]))
    with pytest.raises(ValueError, match="lambda_g"):
        DeePCConfig(lambda_g=-1.0)
    with pytest.raises(ValueError, match="lambda_u"):
        DeePCConfig(lambda_u=math.inf)
    with pytest.raises(ValueError, match="time_limit"):
        DeePCConfig(time_limit=0.0)
    ctrl = DeePC(d, DeePCConfig(t_ini=4, n=6, lambda_y=10.0))
    r = np.ones((6, 2))
    with pytest.raises(ValueError, match=r"u_ini must have shape \(4, 2\)"):
        ctrl.solve(u[-3:], y[-4:], r)
    bad = y[-4:].copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="y_ini contains NaN"):
        ctrl.solve(u[-4:], bad, r)
    with pytest.raises(ValueError, match="r contains NaN"):
        ctrl.solve(u[-4:], y[-4:], np.full((6, 2), np.inf))


def test_infeasible_problem_is_reported_and_command_is_safe():
    d, u, y, _ = _random_lti_data(0, noise=0.0)
    # hard output bounds the data cannot reach from this initial condition
    ctrl = DeePC(d, DeePCConfig(t_ini=4, n=6, u_min=-0.01, u_max=0.01, y_min=50.0, y_max=60.0))
    sol = ctrl.solve(u[-4:], y[-4:], np.ones((6, 2)))
    assert sol.status in ("infeasible", "failed")
    assert not sol.ok and np.all(np.isfinite(sol.u)) and np.all(sol.u == 0.0)
    assert sol.cost == math.inf


def _nonlinear_two_link_tracking_error(lambda_g: float) -> float:
    """Mean distance to a constant target over the last 30 of 80 steps (1.5 s) of DeePC on the
    nonlinear 2-link with measurement noise eta = 0.02 (5.9), data from smooth PE torques."""
    from deepc_ros.sim.two_link import NonlinearTwoLink, TwoLinkParams

    params, dt, t_ini, n, T = TwoLinkParams(d1=3.0, d2=3.0), 0.05, 6, 12, 250
    rng = np.random.default_rng(3)
    tt = np.arange(T) * dt
    u_d = np.stack(
        [
            6 * np.sin(0.3 * tt) + 4 * np.sin(0.9 * tt + 1) + 2 * np.sin(2.1 * tt),
            3 * np.sin(0.45 * tt + 0.5) + 2 * np.sin(1.3 * tt) + 1.5 * np.sin(2.9 * tt),
        ],
        axis=1,
    ) + rng.normal(0, 0.5, (T, 2))
    plant = NonlinearTwoLink(dt, params, noise_eta=0.02, seed=1)
    plant.reset()
    y_d = np.zeros((T, 2))
    for k in range(T):
        y_d[k] = plant.output()
        plant.step(u_d[k])
    data = HankelData.from_trajectories(u_d, y_d, t_ini, n, dt=dt)
    cfg = DeePCConfig(
        t_ini=t_ini,
        n=n,
        dt=dt,
        Q=[100.0, 100.0],
        R=[0.01, 0.01],
        lambda_g=lambda_g,
        lambda_y=1e4,
        u_min=-30.0,
        u_max=30.0,
    )
    ctrl = DeePC(data, cfg)
    target = np.array([0.3, 0.4])
    p = NonlinearTwoLink(dt, params, noise_eta=0.02, seed=2)
    p.reset()
    hu, hy = [], []
    for _ in range(t_ini):  # a true trajectory as the initial history: resting, zero torque
        hy.append(p.output())
        hu.append(np.zeros(2))
        p.step(np.zeros(2))
    errs = []
    for _ in range(80):
        y_now = p.output()
        sol = ctrl.solve(np.array(hu[-t_ini:]), np.array(hy[-t_ini:]), np.tile(target, (n, 1)))
        assert sol.ok, sol.status
        hu.append(sol.u[0])
        hy.append(y_now)
        p.step(sol.u[0])
        errs.append(np.linalg.norm(p.true_output() - target))
    return float(np.mean(errs[-30:]))


@pytest.mark.slow
def test_lambda_g_too_low_and_too_high_both_track_worse_on_nonlinear_two_link():
    """Thesis Fig. 5.6: under-regularized DeePC exploits the noise in the data (it 'predicts'
    the target with almost no input), over-regularized DeePC shrinks g to zero; in between it
    tracks."""
    low, good, high = (_nonlinear_two_link_tracking_error(lg) for lg in (0.0, 10.0, 300.0))
    assert good < 0.1, good
    assert low > 2 * good and high > 2 * good, (low, good, high)

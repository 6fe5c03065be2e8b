"""The quadratic problem (sigma, g and rate terms squared) and its active-set back-end
(qp_quadratic): exact in a closed loop against the interior point method and OSQP, warm
started, deterministic, a feasible point at the deadline, and a clear fallback."""

import numpy as np
import pytest
from deepc_reference import assert_matches_reference, two_link_closed_loop

from deepc_ros.core import qp_quadratic
from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.qp_dense import QPVectors
from deepc_ros.sim.two_link import LinearTwoLink

T_INI, N, UB = 6, 15, 3.0


def _two_link_data(seed=1, T=200):
    rng = np.random.default_rng(seed)
    plant = LinearTwoLink(0.05)
    u, y = rng.uniform(-5, 5, size=(T, 2)), np.zeros((T, 2))
    plant.reset()
    for k in range(T):
        y[k] = plant.output()
        plant.step(u[k])
    y += 1e-3 * rng.standard_normal(y.shape)  # a little noise: sigma and g do some work
    return HankelData.from_trajectories(u, y, T_INI, N, dt=0.05)


def _config(**kw):
    args = dict(
        t_ini=T_INI,
        n=N,
        dt=0.05,
        Q=[100.0, 100.0],
        R=0.01,
        lambda_g=0.1,
        lambda_y=1e4,
        lambda_u=0.5,
        lambda_a=1e-4,
        u_min=-UB,
        u_max=UB,
        problem="quadratic",
    )
    args.update(kw)
    return DeePCConfig(**args)


def _target():
    return np.tile([0.3, 0.5], (N, 1))


def _closed_loop(ctrl, steps=40, reset_each_step=False):
    return two_link_closed_loop(ctrl, T_INI, N, steps, reset_each_step=reset_each_step)


def test_closed_loop_optimum_matches_the_interior_point_method_and_osqp(monkeypatch):
    """Every step of a closed loop (input bounds active on some steps) is certified by the
    active-set method and has the cost the IPM (the fallback) and tight OSQP find."""
    data = _two_link_data()
    fast = DeePC(data, _config())
    sols, calls = _closed_loop(fast)
    assert all(s.status == "solved" and s.info["quadratic"] == "solved" for s in sols)
    assert any(np.any(np.isclose(np.abs(s.u), UB)) for s in sols), "bounds never active"
    osqp = DeePC(data, _config(solver="osqp", eps_abs=1e-9, eps_rel=1e-9, max_iter=400000))
    monkeypatch.setattr(
        qp_quadratic.QuadraticQP, "solve", lambda self, v, time_limit=None, max_iter=None: None
    )
    ipm = DeePC(data, _config())
    for sol, call in zip(sols, calls, strict=True):
        a, b = ipm.solve(*call), osqp.solve(*call)
        assert a.status == "solved" and a.info["quadratic"] == "fell_back"
        assert b.status == "solved"
        for other in (a, b):
            assert abs(other.cost - sol.cost) <= 1e-6 * sol.cost, (other.cost, sol.cost)
        np.testing.assert_allclose(a.u, sol.u, atol=1e-5)


def test_matches_the_clarabel_oracle_and_is_deterministic():
    data = _two_link_data(seed=2)
    sols, calls = _closed_loop(DeePC(data, _config()), steps=12)
    ctrl = DeePC(data, _config())
    for sol, call in zip(sols[::4], calls[::4], strict=True):
        assert_matches_reference(ctrl, sol, call, rtol=1e-6)
    again, _ = _closed_loop(DeePC(data, _config()), steps=12)
    for a, b in zip(sols, again, strict=True):
        assert np.array_equal(a.g, b.g)


def test_warm_start_from_the_shifted_active_set_saves_steps():
    data = _two_link_data()
    warm, _ = _closed_loop(DeePC(data, _config()))
    cold, _ = _closed_loop(DeePC(data, _config()), reset_each_step=True)
    steps_warm = sum(s.iterations for s in warm)
    steps_cold = sum(s.iterations for s in cold)
    assert steps_warm < 0.7 * steps_cold, (steps_warm, steps_cold)
    for a, b in zip(warm, cold, strict=True):  # the same optimum either way
        assert abs(a.cost - b.cost) <= 1e-9 * a.cost


def _qp_and_vectors():
    """The condensed all-quadratic problem of one closed-loop call, built by DeePC."""
    data = _two_link_data()
    ctrl = DeePC(data, _config())
    sols, calls = _closed_loop(ctrl)
    k = next(i for i, s in enumerate(sols) if np.any(np.isclose(np.abs(s.u), UB)))
    u_ini, y_ini, r = calls[k]
    return ctrl, ctrl.backend.main["fast"], ctrl.backend.vectors(u_ini, y_ini, r), sols[k]


def test_deadline_returns_a_feasible_point_with_status_time_limit():
    ctrl, qp, v, best = _qp_and_vectors()
    qp.reset()
    res = qp.solve(v, time_limit=0.0)
    assert res.status == "time_limit"
    assert np.all(np.isfinite(res.g))
    u = qp.C @ res.g  # the input box holds and the past is matched
    assert np.all(u <= qp.hi + 1e-9) and np.all(u >= qp.lo - 1e-9)
    np.testing.assert_allclose(qp.Ze @ res.g, v.b0, atol=1e-8)
    assert res.objective >= best.cost - v.const - 1e-9 * best.cost  # no better than optimal
    # and through DeePC: a deadline that has passed gives 'time_limit' and a zero plan
    z = np.zeros((T_INI, 2))
    late = DeePC(ctrl.data, _config(time_limit=1e-9)).solve(z, z, _target())
    assert late.status == "time_limit" and np.all(np.isfinite(late.u))


def test_step_cap_falls_back_to_the_interior_point_method():
    ctrl, qp, v, best = _qp_and_vectors()
    qp.reset()
    qp.max_steps = 0
    assert qp.solve(v) is None  # did not end: the caller must fall back
    z = np.zeros((T_INI, 2))
    sol = ctrl.solve(z, z, _target())
    assert sol.status == "solved" and sol.info["quadratic"] == "fell_back"


def test_dependent_equality_rows_are_refused():
    Z = np.vstack([np.eye(3)[:1], np.eye(3)[:1], np.eye(3)])  # two identical equality rows
    with pytest.raises(ValueError, match="equality rows not independent"):
        qp_quadratic.QuadraticQP(Z, 2, np.eye(3), -1.0, 1.0, rho_g=1.0)
    with pytest.raises(ValueError, match="rho_g > 0"):
        qp_quadratic.QuadraticQP(Z[1:], 1, np.eye(3), -1.0, 1.0, rho_g=0.0)


def test_quadratic_qp_on_a_small_problem_by_hand():
    """min (g1 - 2)^2 + (g2 + 3)^2 + g'g s.t. g1 + g2 = 0, -1 <= g1 <= 1: optimum g = (1, -1)
    with the upper bound of g1 active (without it g1 = 1.25)."""
    Z = np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    P = 2.0 * np.eye(2)
    qp = qp_quadratic.QuadraticQP(Z, 1, P, [-1.0, -np.inf], [1.0, np.inf], rho_g=1.0)
    v = QPVectors(q=np.array([-4.0, 6.0]), b=np.zeros(0), b0=np.zeros(1), const=13.0)
    res = qp.solve(v)
    assert res.status == "solved"
    np.testing.assert_allclose(res.g, [1.0, -1.0], atol=1e-12)
    assert res.objective == pytest.approx(1.0 + 4.0 + 2.0)

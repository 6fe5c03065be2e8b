"""The dense and OSQP back-ends: exact against the independent oracle on random instances
that exercise every term, the deadline path, determinism, the exact-penalty shortcut, OSQP's
deadline safeguards and refinement, and the quadratic problem."""

import math

import numpy as np
import pytest
from deepc_reference import assert_matches_reference, random_lti_trajectory

from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData


def _lti_instance(seed, m=2, p=2, nx=4, T=60, t_ini=4, n=6, noise=0.01):
    """Random stable LTI data (with output noise, so sigma is needed) and a reference."""
    u, y, rng = random_lti_trajectory(seed, m, p, nx, T, noise)
    data = HankelData.from_trajectories(u, y, t_ini, n, dt=0.05)
    r = np.tile(rng.uniform(1.0, 2.0, size=p), (n, 1))
    return data, u[-t_ini:], y[-t_ini:], r


def _config(**kw):
    args = dict(
        t_ini=4,
        n=6,
        dt=0.05,
        Q=[10.0, 5.0],
        R=np.array([[1.0, 0.2], [0.2, 2.0]]),
        lambda_g=2.0,
        lambda_y=5.0,
        lambda_u=0.2,
        lambda_a=1e-2,
        u_min=-0.5,
        u_max=0.5,
    )
    args.update(kw)
    return DeePCConfig(**args)


@pytest.mark.parametrize("seed", range(6))
def test_dense_solver_is_exact_on_random_instances(seed):
    data, u_ini, y_ini, r = _lti_instance(seed)
    ctrl = DeePC(data, _config())
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.status == "solved"
    ref = assert_matches_reference(ctrl, sol, (u_ini, y_ini, r))
    np.testing.assert_allclose(sol.u, ref.u, atol=1e-3)
    # every term of (6.3) is in play: input bounds active, sigma nonzero, both inf-norms > 0
    assert np.any(np.isclose(np.abs(sol.u), 0.5, atol=1e-7)), "no active input bound"
    assert np.abs(sol.sigma).sum() > 1e-4, "sigma is zero"
    du = np.diff(np.vstack([u_ini[-1:], sol.u]), axis=0)
    assert np.abs(du).max() > 1e-4
    # the returned plan is the data equations' trajectory, inside the bounds
    np.testing.assert_allclose(data.Uf @ sol.g, sol.u.reshape(-1), atol=1e-9)
    np.testing.assert_allclose(data.Up @ sol.g, u_ini.reshape(-1), atol=1e-9)
    assert np.all(np.abs(sol.u) <= 0.5)


@pytest.mark.parametrize(
    "kw",
    [
        dict(lambda_y=math.inf, lambda_g=0.5),  # hard sigma = 0 (4.7)
        dict(lambda_y=0.0),  # sigma free
        dict(lambda_u=0.0, lambda_a=0.0),  # no inf-norm terms
        dict(y_min=0.0, y_max=1.3),  # output bounds
    ],
)
def test_dense_solver_is_exact_for_each_variant_of_the_problem(kw):
    data, u_ini, y_ini, r = _lti_instance(3, T=90 if kw.get("lambda_y") == math.inf else 60)
    ctrl = DeePC(data, _config(**kw))
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.status == "solved"
    assert_matches_reference(ctrl, sol, (u_ini, y_ini, r), output_bounds="y_min" in kw)
    if "y_min" in kw:
        assert np.all(sol.y >= -1e-6) and np.all(sol.y <= 1.3 + 1e-6)


def test_deadline_returns_a_finite_best_iterate_with_status_time_limit():
    data, u_ini, y_ini, r = _lti_instance(1, T=120, t_ini=6, n=10)
    cfg = _config(t_ini=6, n=10, time_limit=1e-5)
    ctrl = DeePC(data, cfg)
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.status == "time_limit"
    assert not sol.ok  # the caller falls back (control_loop uses the previous plan)
    assert np.all(np.isfinite(sol.u)) and np.all(np.abs(sol.u) <= 0.5)
    assert np.all(np.isfinite(sol.g)) and np.all(np.isfinite(sol.y))
    assert math.isfinite(sol.cost)
    assert sol.solve_time < 0.5
    # with a generous budget the same controller solves the same instance
    ctrl.config.time_limit = 5.0
    assert ctrl.solve(u_ini, y_ini, r).status == "solved"


def test_dense_solver_is_deterministic():
    data, u_ini, y_ini, r = _lti_instance(4)
    a = DeePC(data, _config()).solve(u_ini, y_ini, r)
    ctrl = DeePC(data, _config())
    b = ctrl.solve(u_ini, y_ini, r)
    c = ctrl.solve(u_ini, y_ini, r)  # no hidden state between calls
    for s in (b, c):
        assert s.status == a.status
        assert np.array_equal(s.u, a.u) and np.array_equal(s.g, a.g)
        assert s.cost == a.cost and s.iterations == a.iterations


def test_osqp_formulation_stays_selectable_and_agrees():
    data, u_ini, y_ini, r = _lti_instance(2)
    dense = DeePC(data, _config()).solve(u_ini, y_ini, r)
    osqp = DeePC(data, _config(solver="osqp", max_iter=100000)).solve(u_ini, y_ini, r)
    assert osqp.ok and "osqp_status" in osqp.info
    assert dense.cost <= osqp.cost + 1e-6 * dense.cost
    assert abs(osqp.cost - dense.cost) <= 1e-3 * dense.cost


def test_osqp_polishes_only_without_a_deadline():
    """OSQP's polish does not check the time limit (it overran the 45 ms deadline by up to
    7 ms at 4-DOF), so a time_limit turns it off; without one the solve is polished."""
    data, u_ini, y_ini, r = _lti_instance(3)  # an instance OSQP's polish succeeds on
    free = DeePC(data, _config(solver="osqp", max_iter=100000))
    timed = DeePC(data, _config(solver="osqp", max_iter=100000, time_limit=5.0))
    a, b = free.solve(u_ini, y_ini, r), timed.solve(u_ini, y_ini, r)
    assert free.backend.settings.polishing and a.info["polished"]
    assert not timed.backend.settings.polishing and not b.info["polished"]
    assert a.ok and b.ok


def test_osqp_keeps_rho_fixed_when_a_refactorization_could_overrun_the_deadline(monkeypatch):
    """A rho update refactors the KKT system without checking the deadline: when one
    refactorization takes more than RHO_UPDATE_SHARE of the time limit, rho stays fixed (and
    says so)."""
    import deepc_ros.core.solvers.osqp_backend as osqp_mod

    data, u_ini, y_ini, r = _lti_instance(3)
    kw = dict(solver="osqp", max_iter=100000, time_limit=5.0)
    adaptive = DeePC(data, _config(**kw))
    monkeypatch.setattr(osqp_mod, "RHO_UPDATE_SHARE", 0.0)  # any refactorization is slow
    fixed = DeePC(data, _config(**kw))
    a, b = adaptive.solve(u_ini, y_ini, r), fixed.solve(u_ini, y_ini, r)
    assert adaptive.adaptive_rho and a.info["adaptive_rho"] and a.info["rho_updates"] > 0
    assert not fixed.adaptive_rho and not fixed.backend.settings.adaptive_rho
    assert not b.info["adaptive_rho"] and b.info["rho_updates"] == 0
    assert a.ok and b.ok and abs(a.cost - b.cost) <= 1e-3 * a.cost
    # without a deadline there is nothing to overrun: adaptive rho stays on
    assert DeePC(data, _config(solver="osqp")).adaptive_rho


def test_osqp_refinement_continues_a_loose_solve_to_the_tight_tolerance():
    """refine_eps: a solve that met the loose eps goes on from its iterate; the kept point is
    closer to the exact optimum than the loose one, and the loose settings are restored."""
    data, u_ini, y_ini, r = _lti_instance(3)
    exact = DeePC(data, _config()).solve(u_ini, y_ini, r)
    kw = dict(solver="osqp", eps_abs=1e-2, eps_rel=1e-2, polish=False)
    loose = DeePC(data, _config(**kw)).solve(u_ini, y_ini, r)
    ctrl = DeePC(data, _config(**kw, refine_eps=1e-6))
    refined = ctrl.solve(u_ini, y_ini, r)
    assert refined.ok and loose.status == "solved_inaccurate"  # OSQP met its loose eps
    assert max(loose.info["certificate"].values()) > max(refined.info["certificate"].values())
    assert refined.info["refine"] == "solved" and refined.info["refined"]
    assert refined.iterations > loose.iterations
    gap = lambda s: abs(s.cost - exact.cost) / exact.cost  # noqa: E731
    assert gap(refined) < 1e-3 < gap(loose), (gap(refined), gap(loose))
    assert ctrl.backend.settings.eps_abs == ctrl.backend.settings.eps_rel == 1e-2


def test_osqp_refinement_that_misses_keeps_the_first_stage_point(monkeypatch):
    """A second stage that runs out of time (or fails) never replaces the first stage's point."""
    data, u_ini, y_ini, r = _lti_instance(3)
    kw = dict(solver="osqp", eps_abs=1e-2, eps_rel=1e-2, polish=False)
    first = DeePC(data, _config(**kw)).solve(u_ini, y_ini, r)
    ctrl = DeePC(data, _config(**kw, refine_eps=1e-6, time_limit=5.0))
    run = ctrl.backend._run
    calls = []

    def second_stage_times_out():
        out = run()
        calls.append(ctrl.backend.settings.eps_abs)
        if len(calls) == 2:
            out = {**out, "status": "time_limit", "x": np.full_like(out["x"], np.nan)}
        return out

    monkeypatch.setattr(ctrl.backend, "_run", second_stage_times_out)
    sol = ctrl.solve(u_ini, y_ini, r)
    assert calls == [1e-2, 1e-6]  # the second stage ran at refine_eps
    assert sol.info["refine"] == "time_limit" and not sol.info["refined"]
    assert sol.status == first.status and np.array_equal(sol.u, first.u)
    assert ctrl.backend.settings.eps_abs == 1e-2
    assert sol.solve_time <= 5.0


@pytest.mark.parametrize(
    "kw, word",
    [(dict(refine_eps=-1e-6), "refine_eps"), (dict(eps_abs=1e-4, refine_eps=1e-4), "refine_eps"),
     (dict(eps_rel=float("nan")), "eps_rel")],
)  # fmt: skip
def test_bad_osqp_tolerances_are_rejected_by_name(kw, word):
    with pytest.raises(ValueError, match=word):
        DeePCConfig(**kw)


@pytest.mark.parametrize("seed", range(4))
def test_sigma_zero_shortcut_is_the_exact_optimum_when_its_multipliers_allow_it(seed):
    """Wide noisy data ([Up; Yp] full row rank) and a large lambda_y (the thesis's 1e5): the
    solver takes the sigma = 0 variant, and its answer is the optimum of the soft problem."""
    data, u_ini, y_ini, r = _lti_instance(seed, T=120)
    ctrl = DeePC(data, _config(lambda_y=1e5, lambda_g=0.5))
    assert ctrl.backend.hard_variant is not None
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.status == "solved" and sol.info["route"] == "sigma_zero"
    assert np.abs(sol.sigma).max() == 0.0
    np.testing.assert_allclose(data.Yp @ sol.g, y_ini.reshape(-1), atol=1e-8)
    assert_matches_reference(ctrl, sol, (u_ini, y_ini, r))  # (the optimal u need not be unique)


@pytest.mark.parametrize("lambda_y", [0.05, 0.5])
def test_sigma_rows_whose_multipliers_exceed_lambda_y_are_freed_and_the_result_is_exact(lambda_y):
    """Same data, small lambda_y: matching y_ini exactly costs more than lambda_y per unit on
    some rows, so the optimum has sigma != 0 there; the solver frees exactly those rows."""
    data, u_ini, y_ini, r = _lti_instance(0, T=120)
    ctrl = DeePC(data, _config(lambda_y=lambda_y, lambda_g=0.5))
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.status == "solved" and sol.info["route"] == "sigma_partial"
    assert np.abs(sol.sigma).sum() > 1e-4
    assert_matches_reference(ctrl, sol, (u_ini, y_ini, r))


def test_no_shortcut_when_sigma_zero_may_be_infeasible():
    """Tall data: [Up; Yp] has more rows than columns, sigma = 0 may have no solution."""
    data, u_ini, y_ini, r = _lti_instance(0, T=20)
    assert data.columns < data.Up.shape[0] + data.Yp.shape[0]
    ctrl = DeePC(data, _config(lambda_y=1e5))
    assert ctrl.backend.hard_variant is None
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.info["route"] == "soft"


def test_shortcut_starts_from_the_last_accepted_rows_and_stays_exact():
    """The free sigma rows of an accepted variant are the next call's start (saves rounds on
    a closed loop); the answer on a different instance is still the exact optimum."""
    data, u_ini, y_ini, r = _lti_instance(0, T=120)
    ctrl = DeePC(data, _config(lambda_y=0.5, lambda_g=0.5))
    first = ctrl.solve(u_ini, y_ini, r)
    assert first.info["route"] == "sigma_partial" and ctrl.backend.penalty_rows.size > 0
    y2, r2 = y_ini * 1.01, r + 0.05
    sol = ctrl.solve(u_ini, y2, r2)
    assert sol.status == "solved" and sol.info["route"] == "sigma_partial"
    assert_matches_reference(ctrl, sol, (u_ini, y2, r2))
    ctrl.reset()
    assert ctrl.backend.penalty_rows.size == 0


def test_after_the_shortcut_gave_up_the_soft_problem_is_solved_directly(monkeypatch):
    """When the shortcut ends in the soft problem anyway, the next PENALTY_RETRY calls skip it
    (its rounds only cost time there); then it is tried again. Answers stay exact."""
    import deepc_ros.core.solvers.dense as dm

    monkeypatch.setattr(dm, "PENALTY_ROUNDS", 1)  # one round cannot free the rows it needs
    data, u_ini, y_ini, r = _lti_instance(0, T=120)
    ctrl = DeePC(data, _config(lambda_y=0.5, lambda_g=0.5))
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.info["route"] == "soft" and ctrl.backend.penalty_skip == dm.PENALTY_RETRY
    for k in range(dm.PENALTY_RETRY):
        sol = ctrl.solve(u_ini, y_ini, r)
        assert sol.info["route"] == "soft" and sol.info["shortcut"] == "skipped"
        assert ctrl.backend.penalty_skip == dm.PENALTY_RETRY - 1 - k
    assert sol.status == "solved"
    assert_matches_reference(ctrl, sol, (u_ini, y_ini, r))
    sol = ctrl.solve(u_ini, y_ini, r)  # tried again (and gives up again)
    assert sol.info["shortcut"] == "tried" and ctrl.backend.penalty_skip == dm.PENALTY_RETRY


def _all_backends_reach_the_oracle(data, u_ini, y_ini, r, u_ref=None, **kw):
    """{back-end: solution} after checking that every back-end of the configured problem
    reaches the oracle's optimum (OSQP at tight eps, certified or honestly inaccurate)."""
    problem = kw.get("problem", "thesis")
    names = ("dense", "osqp") + (("quadratic",) if problem == "quadratic" else ())
    out = {}
    for name in names:
        extra = dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=400000) if name == "osqp" else {}
        ctrl = DeePC(data, _config(**kw, solver=name, **extra))
        sol = ctrl.solve(u_ini, y_ini, r, u_ref=u_ref)
        assert sol.ok, (name, sol.status)
        if sol.status == "solved":
            assert_matches_reference(ctrl, sol, (u_ini, y_ini, r), u_ref=u_ref)
        else:  # OSQP: inaccurate but never far off
            ref = assert_matches_reference(ctrl, sol, (u_ini, y_ini, r), rtol=1e-3, u_ref=u_ref)
            assert ref.upper < np.inf
        out[name] = (ctrl, sol)
    assert out["dense"][1].status == "solved"
    return out


@pytest.mark.parametrize("seed", range(2))
def test_input_reference_is_exact_with_every_backend(seed):
    """solve(..., u_ref=...) minimises ||u_k - u_ref,k||_R^2 (the hold of redundant joints):
    every back-end reaches the oracle's optimum of that problem, the plan moves toward u_ref,
    and u_ref None or zero is the thesis's problem."""
    data, u_ini, y_ini, r = _lti_instance(seed)
    kw = dict(R=50.0)
    u_ref = np.array([0.3, -0.2])
    sols = _all_backends_reach_the_oracle(data, u_ini, y_ini, r, u_ref=u_ref, **kw)
    dense, a = sols["dense"]
    b = sols["osqp"][0].solve(u_ini, y_ini, r, u_ref=np.tile(u_ref, (r.shape[0], 1)))
    assert b.ok and abs(b.cost - a.cost) <= 1e-5 * a.cost
    plain = DeePC(data, _config(**kw)).solve(u_ini, y_ini, r)
    zero = DeePC(data, _config(**kw)).solve(u_ini, y_ini, r, u_ref=np.zeros(2))
    np.testing.assert_allclose(zero.u, plain.u, atol=1e-9)
    assert abs(zero.cost - plain.cost) <= 1e-9 * plain.cost
    # the pull: the mean input moves toward u_ref on both channels
    shift = a.u.mean(axis=0) - plain.u.mean(axis=0)
    assert np.all(np.sign(shift) == np.sign(u_ref)), shift
    with pytest.raises(ValueError, match="u_ref contains NaN"):
        dense.solve(u_ini, y_ini, r, u_ref=np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="u_ref must have shape"):
        dense.solve(u_ini, y_ini, r, u_ref=np.zeros(3))


@pytest.mark.parametrize("seed", range(2))
def test_quadratic_problem_is_exact_with_every_backend_and_differs_from_the_thesis(seed):
    """problem='quadratic' (every penalty squared): the dense, quadratic and OSQP back-ends
    reach the oracle's optimum of that problem; g is dense (every column shares the fit)
    where (6.3)'s l1 regularizer picks few columns, and the two optima differ."""
    data, u_ini, y_ini, r = _lti_instance(seed)
    kw = dict(problem="quadratic", lambda_g=5.0, lambda_y=30.0, lambda_u=5.0, lambda_a=1e-4)
    sols = _all_backends_reach_the_oracle(data, u_ini, y_ini, r, **kw)
    ctrl, a = sols["quadratic"]
    assert a.info["quadratic"] == "solved" and a.info["backend"] == "quadratic"
    assert a.cost == pytest.approx(ctrl.cost_of(u_ini, y_ini, r, a.g, a.u, a.y, a.sigma), rel=1e-9)
    assert abs(sols["dense"][1].cost - a.cost) <= 1e-7 * a.cost
    assert "quadratic" not in sols["dense"][1].info  # the dense back-end: its own IPM
    assert np.sum(np.abs(a.g) > 1e-6) == a.g.size
    assert np.all(np.abs(a.sigma) > 1e-7)  # a least-squares slack: every row takes some
    thesis = DeePC(data, _config(**{**kw, "problem": "thesis"})).solve(u_ini, y_ini, r)
    assert np.sum(np.abs(thesis.g) > 1e-6) < a.g.size
    assert abs(thesis.cost - a.cost) > 1e-3 * a.cost

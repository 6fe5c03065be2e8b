"""'solved' means certified, on every back-end: the PyDeePC three-pulley closed loop of issue
22 (where the dense solver once called points up to 5e-4 above the optimum 'solved'), the
iteration cap as a deterministic budget, and the same answer for the same inputs."""

import math

import numpy as np
import pytest
from deepc_reference import Pulley, assert_feasible, assert_matches_reference

from deepc_ros.core.deepc import GOOD_STATUSES, SOLVERS, DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.solvers import CERT_TOL, INACCURATE_TOL

T_INI, N, T = 4, 10, 50
NOISE = 1e-2
#: (problem, solver) pairs: every back-end on every problem it solves
PAIRS = [
    ("thesis", "dense"),
    ("thesis", "osqp"),
    ("quadratic", "quadratic"),
    ("quadratic", "dense"),
    ("quadratic", "osqp"),
]


def _pulley_data(seed):
    rng = np.random.default_rng(seed)
    plant = Pulley()
    u = rng.standard_normal((T, 1))
    y = np.zeros((T, 1))
    for k in range(T):
        y[k] = plant.output()
        plant.step(u[k, 0])
    y += NOISE * rng.standard_normal(y.shape)
    return HankelData.from_trajectories(u, y, T_INI, N, dt=0.05), rng


def _config(problem, solver, **kw):
    args = dict(
        t_ini=T_INI, n=N, dt=0.05, Q=1e3, R=0.1, lambda_g=1.0, lambda_y=1.0,
        problem=problem, solver=solver,
    )  # fmt: skip
    args.update(kw)
    return DeePCConfig(**args)


def _pulley_loop(ctrl, rng, steps):
    """Closed loop to r = 1 with output noise: (solutions, calls)."""
    plant = Pulley()
    hu, hy = [np.zeros(1)] * T_INI, [np.zeros(1)] * T_INI
    r = np.ones((N, 1))
    sols, calls = [], []
    for _ in range(steps):
        y_now = plant.output() + NOISE * rng.standard_normal()
        call = (np.array(hu[-T_INI:]), np.array(hy[-T_INI:]), r)
        sol = ctrl.solve(*call)
        sols.append(sol)
        calls.append(call)
        u0 = sol.u[0] if sol.ok else np.zeros(1)
        hu.append(u0)
        hy.append(np.array([y_now]))
        plant.step(u0[0])
    return sols, calls


def _check_loop(problem, solver, seed, steps=100):
    data, rng = _pulley_data(seed)
    ctrl = DeePC(data, _config(problem, solver))
    sols, calls = _pulley_loop(ctrl, rng, steps)
    solved = 0
    for sol, call in zip(sols, calls, strict=True):
        assert sol.status in GOOD_STATUSES, sol.status
        cert = sol.info["certificate"]
        worst = max(cert["pres"], cert["dres"], cert["gap"])
        assert worst <= (CERT_TOL if sol.status == "solved" else INACCURATE_TOL), cert
        if sol.status != "solved":
            continue  # an honest 'solved_inaccurate' says what it is
        solved += 1
        assert_feasible(ctrl, sol, call[0], call[1])
        assert_matches_reference(ctrl, sol, call, rtol=1e-6)
    return solved, sols


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_solved_step_of_the_pulley_loop_is_the_optimum_dense(seed):
    """The issue-22 case: (6.3) on the pulley plant, the default (dense) back-end."""
    solved, sols = _check_loop("thesis", "auto", seed)
    assert solved >= 95, [s.status for s in sols]  # certification is the rule, not luck
    assert {s.info["route"] for s in sols} >= {"sigma_zero"} or solved == 100


@pytest.mark.slow
@pytest.mark.parametrize("problem, solver", PAIRS)
@pytest.mark.parametrize("seed", [3, 4])
def test_every_solved_step_of_the_pulley_loop_is_the_optimum_all_backends(problem, solver, seed):
    solved, _ = _check_loop(problem, solver, seed)
    assert solved >= (1 if solver == "osqp" else 95)


@pytest.mark.parametrize("problem, solver", PAIRS)
def test_every_backend_on_the_pulley_loop_is_certified_or_honestly_inaccurate(problem, solver):
    solved, _ = _check_loop(problem, solver, seed=5, steps=30)
    assert solved >= (0 if solver == "osqp" else 28)


@pytest.mark.parametrize("problem, solver", PAIRS)
def test_without_a_time_limit_every_backend_is_deterministic(problem, solver):
    """Same inputs, same answer (time_limit None): the ROS-free closed loop relies on it."""
    data, _ = _pulley_data(0)
    runs = []
    for _ in range(2):
        sols, _ = _pulley_loop(DeePC(data, _config(problem, solver)), np.random.default_rng(9), 15)
        runs.append(sols)
    for a, b in zip(*runs, strict=True):
        assert a.status == b.status and a.iterations == b.iterations
        assert np.array_equal(a.g, b.g) and a.cost == b.cost


@pytest.mark.parametrize("problem, solver", PAIRS)
def test_max_iter_is_a_deterministic_budget_on_every_backend(problem, solver):
    """A cap too small to certify gives 'time_limit' (info['budget'] 'iterations') with a
    finite point, the same point every time; a large cap changes nothing."""
    data, rng = _pulley_data(1)
    _, calls = _pulley_loop(DeePC(data, _config(problem, solver)), rng, 6)
    call = calls[-1]
    free = DeePC(data, _config(problem, solver)).solve(*call)
    cap = 3
    a = DeePC(data, _config(problem, solver, max_iter=cap)).solve(*call)
    b = DeePC(data, _config(problem, solver, max_iter=cap)).solve(*call)
    assert a.iterations <= cap
    assert np.array_equal(a.u, b.u) and a.iterations == b.iterations
    if problem == "quadratic" and a.status == "solved":  # no inequality: one step suffices
        assert np.array_equal(a.g, free.g)
    else:
        assert a.status == "time_limit" and a.info["budget"] == "iterations", a.status
        assert not a.ok and np.all(np.isfinite(a.u))
    big = DeePC(data, _config(problem, solver, max_iter=10**6)).solve(*call)
    assert big.status == free.status and np.array_equal(big.g, free.g)


def test_solver_names_and_problem_pairs_are_checked_by_name():
    assert set(SOLVERS) == {"auto", "dense", "quadratic", "osqp"}
    data, _ = _pulley_data(0)
    with pytest.raises(ValueError, match="does not solve the 'thesis' problem"):
        DeePC(data, _config("thesis", "quadratic"))
    with pytest.raises(ValueError, match="problem must be one of thesis, quadratic"):
        DeePCConfig(problem="l2")
    with pytest.raises(ValueError, match="solver must be one of auto, dense, quadratic, osqp"):
        DeePCConfig(solver="cvxpy")
    with pytest.raises(ValueError, match="blas_threads"):
        DeePCConfig(blas_threads=-1)
    assert DeePCConfig().backend == "dense"
    assert DeePCConfig(problem="quadratic").backend == "quadratic"
    assert DeePC(data, _config("quadratic", "auto")).backend.name == "quadratic"


def test_blas_threads_are_bounded_during_the_solve_whatever_the_process_says(monkeypatch):
    """The solver runs with DeePCConfig.blas_threads BLAS threads, set by the library, and
    leaves the process's own setting as it was afterwards."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from deepc_ros.core import solvers

    seen = []
    solve = solvers.DenseBackend.solve

    def blas():
        return {
            i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"
        }

    def spy(self, *a, **kw):
        seen.append(blas())
        return solve(self, *a, **kw)

    monkeypatch.setattr(solvers.DenseBackend, "solve", spy)
    data, _ = _pulley_data(0)
    z = np.zeros((T_INI, 1))
    with threadpool_limits(limits=2, user_api="blas"):
        before = blas()
        for threads in (1, 2):
            DeePC(data, _config("thesis", "dense", blas_threads=threads)).solve(
                z, z, np.ones((N, 1))
            )
        after = blas()
    assert seen and set(seen[0].values()) == {1}
    assert seen[1] == before  # 2 threads: what the process allows under its limit of 2
    assert after == before


def test_an_uncertifiable_point_is_not_called_solved(monkeypatch):
    """When neither the polish nor the interior point method can certify, the dense back-end
    says 'solved_inaccurate' and reports the measures of the point it returns."""
    from deepc_ros.core import qp_dense

    monkeypatch.setattr(qp_dense, "IPM_CERT_TOL", 1e-30)  # the IPM cannot reach it
    monkeypatch.setattr(qp_dense, "MAX_FACES", 0)  # and there is no polish
    data, rng = _pulley_data(0)
    sols, _ = _pulley_loop(DeePC(data, _config("thesis", "dense")), rng, 5)
    for sol in sols:
        assert sol.status == "solved_inaccurate"
        cert = sol.info["certificate"]
        assert CERT_TOL < 1e-30 or max(cert.values()) <= INACCURATE_TOL
        assert math.isfinite(sol.cost)

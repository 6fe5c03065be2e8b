"""Independent CVXPY formulation of docs/design.md section 5 (and the quadratic problem), solved by
Clarabel, as a test oracle that does not need Clarabel to reach any tolerance.

The oracle's point is made exactly feasible (a least-norm correction onto the equality rows
and the bound rows it has at or past a bound) and its cost evaluated with the formula: that
is an upper bound on the optimum whatever Clarabel's status. Clarabel's own objective is a
lower bound only to the accuracy its status certifies (``uncertainty``).
"""

import math
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

#: Clarabel's reduced ('optimal_inaccurate') gap tolerance at its defaults (clarabel 0.11).
REDUCED_TOL = 5e-5


@dataclass
class Reference:
    upper: float  # cost at the oracle's point made exactly feasible (>= the optimum)
    value: float  # Clarabel's objective value
    status: str
    uncertainty: float  # what Clarabel's status certifies about `value` (absolute)
    g: np.ndarray
    u: np.ndarray
    y: np.ndarray


class ReferenceProblem:
    """The problem written from the formula in CVXPY with Parameters (built once per
    controller, so a closed loop of references costs one canonicalization)."""

    def __init__(self, data, cfg, Q, R, u_min, u_max, y_min=None, y_max=None):
        n, t, m, p = cfg.n, cfg.t_ini, data.m, data.p
        quad = cfg.problem == "quadratic"
        self.u_ini, self.y_ini = cp.Parameter((t, m)), cp.Parameter((t, p))
        self.r, self.u_ref = cp.Parameter((n, p)), cp.Parameter((n, m))
        g = cp.Variable(data.columns)
        u = cp.Variable((n, m))
        y = cp.Variable((n, p))
        cons = [
            data.Up @ g == cp.vec(self.u_ini, order="C"),
            data.Uf @ g == cp.vec(u, order="C"),
            data.Yf @ g == cp.vec(y, order="C"),
        ]
        cost = 0
        rate = cp.sum_squares if quad else cp.norm_inf
        norm = cp.sum_squares if quad else cp.norm1
        if cfg.lambda_y == math.inf:
            cons.append(data.Yp @ g == cp.vec(self.y_ini, order="C"))
        else:
            sigma = cp.Variable(t * p)
            cons.append(data.Yp @ g == cp.vec(self.y_ini, order="C") + sigma)
            if cfg.lambda_y > 0:
                cost += cfg.lambda_y * norm(sigma)
        Lq = np.linalg.cholesky(Q + 1e-300 * np.eye(p)).T
        Lr = np.linalg.cholesky(R + 1e-300 * np.eye(m)).T
        cost += cp.sum_squares((y - self.r) @ Lq.T) + cp.sum_squares((u - self.u_ref) @ Lr.T)
        for k in range(n):
            du = u[k] - (self.u_ini[t - 1] if k == 0 else u[k - 1])
            if cfg.lambda_u > 0:
                cost += cfg.lambda_u * rate(du)
            cons += [u[k] >= u_min, u[k] <= u_max]
            if y_min is not None:
                cons += [y[k] >= y_min]
            if y_max is not None:
                cons += [y[k] <= y_max]
        for k in range(n - 1):
            if cfg.lambda_a == 0:
                break
            prev = self.y_ini[t - 1] if k == 0 else y[k - 1]
            d2 = y[k + 1] - 2 * y[k] + prev  # dt^2 a_k, scaled after the norm
            cost += cfg.lambda_a * rate(d2) / cfg.dt ** (4 if quad else 2)
        if cfg.lambda_g > 0:
            cost += cfg.lambda_g * norm(g)
        self.prob = cp.Problem(cp.Minimize(cost), cons)
        self.g, self.u, self.y = g, u, y

    def solve(self, u_ini, y_ini, r, u_ref=None):
        """Clarabel on one instance: (status, value, g, u, y)."""
        self.u_ini.value, self.y_ini.value, self.r.value = u_ini, y_ini, r
        self.u_ref.value = (
            np.zeros(self.u_ref.shape)
            if u_ref is None
            else (np.broadcast_to(u_ref, self.u_ref.shape))
        )
        try:
            self.prob.solve(
                solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10
            )
        except cp.error.SolverError:
            return "failed", math.nan, None, None, None
        return self.prob.status, float(self.prob.value), self.g.value, self.u.value, self.y.value


def solve_reference(
    data, cfg, Q, R, u_ini, y_ini, r, u_min, u_max, y_min=None, y_max=None, u_ref=None
):
    """Clarabel on the problem written from the formula: (status, value, g, u, y)."""
    return ReferenceProblem(data, cfg, Q, R, u_min, u_max, y_min, y_max).solve(
        u_ini, y_ini, r, u_ref
    )


_CACHE: dict = {}


def _feasible(ctrl, g, u_ini, y_ini, output_bounds):
    """g corrected (least norm) onto Up g = u_ini, Yp g = y_ini (if hard) and the bounds it
    touches or crosses, held at the bound."""
    d, cfg = ctrl.data, ctrl.config
    rows, rhs = [d.Up], [u_ini.reshape(-1)]
    if cfg.lambda_y == math.inf:
        rows.append(d.Yp)
        rhs.append(y_ini.reshape(-1))
    boxes = [(d.Uf, ctrl.u_min, ctrl.u_max)]
    if output_bounds:
        boxes.append((d.Yf, ctrl.y_min, ctrl.y_max))
    for M, lo, hi in boxes:
        lo, hi = np.tile(lo, cfg.n), np.tile(hi, cfg.n)
        w = M @ g
        with np.errstate(invalid="ignore"):
            near = (w >= hi - 1e-7 * (1 + np.abs(hi))) | (w <= lo + 1e-7 * (1 + np.abs(lo)))
        rows.append(M[near])
        rhs.append(np.clip(w, lo, hi)[near])
    E, b = np.vstack(rows), np.concatenate(rhs)
    return g - np.linalg.lstsq(E, E @ g - b, rcond=None)[0]


def reference(ctrl, u_ini, y_ini, r, output_bounds=False, u_ref=None) -> Reference:
    """The oracle for a DeePC instance's configured problem (weights and bounds resolved)."""
    key = (id(ctrl), output_bounds)
    if key not in _CACHE or _CACHE[key][0] is not ctrl:
        _CACHE.clear()  # one controller at a time: tests build many
        _CACHE[key] = (ctrl, ReferenceProblem(
            ctrl.data, ctrl.config, ctrl.Q, ctrl.R, ctrl.u_min, ctrl.u_max,
            ctrl.y_min if output_bounds else None, ctrl.y_max if output_bounds else None,
        ))  # fmt: skip
    status, value, g, _, _ = _CACHE[key][1].solve(u_ini, y_ini, r, u_ref)
    if g is None:
        return Reference(math.inf, math.nan, status, math.inf, None, None, None)
    d, cfg = ctrl.data, ctrl.config
    g = _feasible(ctrl, np.asarray(g), u_ini, y_ini, output_bounds)
    u, y = (d.Uf @ g).reshape(cfg.n, -1), (d.Yf @ g).reshape(cfg.n, -1)
    sigma = (d.Yp @ g).reshape(cfg.t_ini, -1) - y_ini
    upper = ctrl.cost_of(u_ini, y_ini, r, g, u, y, sigma, u_ref)
    box = max(
        float((u - ctrl.u_max).max()), float((ctrl.u_min - u).max()), 0.0
    )  # what the correction could not remove
    if output_bounds:
        box = max(box, float((y - ctrl.y_max).max()), float((ctrl.y_min - y).max()))
    if box > 1e-9:
        upper = math.inf  # not a feasible point: no upper bound
    unc = 1e-9 * (1 + abs(value)) if status == cp.OPTIMAL else REDUCED_TOL * (1 + abs(value))
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        unc = math.inf
    return Reference(upper, value, status, unc, g, u, y)


def assert_matches_reference(ctrl, sol, call, rtol=1e-6, output_bounds=False, u_ref=None):
    """A certified solution is at most rtol (relative) above the oracle's feasible point and
    not below the oracle's optimum by more than Clarabel certifies; returns the Reference."""
    ref = reference(ctrl, *call, output_bounds=output_bounds, u_ref=u_ref)
    scale = max(1.0, abs(ref.value) if math.isfinite(ref.value) else abs(sol.cost))
    assert sol.cost <= ref.upper + rtol * scale, (sol.cost, ref.upper, ref.status)
    if math.isfinite(ref.uncertainty):
        assert sol.cost >= ref.value - ref.uncertainty - rtol * scale, (sol.cost, ref.value)
    return ref


def assert_feasible(ctrl, sol, u_ini, y_ini, atol=1e-7):
    """The plan is the data equations' trajectory of sol.g, inside the bounds."""
    d = ctrl.data
    scale = 1.0 + np.abs(u_ini).max()
    np.testing.assert_allclose(d.Up @ sol.g, u_ini.reshape(-1), atol=atol * scale)
    np.testing.assert_allclose(d.Uf @ sol.g, sol.u.reshape(-1), atol=atol * scale)
    np.testing.assert_allclose(
        d.Yf @ sol.g, sol.y.reshape(-1), atol=atol * (1 + np.abs(sol.y).max())
    )
    assert np.all(sol.u <= ctrl.u_max + 1e-12) and np.all(sol.u >= ctrl.u_min - 1e-12)


def random_lti_trajectory(seed, m=2, p=2, nx=4, T=90, noise=0.01):
    """(u, y, rng): a random stable LTI system driven by white noise, with output noise."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(nx, nx))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    B, C = rng.normal(size=(nx, m)), rng.normal(size=(p, nx))
    u = rng.normal(size=(T, m))
    x, y = np.zeros(nx), np.zeros((T, p))
    for k in range(T):
        y[k] = C @ x
        x = A @ x + B @ u[k]
    y += noise * rng.normal(size=y.shape)
    return u, y, rng


class Pulley:
    """The three-pulley system of Campi, Lecchini & Savaresi 2003 (PyDeePC's example plant):
    num [0.28261, 0.50666], den [1, -1.41833, 1.58939, -1.31608, 0.88642], dt 0.05 s."""

    NUM = (0.28261, 0.50666)
    DEN = (1.0, -1.41833, 1.58939, -1.31608, 0.88642)

    def __init__(self):
        a = np.asarray(self.DEN[1:])
        nx = a.size
        self.A = np.zeros((nx, nx))
        self.A[0] = -a
        self.A[1:, :-1] = np.eye(nx - 1)
        self.B = np.zeros(nx)
        self.B[0] = 1.0
        self.C = np.zeros(nx)  # y_k = 0.28261 u_{k-3} + 0.50666 u_{k-4}
        self.C[nx - len(self.NUM) :] = self.NUM
        self.x = np.zeros(nx)

    def output(self) -> float:
        return float(self.C @ self.x)

    def step(self, u: float) -> None:
        self.x = self.A @ self.x + self.B * float(u)


def two_link_closed_loop(ctrl, t_ini, n, steps, reset_each_step=False, break_at=None, offset=0.0):
    """Track the step (0.3, 0.5) on the linear two-link arm: (solutions, the (u_ini, y_ini,
    r) of every call). `break_at`: at that step the history restarts (other rows). `offset`:
    added to every output and to the target (data with outputs far from zero)."""
    from deepc_ros.sim.two_link import LinearTwoLink

    plant = LinearTwoLink(0.05)
    plant.reset()
    hu, hy = [np.zeros(2)] * t_ini, [np.full(2, offset)] * t_ini  # at rest: a true trajectory
    target = np.tile([0.3, 0.5], (n, 1)) + offset
    sols, calls = [], []
    for k in range(steps):
        if k == break_at:  # the rows no longer continue the last call's
            hu, hy = [np.zeros(2)] * t_ini, [np.full(2, 0.01 + offset)] * t_ini
        y_now = plant.output() + offset
        call = (np.array(hu[-t_ini:]), np.array(hy[-t_ini:]), target)
        if reset_each_step:
            ctrl.reset()
        sol = ctrl.solve(*call)
        sols.append(sol)
        calls.append(call)
        hu.append(sol.u[0])
        hy.append(y_now)
        plant.step(sol.u[0])
    return sols, calls


def optimum_on_active_set(qp, v):
    """(g, optimal) of a QuadraticQP's problem `v` with its last active set held: from the
    augmented KKT system in (g, w = Z_f g), so that the ~1e13-conditioned H is never formed,
    refined with long double residuals; optimal: the multipliers have the right signs (g is
    then the optimum). None on platforms without an extended long double."""
    import scipy.linalg as sl

    if np.finfo(np.longdouble).eps > 1e-18:
        return None
    Ld, act = np.longdouble, qp._active
    A = np.flatnonzero(act)
    c, rf, re = qp.c, qp.rf, qp.re
    n = c + rf
    K = np.zeros((n + rf + re + A.size,) * 2, dtype=Ld)
    K[:c, :c] = 2 * Ld(qp.rho_g) * np.eye(c)
    K[c:n, c:n] = qp.P
    E = K[n:, :n]
    E[:rf, :c], E[:rf, c:] = qp.Zf, -np.eye(rf)
    E[rf : rf + re, :c], E[rf + re :, :c] = qp.Ze, qp.C[A]
    K[:n, n:] = E.T
    bnd = np.where(act[A] > 0, qp.hi[A], qp.lo[A])
    rhs = np.concatenate([np.zeros(c), -v.q, np.zeros(rf), v.b0, bnd]).astype(Ld)
    lu = sl.lu_factor(K.astype(float))
    x = np.zeros(rhs.size, dtype=Ld)
    for _ in range(30):
        x += sl.lu_solve(lu, (rhs - K @ x).astype(float)).astype(Ld)
    return x[:c], bool(np.all(act[A] * x[n + rf + re :].astype(float) >= -1e-9))

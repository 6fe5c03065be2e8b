"""Independent CVXPY formulation of DESIGN.md section 4, solved by Clarabel (test oracle)."""

import math

import cvxpy as cp
import numpy as np


def solve_reference(
    data, cfg, Q, R, u_ini, y_ini, r, u_min, u_max, y_min=None, y_max=None, u_ref=None
):
    """Return (cost, u, y, g) of the section-4 problem written directly from the formula."""
    n, t, m, p = cfg.n, cfg.t_ini, data.m, data.p
    u_ref = np.zeros((n, m)) if u_ref is None else np.broadcast_to(u_ref, (n, m))
    g = cp.Variable(data.columns)
    u = cp.Variable((n, m))
    y = cp.Variable((n, p))
    cons = [
        data.Up @ g == u_ini.reshape(-1),
        data.Uf @ g == cp.vec(u, order="C"),
        data.Yf @ g == cp.vec(y, order="C"),
    ]
    cost = 0
    rate = cp.sum_squares if cfg.rate_norm == "l2" else cp.norm_inf
    if cfg.lambda_y == math.inf:
        cons.append(data.Yp @ g == y_ini.reshape(-1))
    else:
        sigma = cp.Variable(t * p)
        cons.append(data.Yp @ g == y_ini.reshape(-1) + sigma)
        norm = cp.sum_squares if cfg.sigma_norm == "l2" else cp.norm1
        cost += cfg.lambda_y * norm(sigma)
    for k in range(n):
        cost += cp.quad_form(y[k] - r[k], Q) + cp.quad_form(u[k] - u_ref[k], R)
        du = u[k] - (u_ini[-1] if k == 0 else u[k - 1])
        cost += cfg.lambda_u * rate(du)
        cons += [u[k] >= u_min, u[k] <= u_max]
        if y_min is not None:
            cons += [y[k] >= y_min]
        if y_max is not None:
            cons += [y[k] <= y_max]
    for k in range(n - 1):
        prev = y_ini[-1] if k == 0 else y[k - 1]
        d2 = y[k + 1] - 2 * y[k] + prev  # dt^2 a_k, scaled after the norm (Clarabel: accurate)
        cost += cfg.lambda_a * rate(d2) / cfg.dt ** (4 if cfg.rate_norm == "l2" else 2)
    cost += cfg.lambda_g * (cp.sum_squares(g) if cfg.g_norm == "l2" else cp.norm1(g))
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == cp.OPTIMAL, prob.status
    return float(prob.value), u.value, y.value, g.value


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


def solve_reference_of(ctrl, u_ini, y_ini, r, output_bounds=False, u_ref=None):
    """solve_reference with the weights and bounds a DeePC instance resolved from its config."""
    return solve_reference(
        ctrl.data, ctrl.config, ctrl.Q, ctrl.R, u_ini, y_ini, r, ctrl.u_min, ctrl.u_max,
        ctrl.y_min if output_bounds else None, ctrl.y_max if output_bounds else None, u_ref,
    )  # fmt: skip


def two_link_closed_loop(ctrl, t_ini, n, steps, reset_each_step=False, break_at=None):
    """Track the step (0.3, 0.5) on the linear two-link arm: (solutions, the (u_ini, y_ini,
    r) of every call). `break_at`: at that step the history restarts (other rows)."""
    from deepc_ros.sim.two_link import LinearTwoLink

    plant = LinearTwoLink(0.05)
    plant.reset()
    hu, hy = [np.zeros(2)] * t_ini, [np.zeros(2)] * t_ini  # at rest: a true trajectory
    target = np.tile([0.3, 0.5], (n, 1))
    sols, calls = [], []
    for k in range(steps):
        if k == break_at:  # the rows no longer continue the last call's
            hu, hy = [np.zeros(2)] * t_ini, [np.full(2, 0.01)] * t_ini
        y_now = plant.output()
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

"""Solve-time benchmark of exact DeePC (6.3) at the M545 sizes, in closed loop.

A small kinematic arm (velocity-controlled joints with a first-order lag, forward kinematics
to the shovel point x, z) provides the data and the plant. For each size the dense solver
runs a closed loop tracking a circle (warm start from step to step); every instance is
recorded and replayed, side by side, by the pipeline's OSQP setting (eps 1e-4 refined to
1e-5 inside a 45 ms deadline, ``SOLVER_SETTINGS``), by the straightforward OSQP formulation
(``solver="osqp"``) and by the thesis's toolchain, CVXPY with Parameters + OSQP. A
high-accuracy Clarabel solve of a subset of the instances gives the cost gaps.

``--problem quadratic`` (or ``both``, the default) also benchmarks the all-quadratic variant
(``sigma_norm``, ``g_norm`` and ``rate_norm`` 'l2' with the same lambdas: a changed problem,
DeePCConfig), which the dense solver hands to ``qp_quadratic``; its baselines solve that
same variant.

Run:  .venv/bin/python benchmarks/bench_solver.py [--steps N] [--sizes 4dof,2dof,p6]
      [--baseline-steps N] [--ref-every K] [--time-limit S] [--repeat R]
      [--problem thesis|quadratic|both]
Prints one table per size and problem; numbers are medians over --repeat runs.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np

from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.tools.pipeline import SOLVER_SETTINGS

DT = 0.05
PIPELINE_DEADLINE = 0.045  # s, the demo's solver deadline (of the 50 ms period)
#: The all-quadratic variant: every penalty squared (a changed problem, labelled as such).
QUADRATIC = dict(sigma_norm="l2", g_norm="l2", rate_norm="l2")
LINKS = (2.85, 1.5, 0.53)  # boom, dipper (+ telescope stroke), shovel [m] (DESIGN.md s. 7)


def forward_kinematics(q):
    """Shovel point (x, z) of boom, dipper, telescope stroke and shovel angle q (4,)."""
    a1 = q[0]
    a2 = a1 + q[1]
    a4 = a2 + q[3]
    x = LINKS[0] * math.cos(a1) + (LINKS[1] + q[2]) * math.cos(a2) + LINKS[2] * math.cos(a4)
    z = LINKS[0] * math.sin(a1) + (LINKS[1] + q[2]) * math.sin(a2) + LINKS[2] * math.sin(a4)
    return np.array([x, z])


class Arm:
    """Joint velocities follow the command through a first-order lag (tau); m active joints."""

    def __init__(self, m: int, p: int, tau: float = 0.3):
        self.m, self.p, self.tau = m, p, tau
        self.q = np.array([0.5, -0.6, 0.8, -0.5])
        self.v = np.zeros(4)

    def output(self):
        xz = forward_kinematics(self.q)
        return xz if self.p == 2 else np.concatenate([self.q, xz])

    def step(self, u):
        cmd = np.zeros(4)
        cmd[: self.m] = u
        self.q = self.q + DT * self.v
        self.v = self.v + DT / self.tau * (cmd - self.v)


def smooth_noise(T, m, rng, amp=0.3, cutoff=0.3):
    """Smooth persistently exciting input: white noise through a 2nd-order low-pass
    (corner `cutoff` x Nyquist), scaled to peak `amp`. Unlike a sum of a few sines it has
    no spectral gaps, so the Hankel matrix of any depth up to T/(m+1) has full row rank."""
    from scipy.signal import butter, lfilter

    b, a = butter(2, cutoff)
    w = rng.standard_normal((T + 200, m))
    u = lfilter(b, a, w, axis=0)[200:]
    return amp * u / np.abs(u).max(axis=0)


@dataclass
class Size:
    name: str
    m: int
    p: int
    t_ini: int
    n: int
    T: int


SIZES = {
    "4dof": Size("4-DOF (m=4, p=2)", 4, 2, 25, 25, 450),
    "2dof": Size("2-DOF (m=2, p=2)", 2, 2, 20, 20, 239),
    "p6": Size("4-DOF, p=6 (angles + x, z)", 4, 6, 25, 25, 450),
    "4dof300": Size("4-DOF, T=300 (hr_y = 2.5)", 4, 2, 25, 25, 300),
}


def config_for(sz: Size, **kw) -> DeePCConfig:
    """The issue's weights: Q = 1000 I on x, z (1 on angles), R = I, lambdas, |u| <= 0.5."""
    Q = np.full(sz.p, 1000.0) if sz.p == 2 else np.r_[np.ones(sz.p - 2), 1000.0, 1000.0]
    args = dict(
        t_ini=sz.t_ini,
        n=sz.n,
        dt=DT,
        Q=Q,
        R=1.0,
        lambda_g=100.0,
        lambda_y=1e5,
        lambda_u=10.0,
        lambda_a=10.0,
        u_min=-0.5,
        u_max=0.5,
    )
    args.update(kw)
    return DeePCConfig(**args)


def make_data(sz: Size, seed: int, noise: float):
    rng = np.random.default_rng(seed)
    arm = Arm(sz.m, sz.p)
    u = smooth_noise(sz.T, sz.m, rng)
    y = np.zeros((sz.T, sz.p))
    for k in range(sz.T):
        y[k] = arm.output()
        arm.step(u[k])
    y += noise * rng.standard_normal(y.shape)
    return HankelData.from_trajectories(u, y, sz.t_ini, sz.n, dt=DT), rng


def circle_reference(sz: Size, center, radius, period, k0):
    """Horizon of the circle reference from step k0 (rows: x, z; angles 0 when p = 6)."""
    k = np.arange(k0, k0 + sz.n)
    ph = 2 * np.pi * k * DT / period
    xz = center + radius * np.c_[np.cos(ph), np.sin(ph)]
    return xz if sz.p == 2 else np.hstack([np.zeros((sz.n, sz.p - 2)), xz])


def closed_loop(sz: Size, data: HankelData, steps: int, rng, noise: float, **cfg_kw):
    """Run the dense solver in closed loop; return per-step records and the instances."""
    ctrl = DeePC(data, config_for(sz, **cfg_kw))
    arm = Arm(sz.m, sz.p)
    hist_u, hist_y = [], []
    for _ in range(sz.t_ini):  # settle with small inputs to fill the past
        u0 = 0.05 * rng.standard_normal(sz.m)
        hist_y.append(arm.output() + noise * rng.standard_normal(sz.p))
        hist_u.append(u0)
        arm.step(u0)
    center = forward_kinematics(arm.q) + np.array([-0.3, 0.0])
    recs, inst = [], []
    for k in range(steps):
        u_ini, y_ini = np.array(hist_u[-sz.t_ini :]), np.array(hist_y[-sz.t_ini :])
        r = circle_reference(sz, center, 0.3, 10.0, k)
        sol = ctrl.solve(u_ini, y_ini, r)
        recs.append((sol.solve_time, sol.status, sol.iterations, sol.cost, sol.info))
        inst.append((u_ini, y_ini, r))
        u0 = sol.u[0] if sol.ok else np.zeros(sz.m)
        hist_y.append(arm.output() + noise * rng.standard_normal(sz.p))
        hist_u.append(u0)
        arm.step(u0)
    return recs, inst, ctrl


def replay(ctrl: DeePC, inst):
    out = []
    for u_ini, y_ini, r in inst:
        sol = ctrl.solve(u_ini, y_ini, r)
        out.append((sol.solve_time, sol.status, sol.iterations, sol.cost, sol.info))
    return out


class CvxpyBaseline:
    """The same problem (DESIGN.md s. 4) in CVXPY with Parameters, solved by OSQP."""

    def __init__(self, data: HankelData, cfg: DeePCConfig, Q, R, u_min, u_max):
        import cvxpy as cp

        n, t, m, p = cfg.n, cfg.t_ini, data.m, data.p
        self.cp = cp
        self.u_ini, self.y_ini = cp.Parameter(t * m), cp.Parameter(t * p)
        self.r = cp.Parameter(n * p)
        self.u_last, self.y_last = cp.Parameter(m), cp.Parameter(p)
        g, u, y, sig = (
            cp.Variable(data.columns),
            cp.Variable(n * m),
            cp.Variable(n * p),
            cp.Variable(t * p),
        )
        cons = [
            data.Up @ g == self.u_ini,
            data.Yp @ g == self.y_ini + sig,
            data.Uf @ g == u,
            data.Yf @ g == y,
            u >= np.tile(u_min, n),
            u <= np.tile(u_max, n),
        ]
        U, Y = cp.reshape(u, (n, m), order="C"), cp.reshape(y, (n, p), order="C")
        Rf = cp.reshape(self.r, (n, p), order="C")
        cost = cp.sum_squares((Y - Rf) @ np.linalg.cholesky(Q)) + cp.sum_squares(
            U @ np.linalg.cholesky(R + 1e-12 * np.eye(m))
        )
        du = cp.vstack([cp.reshape(U[0] - self.u_last, (1, m), order="C"), U[1:] - U[:-1]])
        yy = cp.vstack([cp.reshape(self.y_last, (1, p), order="C"), Y])
        acc = (yy[2:] - 2 * yy[1:-1] + yy[:-2]) / cfg.dt**2
        if cfg.rate_norm == "l2":
            cost += cfg.lambda_u * cp.sum_squares(du) + cfg.lambda_a * cp.sum_squares(acc)
        else:
            cost += cfg.lambda_u * cp.sum(cp.max(cp.abs(du), axis=1))
            cost += cfg.lambda_a * cp.sum(cp.max(cp.abs(acc), axis=1))
        sq = cp.sum_squares
        cost += cfg.lambda_g * (sq(g) if cfg.g_norm == "l2" else cp.norm1(g))
        cost += cfg.lambda_y * (sq(sig) if cfg.sigma_norm == "l2" else cp.norm1(sig))
        self.prob = cp.Problem(cp.Minimize(cost), cons)
        self.g, self.u, self.y, self.sig = g, u, y, sig

    def solve(self, u_ini, y_ini, r):
        self.u_ini.value, self.y_ini.value = u_ini.reshape(-1), y_ini.reshape(-1)
        self.r.value, self.u_last.value, self.y_last.value = r.reshape(-1), u_ini[-1], y_ini[-1]
        t0 = time.perf_counter()
        try:
            self.prob.solve(solver=self.cp.OSQP, warm_start=True)
            status = self.prob.status
        except self.cp.error.SolverError:
            status = "failed"
        return time.perf_counter() - t0, status, self.g.value


def clarabel_reference(data, cfg, ctrl, u_ini, y_ini, r):
    """High-accuracy optimum of the same instance (independent CVXPY + Clarabel)."""
    import cvxpy as cp

    sys.path.insert(0, "test")
    from deepc_reference import solve_reference

    try:
        return solve_reference(data, cfg, ctrl.Q, ctrl.R, u_ini, y_ini, r, ctrl.u_min, ctrl.u_max)[
            0
        ]
    except (AssertionError, cp.error.SolverError):
        return math.nan


def stats(times):
    t = np.asarray(times) * 1e3
    if t.size == 0:  # a baseline that was not run (--baseline-steps 0)
        return math.nan, math.nan, math.nan
    return float(np.median(t)), float(np.percentile(t, 99)), float(t.max())


def status_counts(recs):
    out = {}
    for r in recs:
        out[r[1]] = out.get(r[1], 0) + 1
    return ", ".join(f"{k} {v}" for k, v in sorted(out.items()))


def run_size(key, args, quadratic=False):
    sz = SIZES[key]
    data, rng = make_data(sz, args.seed, args.noise)
    variant = dict(QUADRATIC) if quadratic else {}
    print(
        f"\n## {sz.name}: T_ini = N = {sz.t_ini}, T = {sz.T}, c = {data.columns} columns, "
        f"hr_y = {data.hr_y:.2f}, noise {args.noise}"
        + (
            " -- ALL-QUADRATIC VARIANT (sigma, g, rates squared: a changed problem)"
            if quadratic
            else " -- problem (6.3)"
        )
    )
    dense_runs = []
    for _ in range(args.repeat):
        recs, inst, ctrl = closed_loop(
            sz,
            data,
            args.steps,
            np.random.default_rng(args.seed + 1),
            args.noise,
            time_limit=args.time_limit,
            **variant,
        )
        dense_runs.append(recs)
    recs = dense_runs[0]
    med = np.median(
        [[stats([r[0] for r in rr])[i] for i in range(3)] for rr in dense_runs], axis=0
    )
    iters = np.array([r[2] for r in recs])
    faces = np.array([r[4].get("face_solves", 0) for r in recs])
    # straightforward OSQP and CVXPY + OSQP on the same instances
    nb = min(args.baseline_steps, len(inst))
    osqp_ctrl = DeePC(
        data,
        config_for(sz, solver="osqp", eps_abs=1e-5, eps_rel=1e-5, max_iter=4000, **variant),
    )
    osqp_recs = replay(osqp_ctrl, inst[:nb])
    # what the pipeline runs inside the 45 ms deadline, on every instance (warm-started chain)
    pipe_ctrl = DeePC(
        data, config_for(sz, **SOLVER_SETTINGS, time_limit=PIPELINE_DEADLINE, **variant)
    )
    pipe_recs = replay(pipe_ctrl, inst)
    cfg = ctrl.config
    base = CvxpyBaseline(data, cfg, ctrl.Q, ctrl.R, ctrl.u_min, ctrl.u_max)
    base_recs = []
    for u_ini, y_ini, r in inst[:nb]:
        dt_, st, g = base.solve(u_ini, y_ini, r)
        cost = math.inf
        if g is not None:
            cost = ctrl.cost_of(
                u_ini,
                y_ini,
                r,
                g,
                np.clip(data.Uf @ g, -0.5, 0.5),
                data.Yf @ g,
                data.Yp @ g - y_ini.reshape(-1),
            )
        base_recs.append((dt_, st, 0, cost, {}))
    # cost gaps against Clarabel on every ref_every-th instance
    idx = list(range(0, len(inst), args.ref_every))
    ref = {}
    for i in idx:
        ref[i] = clarabel_reference(data, cfg, ctrl, *inst[i])

    def gaps(rr):
        """'median / max' relative cost gap on the instances with a Clarabel reference."""
        out = [
            (rr[i][3] - ref[i]) / max(1.0, abs(ref[i]))
            for i in idx
            if i < len(rr) and math.isfinite(ref[i])
        ]
        return f"{np.median(out):.1e} / {np.max(out):.1e}" if out else "no reference"

    print(
        "| solver | steps | median ms | p99 ms | max ms | iterations (median/max) | statuses "
        "| cost gap vs Clarabel (median / max) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    gd = gaps(recs)
    print(
        f"| dense (ours) | {len(recs)} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.2f} | "
        f"IPM {int(np.median(iters - faces))}/{int((iters - faces).max())}, "
        f"faces {int(np.median(faces))}/{int(faces.max())} | {status_counts(recs)} | "
        f"{gd} |"
    )
    for name, rr in (
        ("OSQP 1e-4 refined to 1e-5 in 45 ms (pipeline)", pipe_recs),
        ("OSQP straightforward (eps 1e-5)", osqp_recs),
        ("CVXPY + OSQP (Parameters)", base_recs),
    ):
        s = stats([r[0] for r in rr])
        it = np.array([r[2] for r in rr])
        g_ = gaps(rr)
        print(
            f"| {name} | {len(rr)} | {s[0]:.2f} | {s[1]:.2f} | {s[2]:.2f} | "
            f"{int(np.median(it))}/{int(it.max())} | {status_counts(rr)} | "
            f"{g_} |"
        )
    speed = stats([r[0] for r in base_recs])[0] / stats([r[0] for r in recs[:nb]])[0]
    certified = sum(1 for r in recs if math.isfinite(r[4].get("gap", math.inf)))
    quad = sum(1 for r in recs if r[4].get("quadratic") == "solved")
    n_ref = sum(math.isfinite(v) for v in ref.values())
    print(
        f"\ncertified by the active-set polish: {certified}/{len(recs)} steps"
        + (f" (by qp_quadratic: {quad})" if quadratic else "")
        + "; speed-up vs "
        f"CVXPY+OSQP on the same {nb} instances: {speed:.0f}x (medians); Clarabel "
        f"references: {n_ref}/{len(idx)}; pipeline OSQP: one refactorization "
        f"{pipe_ctrl.refactor_time * 1e3:.1f} ms, adaptive rho "
        f"{'on' if pipe_ctrl.adaptive_rho else 'off (above RHO_UPDATE_SHARE of the deadline)'}"
    )
    return dict(size=key, median=med[0], p99=med[1], speedup=speed)


PROBLEMS = {"thesis": (False,), "quadratic": (True,), "both": (False, True)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200, help="closed-loop steps per size")
    ap.add_argument("--sizes", default="4dof,2dof,p6")
    ap.add_argument(
        "--baseline-steps",
        type=int,
        default=30,
        help="instances replayed by the OSQP and CVXPY baselines",
    )
    ap.add_argument("--ref-every", type=int, default=10, help="Clarabel reference every K steps")
    ap.add_argument("--time-limit", type=float, default=None, help="DeePCConfig.time_limit [s]")
    ap.add_argument("--repeat", type=int, default=1, help="closed-loop repetitions (medians)")
    ap.add_argument("--noise", type=float, default=1e-3, help="output noise std in the data")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--problem",
        choices=sorted(PROBLEMS),
        default="both",
        help="(6.3) itself, the all-quadratic variant (a changed problem), or both",
    )
    args = ap.parse_args(argv)
    # CVXPY reports every inaccurate OSQP/Clarabel solve; the tables count them instead
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    keys = [k.strip() for k in args.sizes.split(",") if k.strip()]
    bad = [k for k in keys if k not in SIZES]
    if bad:
        print(
            f"bench_solver: unknown size {bad[0]!r} (choose from {', '.join(SIZES)})",
            file=sys.stderr,
        )
        return 2
    for k in keys:
        for quadratic in PROBLEMS[args.problem]:
            run_size(k, args, quadratic=quadratic)
    return 0


if __name__ == "__main__":
    sys.exit(main())

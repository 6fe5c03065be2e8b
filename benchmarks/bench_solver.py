"""Solve-time and accuracy of the DeePC back-ends over a family of instances, in closed loop.

Members (``--members``): random LTI plants (m 1-4, p 1-6, orders 2-50, input delays 0-12
steps, noise 0-1e-2, data lengths for hr_y 1.5-4, weights over decades; member 0 is the
issue-22 delayed plant: m 4, delays 9-11, order 48, the thesis M545 weights) at the M545 sizes
T_ini = N = 25, Q 1000 I, lambda_g 100, lambda_y 1e5, lambda_u = lambda_a = 10, |u| <= 0.5,
plus 'm545_2dof' / 'm545_4dof' (the simulator with Hankel data from the sample bags).
Each member runs a closed loop with
the exact back-end of the problem (``--solver``); its instances are replayed, in the same
run, through CVXPY + OSQP and CVXPY + Clarabel (Parameters, warm start), and the cost gap of
each to the best certified cost is reported. Times are per solve, in ms.

Run:  .venv/bin/python benchmarks/bench_solver.py [--members 0,1,...|lti:K|arm|m545_2dof]
      [--steps S] [--baseline-steps B] [--problem thesis|quadratic] [--solver NAME]
      [--blas-threads K] [--osqp-eps E] [--refine-eps E] [--time-limit S] [--seed K]
      [--accuracy K]
Prints one Markdown table, one row per member, and a summary line (docs/solver.md).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData

DT = 0.05
M545_WEIGHTS = dict(lambda_g=100.0, lambda_y=1e5, lambda_u=10.0, lambda_a=10.0)
UB = 0.5
MAX_COLUMNS = 450  # larger members are capped here (CVXPY's canonicalization dominates)


# ---------------------------------------------------------------------- plants
class LTIPlant:
    """x+ = A x + B u_delayed, y = C x (+ noise): per-input delays of d_i steps."""

    def __init__(self, A, B, C, delays, noise, rng):
        self.A, self.B, self.C = A, B, C
        self.delays = np.asarray(delays, int)
        self.noise, self.rng = noise, rng
        self.reset()

    def reset(self):
        self.x = np.zeros(self.A.shape[0])
        self.buf = np.zeros((int(self.delays.max()) + 1, self.B.shape[1]))

    def output(self):
        return self.C @ self.x + self.noise * self.rng.standard_normal(self.C.shape[0])

    def step(self, u):
        self.buf = np.roll(self.buf, 1, axis=0)
        self.buf[0] = u
        ud = self.buf[self.delays, np.arange(self.B.shape[1])]
        self.x = self.A @ self.x + self.B @ ud


def random_lti(rng, m, p, order):
    """A stable, lightly damped plant: complex pole pairs at radius 0.85-0.99."""
    nx = order
    A = np.zeros((nx, nx))
    i = 0
    while i < nx:
        r, th = rng.uniform(0.85, 0.99), rng.uniform(0.02, 1.0)
        if i + 1 < nx:
            A[i : i + 2, i : i + 2] = r * np.array(
                [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
            )
            i += 2
        else:
            A[i, i] = r
            i += 1
    T = np.linalg.qr(rng.standard_normal((nx, nx)))[0]
    A = T @ A @ T.T
    B = rng.standard_normal((nx, m)) / np.sqrt(nx)
    C = rng.standard_normal((p, nx))
    # unit DC gain scale per output
    G = C @ np.linalg.solve(np.eye(nx) - A, B)
    C = C / max(1e-3, np.abs(G).max())
    return A, B, C


@dataclass
class Member:
    name: str
    data: HankelData
    plant: object  # .reset(), .output() -> (p,), .step(u)
    cfg: dict
    reference: object  # k -> (n, p)
    desc: str = ""
    extra: dict = field(default_factory=dict)


def excitation(rng, T, m):
    """Smooth, persistently exciting inputs inside the box (filtered noise)."""
    from scipy.signal import butter, lfilter

    b, a = butter(2, 0.4)
    w = lfilter(b, a, rng.standard_normal((T + 100, m)), axis=0)[100:]
    return UB * 0.9 * w / np.abs(w).max(axis=0)


def lti_member(k: int, seed: int, t_ini=25, n=25) -> Member:
    rng = np.random.default_rng(1000 * seed + k)
    if k == 0:  # the issue-22 delayed plant
        m, p, order, delays, noise, hr = 4, 2, 48, [9, 10, 11, 10], 1e-3, 4.5 / 2
        w = dict(Q=1000.0, R=1.0, **M545_WEIGHTS)
    else:
        m, p = int(rng.integers(1, 5)), int(rng.integers(1, 7))
        order = int(rng.integers(2, 51))
        delays = rng.integers(0, 13, size=m)
        noise = float(rng.choice([0.0, 1e-4, 1e-3, 1e-2]))
        hr = float(rng.uniform(1.5, 4.0))
        w = dict(
            Q=10 ** rng.uniform(0, 3),
            R=10 ** rng.uniform(-2, 1),
            lambda_g=10 ** rng.uniform(0, 3),
            lambda_y=10 ** rng.uniform(2, 6),
            lambda_u=10 ** rng.uniform(-1, 2),
            lambda_a=10 ** rng.uniform(-1, 2),
        )
    L = t_ini + n
    c = min(MAX_COLUMNS, int(round(hr * p * L)))
    T = c + L - 1
    A, B, C = random_lti(rng, m, p, order)
    plant = LTIPlant(A, B, C, delays, noise, rng)
    u = excitation(rng, T, m)
    y = np.zeros((T, p))
    for i in range(T):
        y[i] = plant.output()
        plant.step(u[i])
    data = HankelData.from_trajectories(u, y, t_ini, n, dt=DT)
    amp = 0.5 * np.abs(y).max(axis=0)
    phase = rng.uniform(0, 2 * np.pi, size=p)

    def ref(j):
        t = (j + np.arange(n)) * DT
        return amp * np.sin(2 * np.pi * t[:, None] / 8.0 + phase)

    plant.reset()
    desc = (
        f"m {m} p {p} order {order} delays {min(delays)}-{max(delays)} noise {noise:g} "
        f"c {data.columns} hr_y {data.hr_y:.1f}"
    )
    cfg = dict(t_ini=t_ini, n=n, dt=DT, u_min=-UB, u_max=UB, **w)
    return Member(f"lti{k}", data, plant, cfg, ref, desc)


class M545Plant:
    """The simulator's joint-velocity loop, active joints only, output the shovel x, z."""

    def __init__(self, dof):
        from deepc_ros.sim.m545 import M545Sim

        self.dof = dof
        self.sim = M545Sim(params={"dof": dof}, seed=0)
        self.reset()

    def reset(self):
        self.meas = self.sim.reset()

    def output(self):
        return np.array(self.meas.shovel_xz, dtype=float)

    def step(self, u):
        cmd = np.zeros(4)
        cmd[: self.dof] = u
        self.meas = self.sim.step(cmd)


def m545_member(dof: int, t_ini: int, n: int, columns: int) -> Member:
    """Hankel data from the sample bag (the first `columns` columns of its window)."""
    from deepc_ros.bagio import read_bags
    from deepc_ros.core.artifact import BuildConfig, build

    joints = ("boom", "dipper", "telescope", "shovel")[:dof]
    bag = f"bags/m545_{dof}dof"
    cfg = BuildConfig(t_ini=t_ini, n=n, inputs=joints, windows=(":",))
    full = build(read_bags([bag]), [bag], cfg)
    s = slice(0, min(columns, full.columns))
    data = HankelData(
        full.Up[:, s], full.Yp[:, s], full.Uf[:, s], full.Yf[:, s], t_ini, n, full.dt,
        full.input_names, full.output_names, (s.stop + t_ini + n - 1,),
    )  # fmt: skip
    plant = M545Plant(dof)
    center, radius = np.array([5.5, 0.5]), 0.3

    def ref(j):
        t = (j + 1 + np.arange(n)) * DT
        ph = 2 * np.pi * t / 10.0
        return center + radius * np.c_[np.cos(ph), np.sin(ph)]

    cfg = dict(t_ini=t_ini, n=n, dt=DT, Q=1000.0, R=1.0, u_min=-UB, u_max=UB, **M545_WEIGHTS)
    desc = f"M545 {dof}-DOF sim, bag data c {data.columns} hr_y {data.hr_y:.1f}"
    return Member(f"m545_{dof}dof", data, plant, cfg, ref, desc)


# ---------------------------------------------------------------------- baselines
class CvxpyBaseline:
    """The same problem (docs/design.md section 5, or the quadratic one) in CVXPY."""

    def __init__(self, ctrl: DeePC, solver: str):
        import cvxpy as cp

        data, cfg = ctrl.data, ctrl.config
        n, t, m, p = cfg.n, cfg.t_ini, data.m, data.p
        quad = cfg.problem == "quadratic"
        self.cp, self.solver = cp, solver
        self.u_ini, self.y_ini = cp.Parameter(t * m), cp.Parameter(t * p)
        self.r = cp.Parameter(n * p)
        self.u_last, self.y_last = cp.Parameter(m), cp.Parameter(p)
        g, u, y = cp.Variable(data.columns), cp.Variable(n * m), cp.Variable(n * p)
        sig = cp.Variable(t * p)
        cons = [
            data.Up @ g == self.u_ini,
            data.Yp @ g == self.y_ini + sig,
            data.Uf @ g == u,
            data.Yf @ g == y,
            u >= np.tile(ctrl.u_min, n),
            u <= np.tile(ctrl.u_max, n),
        ]
        U, Y = cp.reshape(u, (n, m), order="C"), cp.reshape(y, (n, p), order="C")
        Rf = cp.reshape(self.r, (n, p), order="C")
        cost = cp.sum_squares((Y - Rf) @ np.linalg.cholesky(ctrl.Q)) + cp.sum_squares(
            U @ np.linalg.cholesky(ctrl.R + 1e-12 * np.eye(m))
        )
        du = cp.vstack([cp.reshape(U[0] - self.u_last, (1, m), order="C"), U[1:] - U[:-1]])
        yy = cp.vstack([cp.reshape(self.y_last, (1, p), order="C"), Y])
        acc = (yy[2:] - 2 * yy[1:-1] + yy[:-2]) / cfg.dt**2
        sq = cp.sum_squares
        if quad:
            cost += cfg.lambda_u * sq(du) + cfg.lambda_a * sq(acc)
            cost += cfg.lambda_g * sq(g) + cfg.lambda_y * sq(sig)
        else:
            cost += cfg.lambda_u * cp.sum(cp.max(cp.abs(du), axis=1))
            cost += cfg.lambda_a * cp.sum(cp.max(cp.abs(acc), axis=1))
            cost += cfg.lambda_g * cp.norm1(g) + cfg.lambda_y * cp.norm1(sig)
        self.prob = cp.Problem(cp.Minimize(cost), cons)
        self.g = g

    def solve(self, u_ini, y_ini, r):
        self.u_ini.value, self.y_ini.value = u_ini.reshape(-1), y_ini.reshape(-1)
        self.r.value, self.u_last.value, self.y_last.value = r.reshape(-1), u_ini[-1], y_ini[-1]
        t0 = time.perf_counter()
        try:
            self.prob.solve(solver=getattr(self.cp, self.solver), warm_start=True)
            status = self.prob.status
        except self.cp.error.SolverError:
            status = "failed"
        return time.perf_counter() - t0, status, self.g.value


def cost_at(ctrl, inst, g):
    """The problem's cost at a baseline's g made exactly feasible (test/deepc_reference:
    least-norm correction onto the equality rows and the bounds it touches), so an
    infeasible point cannot look better than the optimum; inf if it stays infeasible."""
    import os

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "test"))
    from deepc_reference import _feasible

    if g is None:
        return math.inf
    u_ini, y_ini, r = inst
    d, n = ctrl.data, ctrl.config.n
    g = _feasible(ctrl, np.asarray(g, dtype=float), u_ini, y_ini, False)
    u = d.Uf @ g
    if np.any(u > np.tile(ctrl.u_max, n) + 1e-9) or np.any(u < np.tile(ctrl.u_min, n) - 1e-9):
        return math.inf
    return ctrl.cost_of(u_ini, y_ini, r, g, u, d.Yf @ g, d.Yp @ g - y_ini.reshape(-1))


# ---------------------------------------------------------------------- runs
def closed_loop(member: Member, cfg: DeePCConfig, steps: int):
    """Drive the member's plant with DeePC; (records, instances, controller)."""
    ctrl = DeePC(member.data, cfg)
    plant = member.plant
    plant.reset()
    t, m = cfg.t_ini, member.data.m
    hu, hy = [], []
    for _ in range(t):
        hy.append(plant.output())
        hu.append(np.zeros(m))
        plant.step(np.zeros(m))
    recs, inst = [], []
    for k in range(steps):
        call = (np.array(hu[-t:]), np.array(hy[-t:]), member.reference(k))
        c0 = time.thread_time()
        sol = ctrl.solve(*call)
        sol.info["cpu_time"] = time.thread_time() - c0  # this thread's CPU: no preemption
        recs.append(sol)
        inst.append(call)
        u0 = sol.u[0] if sol.ok else np.zeros(m)
        hy.append(plant.output())
        hu.append(u0)
        plant.step(u0)
    return recs, inst, ctrl


def optimum_on_active_set(qp, v):
    """test/deepc_reference.optimum_on_active_set (the extended-precision optimum on qp's
    active set)."""
    import os

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "test"))
    from deepc_reference import optimum_on_active_set as reference

    return reference(qp, v)


def plan_error_of(ctrl, call, sol) -> float:
    """Distance of a quadratic back-end's plan `sol` for `call` to the extended-precision
    optimum on the active set it ended with: nan when the call was not solved by the
    active-set method (or no long double), inf when that active set is not optimal."""
    qp = getattr(ctrl.backend, "main", {}).get("fast")
    if qp is None or sol.info.get("quadratic") != "solved":
        return math.nan
    u_ini, y_ini, r, u_ref = ctrl._check_inputs(*call)
    out = optimum_on_active_set(qp, ctrl.backend.vectors(u_ini, y_ini, r, None, u_ref))
    if out is None:
        return math.nan
    if not out[1]:
        return math.inf
    u = (ctrl.data.Uf.astype(np.longdouble) @ out[0]).astype(float).reshape(sol.u.shape)
    return float(np.abs(np.clip(u, ctrl.u_min, ctrl.u_max) - sol.u).max())


def plan_error(member: Member, cfg: DeePCConfig, inst, every: int) -> float:
    """The largest `plan_error_of` over every `every`-th call of a replay of the loop."""
    ctrl = DeePC(member.data, cfg)
    errs = [math.nan]
    for k, call in enumerate(inst):
        sol = ctrl.solve(*call)
        if k % every == 0:
            errs.append(plan_error_of(ctrl, call, sol))
    return float(np.nanmax(errs)) if np.isfinite(errs).any() else math.nan


def pct(times, q):
    t = np.asarray(times) * 1e3
    return float(np.percentile(t, q)) if t.size else math.nan


def counts(statuses):
    out = {}
    for s in statuses:
        out[s] = out.get(s, 0) + 1
    return " ".join(f"{k} {v}" for k, v in sorted(out.items()))


def run_member(member: Member, args) -> dict:
    kw = dict(member.cfg, problem=args.problem, solver=args.solver)
    kw.update(blas_threads=args.blas_threads, time_limit=args.time_limit)
    if args.solver == "osqp":
        kw.update(eps_abs=args.osqp_eps, eps_rel=args.osqp_eps, refine_eps=args.refine_eps)
    cfg = DeePCConfig(**kw)
    recs, inst, ctrl = closed_loop(member, cfg, args.steps)
    times = [s.solve_time for s in recs[args.warmup :]]
    cpu = [s.info["cpu_time"] for s in recs[args.warmup :]]
    nb = min(args.baseline_steps, len(inst))
    base = {}
    for solver in ("OSQP", "CLARABEL") if nb else ():
        b = CvxpyBaseline(ctrl, solver)
        rr = [b.solve(*x) for x in inst[:nb]]
        base[solver] = dict(
            t=[x[0] for x in rr],
            st=[x[1] for x in rr],
            cost=[cost_at(ctrl, inst[i], rr[i][2]) for i in range(nb)],
        )
    # the best certified cost of each replayed instance: gaps are relative to it
    best = [min([recs[i].cost] + [base[s]["cost"][i] for s in base]) for i in range(nb)]

    def gap(costs):
        g = [(c - b) / max(1.0, abs(b)) for c, b in zip(costs, best, strict=False)]
        return max(g) if g else math.nan

    row = dict(
        name=member.name,
        desc=member.desc,
        med=pct(times, 50),
        p99=pct(times, 99),
        cpu_p99=pct(cpu, 99),
        err=plan_error(member, cfg, inst, args.accuracy) if args.accuracy else math.nan,
        max=pct(times, 100),
        statuses=counts(s.status for s in recs),
        gap=gap([s.cost for s in recs[:nb]]),
        iters=int(np.median([s.iterations for s in recs])),
        faces=int(max(s.info.get("face_solves", 0) for s in recs)),
        routes=counts(s.info.get("route", "-") for s in recs),
    )
    for s, b in base.items():
        row[f"{s}_med"] = pct(b["t"], 50)
        row[f"{s}_max"] = pct(b["t"], 100)
        row[f"{s}_st"] = counts(b["st"])
        row[f"{s}_gap"] = gap(b["cost"])
    # same-instance ratios: the baseline's median over ours on the replayed instances
    ours = [s.solve_time for s in recs[:nb]]
    if nb:
        row["x_osqp"] = np.median(base["OSQP"]["t"]) / np.median(ours)
        row["worst_x_osqp"] = (
            min(base["OSQP"]["t"][i] / recs[i].solve_time for i in range(args.warmup, nb))
            if nb > args.warmup
            else math.nan
        )
    return row


def members(spec: str, seed: int):
    out = []
    for part in spec.split(","):
        part = part.strip()
        if part.startswith("lti:"):
            out += [lti_member(k, seed) for k in range(int(part[4:]))]
        elif part.isdigit():
            out.append(lti_member(int(part), seed))
        elif part == "m545_2dof":
            out.append(m545_member(2, 10, 20, 150))
        elif part == "m545_4dof":
            out.append(m545_member(4, 25, 25, 400))
        elif part:
            raise SystemExit(f"bench_solver: unknown member {part!r}")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", default="lti:8,m545_2dof,m545_4dof")
    ap.add_argument("--steps", type=int, default=40, help="closed-loop steps per member")
    ap.add_argument("--warmup", type=int, default=1, help="first steps left out of the times")
    ap.add_argument("--baseline-steps", type=int, default=10)
    ap.add_argument("--problem", choices=("thesis", "quadratic"), default="thesis")
    ap.add_argument("--solver", default="auto")
    ap.add_argument("--blas-threads", type=int, default=1)
    ap.add_argument("--osqp-eps", type=float, default=1e-6)
    ap.add_argument("--refine-eps", type=float, default=0.0)
    ap.add_argument("--time-limit", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--accuracy",
        type=int,
        default=0,
        help="quadratic back-end: plan error vs extended precision on every K-th step (0: off)",
    )
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    print(
        f"problem {args.problem}, solver {args.solver}, blas_threads {args.blas_threads}, "
        f"steps {args.steps} (first {args.warmup} not timed), baselines on {args.baseline_steps}"
    )
    print(
        "| member | instance | ours median / p99 / max ms | CPU p99 ms | statuses | routes "
        "| IPM it (med) | faces (max) | gap ours | plan error | CVXPY+OSQP med / max ms "
        "| its statuses | gap | CVXPY+Clarabel med ms | gap | x OSQP (median, worst step) |"
    )
    print("|" + "---|" * 16)
    rows = []
    for mem in members(args.members, args.seed):
        row = run_member(mem, args)
        rows.append(row)
        print(
            f"| {row['name']} | {row['desc']} | {row['med']:.1f} / {row['p99']:.1f} / "
            f"{row['max']:.1f} | {row['cpu_p99']:.1f} | {row['statuses']} | {row['routes']} | "
            f"{row['iters']} | {row['faces']} | {row['gap']:.1e} | {row['err']:.1e} | "
            f"{row.get('OSQP_med', math.nan):.1f} / {row.get('OSQP_max', math.nan):.1f} | "
            f"{row.get('OSQP_st', '-')} | {row.get('OSQP_gap', math.nan):.1e} | "
            f"{row.get('CLARABEL_med', math.nan):.1f} | {row.get('CLARABEL_gap', math.nan):.1e} "
            f"| {row.get('x_osqp', math.nan):.2f}, {row.get('worst_x_osqp', math.nan):.2f} |",
            flush=True,
        )
    if rows:
        worst = max(rows, key=lambda r: r["p99"])
        xs = [r["x_osqp"] for r in rows if "x_osqp" in r]
        print(
            f"\nmedian of member medians {np.median([r['med'] for r in rows]):.1f} ms; worst p99 "
            f"{worst['p99']:.1f} ms ({worst['name']}); speed-up vs CVXPY+OSQP: median "
            f"{np.median(xs) if xs else math.nan:.2f}x, lowest member "
            f"{min(xs) if xs else math.nan:.2f}x, lowest single step "
            f"{min(r.get('worst_x_osqp', math.nan) for r in rows):.2f}x"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

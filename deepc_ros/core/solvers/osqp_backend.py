"""OSQP on the straightforward sparse formulation, with its answer certified afterwards.

Variables g, u, y, sigma and, for (6.3), epigraph variables t_g >= |g|, t_s >= |sigma|,
s_k >= ||du_k||_inf, e_k >= ||a_k||_inf (a-rows scaled by dt^2); the quadratic problem puts
its squares into P instead. Built once; a call updates q, l, u and warm-starts from the
previous solution shifted by one step. ``refine_eps`` is an anytime second stage to a tight
tolerance in the time left. OSQP's own 'solved' only says its (absolute + relative) eps was
met: the point is then certified here (``certificate``) and called 'solved' only within
CERT_TOL, else 'solved_inaccurate' (also above INACCURATE_TOL: the certificate says how far;
the pipeline's loose eps would otherwise lose every point).

max_iter counts ADMM iterations of a call (both stages together).
"""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import osqp
import scipy.sparse as sp

from deepc_ros.core.solvers.base import Backend, Budget, Outcome, Problem, differences, grade

#: Seconds of a call's time budget left unused by OSQP itself: copying the result out and
#: building the solution happen after OSQP's own time check.
DEADLINE_RESERVE = 0.002
#: Under a deadline, adaptive rho is turned off when one KKT refactorization (timed at
#: build) takes more than this share of the time limit: a rho update refactors without
#: checking the deadline (docs/solver.md).
RHO_UPDATE_SHARE = 0.2
#: ADMM iterations of a call when DeePCConfig.max_iter is 0.
DEFAULT_MAX_ITER = 200000


def osqp_solve(solver):
    """``solver.solve()`` that hands a SIGINT OSQP kept back to the process.

    OSQP replaces the SIGINT handler for the length of a solve and ends it with OSQP_SIGINT
    instead of letting Python see the signal; raising it again gives the process's own handler
    the stop request. One that arrives after OSQP's last check is still lost: the executables
    block SIGINT from their start instead (deepc_ros.entry); this is for library callers."""
    res = solver.solve(raise_error=False)
    if res.info.status_val == osqp.SolverStatus.OSQP_SIGINT:
        signal.raise_signal(signal.SIGINT)
    return res


_OSQP_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: "solved",
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: "solved_inaccurate",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE: "infeasible",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE: "infeasible",
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: "time_limit",
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: "time_limit",  # the iteration budget
}


class OSQPBackend(Backend):
    """(6.3) or the quadratic problem in OSQP's form l <= A x <= u, min 1/2 x'Px + q'x."""

    name = "osqp"
    default_max_iter = DEFAULT_MAX_ITER

    def __init__(self, prob: Problem):
        super().__init__(prob)
        self._prev = None
        self._rates = prob.rate_operators()
        self._build()

    @property
    def polishes(self) -> bool:
        """OSQP polishes only calls without a deadline: its polish does not check the time
        limit (refine_eps is the deadline-safe way to a tight point)."""
        return bool(self.prob.config.polish) and not self.prob.config.time_limit

    def _build(self):
        prob, cfg, d = self.prob, self.prob.config, self.prob.data
        m, p, n, t, c = prob.m, prob.p, cfg.n, cfg.t_ini, d.columns
        quad = prob.quadratic
        use_sigma = cfg.lambda_y != math.inf
        use_ts = use_sigma and cfg.lambda_y > 0 and not quad  # epigraph of ||sigma||_1
        use_tg = cfg.lambda_g > 0 and not quad  # epigraph of ||g||_1
        use_su = cfg.lambda_u > 0 and not quad  # epigraphs of the inf-norm rates
        use_sa = cfg.lambda_a > 0 and n >= 2 and not quad
        sizes = [
            ("g", c),
            ("u", n * m),
            ("y", n * p),
            ("sigma", t * p if use_sigma else 0),
            ("tg", c if use_tg else 0),
            ("ts", t * p if use_ts else 0),
            ("su", n if use_su else 0),
            ("sa", n - 1 if use_sa else 0),
        ]
        self._sl, off = {}, 0
        for name, size in sizes:
            self._sl[name] = slice(off, off + size)
            off += size
        nx = self._nx = off

        def cols(name, block):
            """Place `block` (rows x var-size) into the columns of variable `name`."""
            s = self._sl[name]
            block = sp.csc_matrix(block)
            left = sp.csc_matrix((block.shape[0], s.start))
            right = sp.csc_matrix((block.shape[0], nx - s.stop))
            return sp.hstack([left, block, right], format="csc")

        rows, lo, hi = [], [], []
        self._rows = {}

        def add(name, A, lower, upper):
            start = sum(r.shape[0] for r in rows)
            rows.append(sp.csc_matrix(A))
            lo.append(np.broadcast_to(lower, (A.shape[0],)).astype(float))
            hi.append(np.broadcast_to(upper, (A.shape[0],)).astype(float))
            self._rows[name] = slice(start, start + A.shape[0])

        I = sp.identity
        add("Up", cols("g", d.Up), 0.0, 0.0)
        yp = cols("g", d.Yp)
        if use_sigma:
            yp = yp - cols("sigma", I(t * p))
        add("Yp", yp, 0.0, 0.0)
        add("Uf", cols("g", d.Uf) - cols("u", I(n * m)), 0.0, 0.0)
        add("Yf", cols("g", d.Yf) - cols("y", I(n * p)), 0.0, 0.0)
        add("ubox", cols("u", I(n * m)), np.tile(prob.u_min, n), np.tile(prob.u_max, n))
        if prob.has_y_bounds:
            add("ybox", cols("y", I(n * p)), np.tile(prob.y_min, n), np.tile(prob.y_max, n))
        if use_tg:
            add("tg_hi", cols("g", I(c)) - cols("tg", I(c)), -np.inf, 0.0)
            add("tg_lo", cols("g", I(c)) + cols("tg", I(c)), 0.0, np.inf)
        if use_ts:
            add("ts_hi", cols("sigma", I(t * p)) - cols("ts", I(t * p)), -np.inf, 0.0)
            add("ts_lo", cols("sigma", I(t * p)) + cols("ts", I(t * p)), 0.0, np.inf)
        if use_su:  # -s_k <= du_k,i <= s_k
            D = sp.csr_matrix(differences(n, m, p)[0])
            S = sp.kron(sp.eye(n), np.ones((m, 1)))
            add("su_hi", cols("u", D) - cols("su", S), -np.inf, 0.0)
            add("su_lo", cols("u", D) + cols("su", S), 0.0, np.inf)
        if use_sa:  # dt^2 a_k = second difference of y
            Dy = sp.csr_matrix(differences(n, m, p)[1])
            S = sp.kron(sp.eye(n - 1), np.ones((p, 1))) * cfg.dt**2
            add("sa_hi", cols("y", Dy) - cols("sa", S), -np.inf, 0.0)
            add("sa_lo", cols("y", Dy) + cols("sa", S), 0.0, np.inf)

        A = sp.vstack(rows, format="csc")
        self._l0, self._u0 = np.concatenate(lo), np.concatenate(hi)
        P = sp.lil_matrix((nx, nx))
        P[self._sl["u"], self._sl["u"]] = sp.kron(sp.eye(n), 2.0 * prob.R)
        P[self._sl["y"], self._sl["y"]] = sp.kron(sp.eye(n), 2.0 * prob.Q)
        if use_sigma and quad:
            P[self._sl["sigma"], self._sl["sigma"]] = 2.0 * cfg.lambda_y * sp.eye(t * p)
        if quad and cfg.lambda_g > 0:
            P[self._sl["g"], self._sl["g"]] = 2.0 * cfg.lambda_g * sp.eye(c)
        P = sp.csc_matrix(P)
        if self._rates is not None:  # squared rates: quadratic in u and y
            blocks = [sp.csc_matrix((self._sl["g"].stop, self._sl["g"].stop))]
            blocks += [sp.csc_matrix(self._rates["Puu"]), sp.csc_matrix(self._rates["Pyy"])]
            rest = nx - self._sl["y"].stop
            blocks += [sp.csc_matrix((rest, rest))] if rest else []
            P = P + sp.block_diag(blocks, format="csc")
        q0 = np.zeros(nx)
        q0[self._sl["tg"]] = cfg.lambda_g
        q0[self._sl["ts"]] = cfg.lambda_y if use_ts else 0.0
        q0[self._sl["su"]] = cfg.lambda_u
        q0[self._sl["sa"]] = cfg.lambda_a
        self._q0, self._A, self._P = q0, A, P
        self._AT = sp.csc_matrix(A.T)
        settings = dict(
            eps_abs=cfg.eps_abs,
            eps_rel=cfg.eps_rel,
            max_iter=int(cfg.max_iter or DEFAULT_MAX_ITER),
            polishing=self.polishes,
            polish_refine_iter=10,
            warm_starting=cfg.warm_start,
            adaptive_rho_interval=25,  # iteration-based, so results are deterministic
            verbose=cfg.verbose,
        )
        if cfg.time_limit:
            settings["time_limit"] = float(cfg.time_limit)
        Pu = sp.triu(P, format="csc")
        self._solver = osqp.OSQP()
        self._solver.setup(Pu, q0, A, self._l0, self._u0, **settings)
        # OSQP checks its time limit only between iterations, and a rho update refactors:
        # time one refactorization (same rho) and fix rho if it could overrun the deadline
        self.refactor_time = 0.0
        if cfg.time_limit:
            t0 = time.perf_counter()
            self._solver.update_settings(rho=self._solver.settings.rho)
            self.refactor_time = time.perf_counter() - t0
        self.adaptive_rho = not (
            cfg.time_limit and self.refactor_time > RHO_UPDATE_SHARE * cfg.time_limit
        )
        if not self.adaptive_rho:
            self._solver = osqp.OSQP()
            self._solver.setup(Pu, q0, A, self._l0, self._u0, adaptive_rho=False, **settings)
        self._flags = dict(sigma=use_sigma, su=use_su, sa=use_sa)

    @property
    def settings(self):
        """OSQP's settings object (read-only use: tests and diagnostics)."""
        return self._solver.settings

    # --- per call ------------------------------------------------------------------------
    def _vectors(self, u_ini, y_ini, r, u_ref):
        prob = self.prob
        l, u = self._l0.copy(), self._u0.copy()
        rw = self._rows
        l[rw["Up"]] = u[rw["Up"]] = u_ini.reshape(-1)
        l[rw["Yp"]] = u[rw["Yp"]] = y_ini.reshape(-1)
        const = float(np.einsum("ki,ij,kj->", r, prob.Q, r))
        if self._flags["su"]:
            m = prob.m
            u[rw["su_hi"].start : rw["su_hi"].start + m] = u_ini[-1]
            l[rw["su_lo"].start : rw["su_lo"].start + m] = u_ini[-1]
        if self._flags["sa"]:
            p = prob.p
            u[rw["sa_hi"].start : rw["sa_hi"].start + p] = -y_ini[-1]
            l[rw["sa_lo"].start : rw["sa_lo"].start + p] = -y_ini[-1]
        q = self._q0.copy()
        q[self._sl["y"]] = -2.0 * (r @ prob.Q).reshape(-1)
        if u_ref is not None:
            q[self._sl["u"]] = -2.0 * (u_ref @ prob.R).reshape(-1)
            const += float(np.einsum("ki,ij,kj->", u_ref, prob.R, u_ref))
        if self._rates is not None:
            q_u, q_y, c_r = prob.rate_linear(self._rates, u_ini, y_ini)
            q[self._sl["u"]] += q_u
            q[self._sl["y"]] += q_y
            const += c_r
        return q, l, u, const

    def _shifted(self, x: np.ndarray) -> np.ndarray:
        """Previous solution advanced one step: the natural guess for the next problem."""
        x = x.copy()
        g = x[self._sl["g"]]
        gs = np.zeros_like(g)
        start = 0
        cfg, data = self.prob.config, self.prob.data
        L = cfg.t_ini + cfg.n
        for T in data.window_lengths or (data.columns + L - 1,):
            cnt = T - L + 1
            gs[start + 1 : start + cnt] = g[start : start + cnt - 1]
            start += cnt
        if start != g.size:  # window lengths unknown or inconsistent: plain warm start
            return x
        x[self._sl["g"]] = gs
        for name, width in (("u", self.prob.m), ("y", self.prob.p)):
            v = x[self._sl[name]]
            x[self._sl[name]] = np.concatenate([v[width:], v[-width:]])
        return x

    def reset(self):
        self._prev = None

    def certificate(self, x, yd, q, l, u, const) -> dict:
        """Relative primal residual, dual residual and duality gap of (x, yd) for OSQP's QP.

        Multipliers of a side with an infinite bound are set to zero first (the dual
        function is -inf otherwise), so the gap is that of a dual point; the residuals are
        relative to the size of the terms they balance, the gap to max(1, |cost|).
        """
        A, P = self._A, self._P
        Ax = A @ x
        z = np.clip(Ax, l, u)
        yd = np.where((yd > 0) & ~np.isfinite(u), 0.0, yd)
        yd = np.where((yd < 0) & ~np.isfinite(l), 0.0, yd)
        Px, ATy = P @ x, self._AT @ yd
        pres = _amax(Ax - z) / max(1.0, _amax(Ax), _amax(z))
        dres = _amax(Px + q + ATy) / max(1.0, _amax(Px), _amax(q), _amax(ATy))
        pobj = 0.5 * x @ Px + q @ x + const
        up = np.where(yd > 0, u, 0.0)
        lo = np.where(yd < 0, l, 0.0)
        dobj = -0.5 * x @ Px - yd @ (up + lo) + const
        gap = abs(pobj - dobj) / max(1.0, abs(pobj))
        return dict(pres=float(pres), dres=float(dres), gap=float(gap), bound=abs(pobj - dobj))

    def _run(self) -> dict:
        """One OSQP solve from its current iterate, copied out (the next solve reuses it)."""
        res = osqp_solve(self._solver)
        return {
            "status": _OSQP_STATUS.get(res.info.status_val, "failed"),
            "x": np.array(res.x, dtype=float),
            "y": np.array(res.y, dtype=float),
            "iterations": int(res.info.iter),
            "osqp_status": res.info.status,
            "prim_res": float(res.info.prim_res),
            "dual_res": float(res.info.dual_res),
            "rho": float(res.info.rho_estimate),
            "polished": int(res.info.status_polish) == 1,
            "rho_updates": int(res.info.rho_updates),
            "adaptive_rho": self.adaptive_rho,
        }

    def _left(self, budget: Budget) -> float | None:
        left = budget.time_left()
        return None if left is None else left - DEADLINE_RESERVE

    def _refine(self, first: dict, budget: Budget) -> dict:
        """Continue a solve that met eps_abs/eps_rel to refine_eps in the budget left.

        The refined point is kept when OSQP calls it 'solved' (or 'solved_inaccurate' at 10x
        refine_eps, if that is still at least as tight as the first stage); otherwise the
        first stage's point stands. info["refine"]: the second stage's status,
        info["refined"]: whether it was kept.
        """
        cfg = self.prob.config
        left = self._left(budget)
        if (left is not None and left < 1e-3) or budget.left <= 0:
            return {**first, "refine": "no_time", "refined": False}
        settings = {"eps_abs": cfg.refine_eps, "eps_rel": cfg.refine_eps}
        settings["max_iter"] = budget.left
        if left is not None:
            settings["time_limit"] = left
        self._solver.update_settings(**settings)
        try:
            second = self._run()
        finally:
            self._solver.update_settings(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel)
        budget.spend(second["iterations"])
        tight_enough = 10.0 * cfg.refine_eps <= min(cfg.eps_abs, cfg.eps_rel)
        keep = second["status"] == "solved" or (
            second["status"] == "solved_inaccurate" and tight_enough
        )
        keep = keep and bool(np.all(np.isfinite(second["x"])))
        out = dict(second if keep else first)
        if keep:
            out["status"] = "solved"
        out["iterations"] = first["iterations"] + second["iterations"]
        return {**out, "refine": second["status"], "refined": keep}

    def solve(self, u_ini, y_ini, r, u_ref, budget: Budget) -> Outcome:
        cfg = self.prob.config
        q, l, u, const = self._vectors(u_ini, y_ini, r, u_ref)
        self._solver.update(q=q, l=l, u=u)
        if cfg.warm_start and self._prev is not None:
            self._solver.warm_start(x=self._shifted(self._prev[0]), y=self._prev[1])
        settings = {"max_iter": max(budget.left, 1)}
        left = self._left(budget)  # the update and warm start count against the deadline
        if left is not None:
            settings["time_limit"] = max(left, 1e-4)
        self._solver.update_settings(**settings)
        run = self._run()
        budget.spend(run["iterations"])
        if cfg.refine_eps and run["status"] == "solved" and not run["polished"]:
            run = self._refine(run, budget)
        status, x, yd = run.pop("status"), run.pop("x"), run.pop("y")
        iters = run.pop("iterations")
        info = run
        info["budget"] = "iterations" if budget.left <= 0 else "time"
        c, t, p = self.prob.data.columns, cfg.t_ini, self.prob.p
        finite = x.shape == (self._nx,) and bool(np.all(np.isfinite(x)))
        if not finite or status == "infeasible":
            self._prev = None
            status = "infeasible" if status == "infeasible" else "failed"
            return Outcome(status, np.full(c, np.nan), iters, info=info)
        self._prev = (x.copy(), yd.copy())
        if status in ("solved", "solved_inaccurate") and np.all(np.isfinite(yd)):
            cert = self.certificate(x, yd, q, l, u, const)
            info["certificate"] = cert
            info["gap"] = cert["bound"]
            # a point that met OSQP's own eps stays usable: never 'solved' unless certified,
            # 'solved_inaccurate' even when its certificate is above INACCURATE_TOL
            status = "solved" if grade(cert) == "solved" else "solved_inaccurate"
        g = x[self._sl["g"]].copy()
        uu = x[self._sl["u"]].reshape(cfg.n, self.prob.m)
        yy = x[self._sl["y"]].reshape(cfg.n, p)
        sigma = x[self._sl["sigma"]].reshape(t, p) if self._flags["sigma"] else None
        return Outcome(status, g, iters, u=uu, y=yy, sigma=sigma, info=info)


def _amax(a) -> float:
    return float(np.abs(a).max()) if a.size else 0.0

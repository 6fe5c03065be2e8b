"""The exact condensed solver: u, y and sigma eliminated, the problem in g (qp_dense).

``qp_dense.CondensedQP`` solves it with a structure-exploiting interior point method and an
active-set polish that certifies the optimum. For (6.3) with a finite lambda_y this back-end
first solves the sigma = 0 variant and keeps it when every multiplier of Yp g = y_ini is at
most lambda_y: by exact-penalty theory that point (and its certificate) is then the optimum
of (6.3) itself, and the variant is far better conditioned (no 1e5-weighted slack rows).
Rows whose multiplier exceeds lambda_y get their sigma freed and the variant is solved again
(an active set on the sigma rows, warm-started from the last accepted set); after the
shortcut gave up, it is skipped for PENALTY_RETRY calls (ill-conditioned data).

max_iter counts interior point iterations plus active-set face solves of a call.
"""

from __future__ import annotations

import math

import numpy as np

from deepc_ros.core.qp_dense import CondensedQP, QPResult, QPVectors
from deepc_ros.core.solvers.base import Backend, Budget, Outcome, Problem, differences

#: [Up; Yp] counts as full row rank (sigma = 0 always feasible) above this relative
#: singular value; below it the sigma = 0 variant is not tried first.
PENALTY_RANK_TOL = 1e-10
#: Rounds of the exact-penalty active set on the sigma rows before the soft problem is
#: solved, and how many of its variants (one CondensedQP per set of free rows) are kept.
PENALTY_ROUNDS = 3
PENALTY_VARIANT_CACHE = 16
#: Calls that go straight to the soft problem after the shortcut gave up (docs/solver.md).
PENALTY_RETRY = 20
#: Interior point iterations plus face solves of a call when DeePCConfig.max_iter is 0.
DEFAULT_MAX_ITER = 1000


class DenseBackend(Backend):
    """Condensed interior point method + certified active-set polish (both problems)."""

    name = "dense"
    default_max_iter = DEFAULT_MAX_ITER
    #: use qp_quadratic's active-set method first where the variant is all-quadratic
    fast_first = False

    def __init__(self, prob: Problem):
        super().__init__(prob)
        cfg, d = prob.config, prob.data
        self._rates = prob.rate_operators()
        if self._rates is not None:  # the rows of Du', Da' that u_ini[-1], y_ini[-1] meet
            self._rates["DuT_last"] = np.ascontiguousarray(self._rates["Du"][: prob.m].T)
            self._rates["DaT_last"] = np.ascontiguousarray(self._rates["Da"][: prob.p].T)
        rows = np.arange(cfg.t_ini * prob.p)
        none = rows[:0]
        hard = cfg.lambda_y == math.inf
        soft = not hard and cfg.lambda_y > 0
        # the problem itself: sigma rows all soft, all hard (lambda_y = inf) or absent (0)
        self.main = self._condensed(rows if hard else none, rows if soft else none)
        self._variants = None  # {free sigma rows: variant}, when the shortcut applies
        self.reset()
        if soft and not prob.quadratic:  # exact penalty theory needs the l1 norm
            E = np.vstack([d.Up, d.Yp])
            sv = np.linalg.svd(E, compute_uv=False)
            if E.shape[0] <= E.shape[1] and sv[-1] > PENALTY_RANK_TOL * sv[0]:
                self._variants = {}

    @property
    def qp(self) -> CondensedQP:
        """The condensed form of the problem itself (the soft one when lambda_y is finite)."""
        return self._qp(self.main)

    @staticmethod
    def _qp(var: dict) -> CondensedQP:
        """A variant's CondensedQP, built on first use when its construction was deferred
        (a variant with an active-set solver needs it only when that one falls back)."""
        if var["qp"] is None:
            var["qp"] = CondensedQP(**var["qp_args"])
        return var["qp"]

    @property
    def hard_variant(self) -> dict | None:
        """The sigma = 0 variant, or None when the exact-penalty shortcut does not apply."""
        return None if self._variants is None else self._variant(np.zeros(0, int))

    def reset(self):
        # warm start of the shortcut: the free sigma rows of the last accepted variant (any
        # start is exact: acceptance is checked the same way), and calls left to skip it
        self.penalty_rows = np.zeros(0, int)
        self.penalty_skip = 0
        for var in [self.main, *(self._variants or {}).values()]:
            if var["fast"] is not None:
                var["fast"].reset()

    def _variant(self, J: np.ndarray) -> dict:
        """The variant with sigma_j free (cost lambda_y |sigma_j|) for j in J, zero elsewhere."""
        key = J.tobytes()
        var = self._variants.get(key)
        if var is None:
            if len(self._variants) >= PENALTY_VARIANT_CACHE:
                self._variants.pop(next(iter(self._variants)))
            rows = np.arange(self.prob.config.t_ini * self.prob.p)
            var = self._condensed(np.setdiff1d(rows, J), J)
            self._variants[key] = var
        return var

    def _condensed(self, eq_rows, soft_rows) -> dict:
        """One condensed variant: its CondensedQP and how to assemble the per-call vectors.

        eq_rows: rows of Yp held as equalities (sigma_j = 0); soft_rows: rows with a free
        sigma_j at cost lambda_y |sigma_j| (squared in the quadratic problem); rows in
        neither have a free, costless sigma_j.
        """
        prob, cfg, d = self.prob, self.prob.config, self.prob.data
        m, p, n = prob.m, prob.p, cfg.n
        quad = prob.quadratic
        eq_rows, soft_rows = np.asarray(eq_rows, int), np.asarray(soft_rows, int)
        ny = soft_rows.size  # sigma rows of w (only those that carry a cost)
        nu_, nyf = n * m, n * p
        rf = ny + nu_ + nyf
        Z = self._stack(d, eq_rows, soft_rows)
        re = Z.shape[0] - rf
        P = np.zeros((rf, rf))
        iu, iy = slice(ny, ny + nu_), slice(ny + nu_, rf)
        P[iu, iu] = np.kron(np.eye(n), 2.0 * prob.R)
        P[iy, iy] = np.kron(np.eye(n), 2.0 * prob.Q)
        A_rows, grp, lam = [], [], []
        ng = 0
        b_parts = []  # (kind, rows) to assemble the per-call offsets b
        if ny and quad:  # lambda_y (w_j - y_j)^2: quadratic, q set per call
            P[:ny, :ny] = 2.0 * cfg.lambda_y * np.eye(ny)
        elif ny:  # lambda_y |sigma_j|: one group per row
            A_rows.append(np.eye(ny, rf))
            grp.append(ng + np.arange(ny))
            lam.append(np.full(ny, cfg.lambda_y))
            ng += ny
            b_parts.append(("sigma", ny))
        if self._rates is not None:  # squared rates: quadratic in u and y
            P[iu, iu] += self._rates["Puu"]
            P[iy, iy] += self._rates["Pyy"]
        Du, Da = differences(n, m, p)
        if cfg.lambda_u > 0 and not quad:  # lambda_u ||u_k - u_{k-1}||_inf
            Au = np.zeros((nu_, rf))
            Au[:, iu] = Du
            A_rows.append(Au)
            grp.append(ng + np.repeat(np.arange(n), m))
            lam.append(np.full(n, cfg.lambda_u))
            ng += n
            b_parts.append(("du", nu_))
        if cfg.lambda_a > 0 and n >= 2 and not quad:  # lambda_a ||a_k||_inf
            Aa = np.zeros(((n - 1) * p, rf))
            Aa[:, iy] = Da
            A_rows.append(Aa)
            grp.append(ng + np.repeat(np.arange(n - 1), p))
            lam.append(np.full(n - 1, cfg.lambda_a / cfg.dt**2))
            ng += n - 1
            b_parts.append(("acc", (n - 1) * p))
        A = np.vstack(A_rows) if A_rows else np.zeros((0, rf))
        lo, hi = np.full(rf, -np.inf), np.full(rf, np.inf)
        lo[iu], hi[iu] = np.tile(prob.u_min, n), np.tile(prob.u_max, n)
        lo[iy], hi[iy] = np.tile(prob.y_min, n), np.tile(prob.y_max, n)
        blocks = [b for b in (slice(0, ny), iu, iy) if b.stop > b.start]
        qp_args = dict(
            Z=Z,
            re=re,
            P=P,
            A=A,
            grp=np.concatenate(grp) if grp else np.zeros(0, int),
            lam=np.concatenate(lam) if lam else np.zeros(0),
            lo=lo,
            hi=hi,
            lam_g=0.0 if quad else cfg.lambda_g,
            blocks=blocks,
            rho_g=cfg.lambda_g if quad else 0.0,
        )
        var = dict(qp=None, qp_args=qp_args, fast=None, ny=ny, rf=rf, b_parts=b_parts)
        var["soft_q"] = bool(ny and quad)  # soft rows with a squared cost: in q, not in b
        var.update(eq_rows=eq_rows, soft_rows=soft_rows, rows=((iu, m), (iy, p)))
        if self.fast_first:
            var["fast"] = self._fast(var)
        if var["fast"] is None:
            self._qp(var)  # the interior point method solves every call: build it now
        return var

    @staticmethod
    def _stack(d, eq_rows, soft_rows) -> np.ndarray:
        """The rows of a variant: equalities (Up, the held rows of Yp), then w (the soft rows
        of Yp, Uf, Yf)."""
        parts = [d.Up] + ([d.Yp[eq_rows]] if eq_rows.size else [])
        parts += ([d.Yp[soft_rows]] if soft_rows.size else []) + [d.Uf, d.Yf]
        return np.vstack(parts)

    def _fast(self, var: dict):
        """The all-quadratic active-set solver of a variant, or None (the quadratic back-end
        overrides this)."""
        return None

    def vectors(self, u_ini, y_ini, r, var=None, u_ref=None) -> QPVectors:
        """The per-call data of a variant (default: the problem itself).

        q and const are linear and quadratic in s = (r, u_ref, u_ini[-1], y_ini[-1], the soft
        rows of y_ini): q = Lq s and const = s'Dq s with Lq, Dq built once per variant
        (``_linear_map``), a few array operations per call.
        """
        m, p = self.prob.m, self.prob.p
        var = self.main if var is None else var
        lin = var.get("lin") or self._linear_map(var)
        Lq, Dq, zero_ref = lin
        yv = y_ini.reshape(-1)
        s = np.concatenate(
            [
                r.reshape(-1),
                zero_ref if u_ref is None else u_ref.reshape(-1),
                u_ini[-1],
                y_ini[-1],
                yv[var["soft_rows"]] if var["soft_q"] else zero_ref[:0],
            ]
        )
        q = Lq @ s
        const = float(s @ (Dq @ s))
        b = []
        for kind, size in var["b_parts"]:
            part = np.zeros(size)
            if kind == "sigma":
                part[:] = y_ini.reshape(-1)[var["soft_rows"]]
            elif kind == "du":
                part[:m] = u_ini[-1]
            else:
                part[:p] = -y_ini[-1]
            b.append(part)
        b0 = u_ini.reshape(-1)
        if var["eq_rows"].size:
            b0 = np.concatenate([b0, yv[var["eq_rows"]]])
        return QPVectors(q=q, b=np.concatenate(b) if b else np.zeros(0), b0=b0.copy(), const=const)

    def _linear_map(self, var: dict):
        """(Lq, Dq, zeros) of `vectors` for a variant: the terms ||y_k - r_k||_Q^2,
        ||u_k - u_ref,k||_R^2, the squared rate terms (their offsets from u_ini[-1], y_ini[-1],
        ``Problem.rate_linear``) and lambda_y ||Yp_J g - y_J||^2 (quadratic problem)."""
        prob, cfg = self.prob, self.prob.config
        m, p, n, ny = prob.m, prob.p, cfg.n, var["ny"]
        nsoft = ny if var["soft_q"] else 0
        cols = np.cumsum([0, n * p, n * m, m, p, nsoft])
        sr, su, sul, syl, ss = (slice(a, b) for a, b in zip(cols[:-1], cols[1:], strict=True))
        iu, iy = slice(ny, ny + n * m), slice(ny + n * m, var["rf"])
        Lq, Dq = np.zeros((var["rf"], cols[-1])), np.zeros((cols[-1], cols[-1]))
        Qn, Rn = np.kron(np.eye(n), prob.Q), np.kron(np.eye(n), prob.R)
        Lq[iy, sr], Dq[sr, sr] = -2.0 * Qn, Qn
        Lq[iu, su], Dq[su, su] = -2.0 * Rn, Rn
        rt = self._rates
        if rt is not None:
            Lq[iu, sul], Dq[sul, sul] = -2.0 * rt["wu"] * rt["DuT_last"], rt["wu"] * np.eye(m)
            if rt["DaT_last"].shape[1]:  # n >= 2
                Lq[iy, syl], Dq[syl, syl] = 2.0 * rt["wa"] * rt["DaT_last"], rt["wa"] * np.eye(p)
        if nsoft:
            Lq[:ny, ss], Dq[ss, ss] = -2.0 * cfg.lambda_y * np.eye(ny), cfg.lambda_y * np.eye(ny)
        var["lin"] = (Lq, Dq, np.zeros(n * m))
        return var["lin"]

    def _solve_variant(self, var: dict, v: QPVectors, budget: Budget) -> QPResult:
        """Solve one variant within the budget: the active-set solver first when the variant
        has one, the interior point method if it did not end (info["quadratic"])."""
        fast = var["fast"]
        out = None
        for solver in (fast, "ipm"):
            if solver is None:
                continue
            if budget.exhausted:
                c = self.prob.data.columns
                return out or QPResult(np.zeros(c), math.inf, "time_limit", 0, 0, math.inf)
            if solver == "ipm":
                solver = self._qp(var)
            out = solver.solve(v, time_limit=budget.time_left(), max_iter=budget.left)
            budget.spend(out.iterations + out.face_solves if out is not None else 0)
            if out is not None and out.status != "time_limit":
                break
        if fast is not None:
            # the quadratic solver's own status (solved, time_limit), or that it gave up
            out.info["quadratic"] = out.status if out.info.get("method") else "fell_back"
        return out

    def _penalty_shortcut(self, u_ini, y_ini, r, u_ref, budget):
        """Exact penalty, as an active set on the sigma rows: (QPResult, vectors, variant,
        route), or (None, ...) when it gives up (the soft problem is then solved).

        Solve with sigma_j = 0 on all rows but those freed in the last accepted variant;
        while a multiplier of a row Yp_j g = y_j exceeds lambda_y, free those sigma_j and
        solve again. A variant whose multipliers are all within lambda_y satisfies the
        optimality conditions of (6.3) itself, with the same objective and dual values, so
        its certificate is (6.3)'s.
        """
        cfg = self.prob.config
        J = self.penalty_rows
        for _ in range(PENALTY_ROUNDS):
            var = self._variant(J)
            v = self.vectors(u_ini, y_ini, r, var, u_ref)
            res = self._solve_variant(var, v, budget)
            if res.status == "time_limit":
                return res, v, var, "time_limit"
            nu = None if res.nu is None else res.nu[cfg.t_ini * self.prob.m :]
            if res.status != "solved" or nu is None or not np.all(np.isfinite(nu)):
                break  # multipliers of an uncertified point do not say which rows to free
            over = np.abs(nu) > cfg.lambda_y
            if not over.any():
                self.penalty_rows = J
                return res, v, var, "sigma_zero" if J.size == 0 else "sigma_partial"
            J = np.union1d(J, var["eq_rows"][over])
        self.penalty_rows = np.zeros(0, int)
        self.penalty_skip = PENALTY_RETRY
        return None, None, None, "soft"

    def solve(self, u_ini, y_ini, r, u_ref, budget: Budget) -> Outcome:
        res, var, route, shortcut = None, self.main, "soft", "none"
        if self._variants is not None and self.penalty_skip > 0:
            self.penalty_skip -= 1
            shortcut = "skipped"
        elif self._variants is not None:
            res, v, var, route = self._penalty_shortcut(u_ini, y_ini, r, u_ref, budget)
            shortcut = "tried"
        if res is None:
            var = self.main
            v = self.vectors(u_ini, y_ini, r, None, u_ref)
            res = self._solve_variant(var, v, budget)
        g = res.g
        info = {
            "face_solves": res.face_solves,
            "gap": res.gap,
            "certificate": res.cert,
            "infeasibility": res.info.get("infeasibility")
            if "infeasibility" in res.info
            else (var["fast"] or self._qp(var)).infeasibility(g, v),
            "route": route,
            "shortcut": shortcut,  # 'tried', 'skipped' (PENALTY_RETRY) or 'none' (n/a)
            "budget": "iterations" if budget.left <= 0 else "time",
            **res.info,
        }
        status = res.status
        if status == "failed" or not np.isfinite(g).all():
            return Outcome("failed", g, res.iterations + res.face_solves, info=info)
        sigma = None
        if status == "solved" and var["eq_rows"].size:  # held rows: exactly zero
            sigma = (self.prob.data.Yp @ g).reshape(self.prob.config.t_ini, self.prob.p)
            sigma = sigma - y_ini
            sigma.reshape(-1)[var["eq_rows"]] = 0.0
        return Outcome(status, g, res.iterations + res.face_solves, sigma=sigma, info=info)

"""Exact solver of the all-quadratic condensed DeePC problem in well under a millisecond.

With every penalty squared (``DeePCConfig.problem = 'quadratic'``, lambda_g > 0) the
condensed problem of ``qp_dense`` has no l1/inf-norm terms left::

    min_g  1/2 g'H g + q_g'g     s.t.  Z_e g = b0,  lo <= C g <= hi

with H = Z_f' P Z_f + 2 rho_g I positive definite and fixed per controller, and C the rows of
Z_f that carry a finite bound (the input box). Everything that depends on the data only is
factored once: the equality-reduced inverse W = N (N'H N)^-1 N' (N an orthonormal basis of the
null space of Z_e, from a QR factorization: Z_e g = b0 then holds to rounding however badly H
is conditioned) and the bound rows' Schur matrix M = C W C'. A call then costs two matrix-vector
products plus a primal active-set method (Nocedal & Wright, alg. 16.3) on the bounded rows,
whose every step is a small solve with a principal submatrix of M, warm-started from the
previous call's active set shifted by one step. It ends at a point that satisfies every KKT
condition (checked, including the stationarity residual), so its answer is the optimum, not
an approximation of it; if it does not end within ``max_steps`` the caller falls back on the
interior point method of ``qp_dense``.

Why a separate solver: the exact problem (6.3) with its l1 and inf-norm terms changes
hundreds of active epigraph rows between control steps, which keeps every exact method above
the 20 Hz budget at 4-DOF (docs/solver.md); the quadratic problem has only the input box, whose
active set changes by a few rows per step.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.linalg as sl

from deepc_ros.core.qp_dense import QPResult, QPVectors

#: Smallest eigenvalue of S and M relative to their largest below which the data are taken as
#: not fit for this method (e.g. inputs not persistently exciting): the caller then uses the
#: interior point method, which copes with rank deficiency.
MIN_REL_EIG = 1e-12
#: Relative KKT residual (stationarity, feasibility, multiplier signs) of an accepted point.
KKT_TOL = 1e-8
#: Iterative refinement steps on the final active set's KKT system before the check.
REFINE_STEPS = 2


class QuadraticQP:
    """Strictly convex QP in g with equality rows and bounds on rows of w = Z_f g.

    Z: (re + rf, c), the first re rows equalities; P: (rf, rf) PSD; lo, hi: (rf,) bounds on w
    (+-inf: none); rho_g > 0. w_shift: optional (rf,) row whose previous active state each row
    inherits at the next call (-1: none), the warm start of a receding horizon.
    Raises ValueError when H, S or M is not safely positive definite.
    """

    def __init__(self, Z, re, P, lo, hi, rho_g, w_shift=None):
        Z = np.asarray(Z, dtype=float)
        self.re, self.c = int(re), Z.shape[1]
        self.Ze, self.Zf = Z[: self.re], Z[self.re :]
        self.rf = self.Zf.shape[0]
        self.P = np.asarray(P, dtype=float)
        self.rho_g = float(rho_g)
        if not self.rho_g > 0:
            raise ValueError("the quadratic solver needs rho_g > 0 (a positive definite H)")
        lo = np.broadcast_to(np.asarray(lo, dtype=float), (self.rf,))
        hi = np.broadcast_to(np.asarray(hi, dtype=float), (self.rf,))
        self.ib = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
        self.lo, self.hi = lo[self.ib].copy(), hi[self.ib].copy()
        H = self.Zf.T @ self.P @ self.Zf + 2.0 * self.rho_g * np.eye(self.c)
        self.H = 0.5 * (H + H.T)
        # null-space method: Z_e' = [Q1 Q2] [R; 0], so g = Q1 R'^-1 b0 + Q2 z meets Z_e g = b0
        # to rounding whatever the conditioning of H (lambda_y 1e8 makes it ~1e12)
        Qf, Rf = sl.qr(self.Ze.T, mode="full") if self.re else (np.eye(self.c), None)
        self.Q1, self.N = Qf[:, : self.re], Qf[:, self.re :]
        self.R1 = Rf[: self.re] if self.re else np.zeros((0, 0))
        d = np.abs(np.diag(self.R1))
        if d.size and not d.min() > MIN_REL_EIG * d.max():
            raise ValueError("equality rows not independent (Z_e has no full row rank)")
        Hr = self.N.T @ self.H @ self.N
        self.Lr = Lr = sl.cholesky(0.5 * (Hr + Hr.T), lower=True)
        B = sl.solve_triangular(Lr, self.N.T, lower=True).T  # N Lr^-T: W = B B'
        self.C = self.Zf[self.ib]
        CB = self.C @ B
        self.M = CB @ CB.T
        self.WC = B @ CB.T  # W C', without forming the c x c W
        if self.ib.size:
            _check_pd(self.M, "C W C' (bounded rows not reachable)")
        # warm start over the bounded rows: which previous bounded row each one inherits
        pos = -np.ones(self.rf, dtype=int)
        pos[self.ib] = np.arange(self.ib.size)
        shift = np.arange(self.rf) if w_shift is None else np.asarray(w_shift, dtype=int)
        src = shift[self.ib]
        self._inherit = np.where(src >= 0, pos[np.clip(src, 0, None)], -1)
        self.max_steps = 4 * self.ib.size + 20
        self.reset()

    def reset(self):
        """Forget the previous active set (cold start)."""
        self._active = np.zeros(self.ib.size, dtype=int)  # +1 upper, -1 lower, 0 free

    # ------------------------------------------------------------------ pieces
    def objective(self, g, v: QPVectors) -> float:
        """Value of 1/2 w'Pw + q'w + const + rho_g ||g||^2 at g (constraints not checked)."""
        w = self.Zf @ g
        return float(0.5 * w @ (self.P @ w) + v.q @ w + v.const + self.rho_g * (g @ g))

    def _equality_optimum(self, qg, b0):
        """Optimum of the problem without the bounds (linear term qg, Z_e g = b0), by
        triangular solves: backward stable, unlike a product with the explicit W."""
        gp = np.zeros(self.c)
        if self.re:  # the particular solution of Z_e g = b0
            gp = self.Q1 @ sl.solve_triangular(self.R1, b0, trans="T")
        z = sl.cho_solve((self.Lr, True), self.N.T @ (self.H @ gp + qg))
        return gp - self.N @ z

    def _eqp(self, g0, u0, act):
        """Optimum with the rows in `act` held at their bounds: (g, u over bounded rows, nu)."""
        A = np.flatnonzero(act)
        nu = np.zeros(act.size)
        if A.size:
            bnd = np.where(act[A] > 0, self.hi[A], self.lo[A])
            nu[A] = sl.solve(self.M[np.ix_(A, A)], u0[A] - bnd, assume_a="pos")
            return g0 - self.WC[:, A] @ nu[A], u0 - self.M[:, A] @ nu[A], nu
        return g0.copy(), u0.copy(), nu

    def _feasible_start(self, g0, u0, act):
        """A feasible point near the warm start's optimum, and the rows it has at a bound."""
        g, u, _ = self._eqp(g0, u0, act)
        tol = 1e-12 * (1.0 + np.abs(u).max(initial=0.0))
        if np.all(u <= self.hi + tol) and np.all(u >= self.lo - tol):
            return g, u, act
        # hold every bounded row at the clipped value (M is positive definite: always solvable)
        target = np.clip(u, self.lo, self.hi)
        nu = sl.solve(self.M, u0 - target, assume_a="pos")
        g, u = g0 - self.WC @ nu, u0 - self.M @ nu
        act = np.where(target >= self.hi, 1, np.where(target <= self.lo, -1, 0))
        return g, u, act

    # ------------------------------------------------------------------ driver
    def solve(self, v: QPVectors, time_limit=None, max_iter=None) -> QPResult | None:
        """Solve one instance: the optimum ('solved'), the current feasible point
        ('time_limit': the deadline or `max_iter` active-set steps ran out) or None when the
        method did not end within its own cap ``max_steps`` (the caller falls back)."""
        t0 = time.perf_counter()
        cap = self.max_steps if max_iter is None else min(self.max_steps, int(max_iter))
        qg = self.Zf.T @ v.q
        g0 = self._equality_optimum(qg, v.b0)
        u0 = self.C @ g0
        prev = self._active
        act = np.where(self._inherit >= 0, prev[np.clip(self._inherit, 0, None)], 0)
        x, ux, act = self._feasible_start(g0, u0, act)
        scale = 1.0 + np.abs(ux).max(initial=0.0)
        steps = 0
        while True:
            if steps >= cap:
                if cap < self.max_steps:  # the caller's budget, not this method's own cap
                    return self._result(x, v, "time_limit", steps, act, None)
                return None
            steps += 1
            if time_limit is not None and time.perf_counter() - t0 > time_limit:
                return self._result(x, v, "time_limit", steps, act, None)
            g, u, nu = self._eqp(g0, u0, act)
            pu, pg = u - ux, g - x
            if np.abs(pu).max(initial=0.0) <= 1e-12 * scale and np.abs(pg).max() <= 1e-12 * (
                1.0 + np.abs(x).max()
            ):
                wrong = act * nu  # must be >= 0 on every held row
                k = int(np.argmin(wrong)) if act.any() else -1
                if k < 0 or wrong[k] >= -KKT_TOL * (1.0 + np.abs(nu).max()):
                    return self._certified(g, v, steps, act, nu, qg)
                act[k] = 0
                continue
            alpha, block, side = 1.0, -1, 0
            free = act == 0
            with np.errstate(divide="ignore", invalid="ignore"):
                up = np.where(free & (pu > 0), (self.hi - ux) / pu, np.inf)
                dn = np.where(free & (pu < 0), (self.lo - ux) / pu, np.inf)
            for ratios, s in ((up, 1), (dn, -1)):
                j = int(np.argmin(ratios)) if ratios.size else -1
                if j >= 0 and ratios[j] < alpha:
                    alpha, block, side = max(float(ratios[j]), 0.0), j, s
            x, ux = x + alpha * pg, ux + alpha * pu
            if block >= 0:
                act[block] = side

    def _certified(self, g, v, steps, act, nu, qg):
        """Refine the optimum of the final active set (REFINE_STEPS steps of iterative
        refinement on its KKT system: with lambda_y 1e8 H is conditioned ~1e12), then check
        every KKT condition; 'solved' if they hold, else None (the caller falls back)."""
        A = np.flatnonzero(act)
        CA = self.C[A]
        bnd = np.where(act[A] > 0, self.hi[A], self.lo[A])
        for _ in range(REFINE_STEPS):
            d = self._equality_optimum(self.H @ g + qg + CA.T @ nu[A], v.b0 - self.Ze @ g)
            if A.size:
                dnu = sl.solve(self.M[np.ix_(A, A)], CA @ d - (bnd - CA @ g), assume_a="pos")
                d = d - self.WC[:, A] @ dnu
                nu[A] += dnu
            g = g + d
        u = self.C @ g
        tol = KKT_TOL * (1.0 + np.abs(u).max(initial=0.0))
        feas = np.all(u <= self.hi + tol) and np.all(u >= self.lo - tol)
        signs = np.all(act * nu >= -KKT_TOL * (1.0 + np.abs(nu).max(initial=0.0)))
        eq = np.abs(self.Ze @ g - v.b0).max(initial=0.0)
        Hg, Cnu = self.H @ g, self.C.T @ nu
        res = Hg + qg + Cnu  # must lie in range(Z_e') = range(Q1)
        mu = -sl.solve_triangular(self.R1, self.Q1.T @ res) if self.re else np.zeros(0)
        stat = np.abs(self.N.T @ res).max(initial=0.0)
        ref = 1.0 + np.abs(Hg).max() + np.abs(qg).max() + np.abs(Cnu).max(initial=0.0)
        ok = feas and signs and eq <= tol * (1.0 + np.abs(v.b0).max(initial=0.0))
        if not (ok and stat <= KKT_TOL * ref):
            return None
        self._active = act.copy()
        # the gap of a KKT point is its complementarity: nu_i (C_i g - bound_i) on held rows
        obj = self.objective(g, v)
        gap = float(np.abs(nu[A] * (CA @ g - bnd)).sum()) if A.size else 0.0
        viol = max(float((u - self.hi).max(initial=0.0)), float((self.lo - u).max(initial=0.0)))
        cert = dict(
            pres=max(viol / (1.0 + np.abs(u).max(initial=0.0)), eq / (1.0 + _amax(v.b0))),
            dres=max(stat / ref, float(np.maximum(-act * nu, 0.0).max(initial=0.0))),
            gap=gap / max(1.0, abs(obj)),
        )
        return self._result(g, v, "solved", steps, act, mu, gap, cert)

    def _result(self, g, v, status, steps, act, mu, gap=math.inf, cert=None):
        return QPResult(
            g=g,
            objective=self.objective(g, v),
            status=status,
            iterations=0,
            face_solves=steps,
            gap=float(gap),
            nu=mu,
            info={"method": "quadratic_active_set", "active_rows": int(np.count_nonzero(act))},
            cert=cert or {},
        )


def _amax(a) -> float:
    return float(np.abs(a).max()) if np.size(a) else 0.0


def _check_pd(S, what):
    ev = np.linalg.eigvalsh(0.5 * (S + S.T))
    if ev.size and not ev[0] > MIN_REL_EIG * max(ev[-1], 0.0):
        raise ValueError(f"{what}: not positive definite (eigenvalues {ev[0]:.3g}..{ev[-1]:.3g})")

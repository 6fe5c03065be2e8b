"""Exact solver of the all-quadratic condensed DeePC problem in well under a millisecond.

With every penalty squared (``DeePCConfig.problem = 'quadratic'``, lambda_g > 0) the
condensed problem of ``qp_dense`` has no l1/inf-norm terms left::

    min_g  1/2 g'H g + q_g'g     s.t.  Z_e g = b0,  lo <= C g <= hi

with H = Z_f' P Z_f + 2 rho_g I positive definite and fixed per controller, and C the rows of
Z_f that carry a finite bound (the input box). Everything that depends on the data only is
factored once: the equality-reduced inverse W = N (N'H N)^-1 N' (N an orthonormal basis of the
null space of Z_e, from a QR factorization: Z_e g = b0 then holds to rounding however badly H
is conditioned), the bound rows' Schur matrix M = C W C' and the affine map from the call's
data (q, b0) to the optimum without bounds. A call then costs a few matrix-vector products
plus a primal active-set method (Nocedal & Wright, alg. 16.3) on the bounded rows, whose every
step is a small solve with a principal submatrix of M and works on the bounded rows alone
(the iterate is g0 - W C' lambda: only lambda and C g are updated), warm-started from the
previous call's active set shifted by one step. It ends at a point that satisfies every KKT
condition (checked, including the stationarity residual, after iterative refinement), so its
answer is the optimum, not an approximation of it; if it does not end within ``max_steps``,
or the data do not suit it, the caller falls back on the interior point method of
``qp_dense``.

Dependent equality rows (more past-input rows than columns, Z_e rank deficient) are handled
by a rank-revealing QR: a call whose b0 is consistent with them is solved, an inconsistent
one is left to the caller. M may then be singular (bounded rows the null space cannot move);
a working set whose submatrix of M is singular is left to the caller too.

``extend`` builds the problem of the same rows with more columns from this one's
factorizations (block Cholesky and rank-k updates, docs/solver.md): the online data update
appends the loop's latest window to the artifact's columns every few ticks.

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

#: Smallest squared pivot of the Cholesky factor of a working set's submatrix of M relative
#: to M's largest diagonal, and smallest diagonal of R (QR of Z_e') relative to its largest,
#: below which they count as singular: that working set is left to the caller, Z_e's
#: dependent rows are checked per call.
MIN_REL_EIG = 1e-12
#: Relative KKT residual (stationarity, feasibility, multiplier signs) of an accepted point.
KKT_TOL = 1e-8
#: Iterative refinement steps on the final active set's KKT system before the first check
#: (1 when N'H N is conditioned below REFINE_COND: a step gains about -log10(cond eps)
#: digits), and at most (more only while the check fails).
REFINE_STEPS = 2
REFINE_COND = 1e10
REFINE_MAX = 5

_potrf, _potrs, _trtrs = sl.lapack.get_lapack_funcs(("potrf", "potrs", "trtrs"), dtype=float)
(_trsm,) = sl.blas.get_blas_funcs(("trsm",), dtype=float)
_geqrf, _orgqr = sl.lapack.get_lapack_funcs(("geqrf", "orgqr"), dtype=float)


class QuadraticQP:
    """Strictly convex QP in g with equality rows and bounds on rows of w = Z_f g.

    Z: (re + rf, c), the first re rows equalities; P: (rf, rf) PSD; lo, hi: (rf,) bounds on w
    (+-inf: none); rho_g > 0. w_shift: optional (rf,) row whose previous active state each row
    inherits at the next call (-1: none), the warm start of a receding horizon.
    refine_steps: refinement steps before the first KKT check (None: from the conditioning
    of N'H N, an eigenvalue computation; a rebuild on other columns passes the artifact's).
    Raises ValueError when rho_g is not positive.
    """

    def __init__(self, Z, re, P, lo, hi, rho_g, w_shift=None, refine_steps=None):
        Z = np.asarray(Z, dtype=float)
        self.re, self.c = int(re), Z.shape[1]
        self.Ze = np.ascontiguousarray(Z[: self.re])
        self.Zf = np.ascontiguousarray(Z[self.re :])
        self.rf = self.Zf.shape[0]
        self.P = np.asarray(P, dtype=float)
        self.rho_g = float(rho_g)
        if not self.rho_g > 0:
            raise ValueError("the quadratic solver needs rho_g > 0 (a positive definite H)")
        lo = np.broadcast_to(np.asarray(lo, dtype=float), (self.rf,))
        hi = np.broadcast_to(np.asarray(hi, dtype=float), (self.rf,))
        self.ib = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
        self.lo, self.hi = lo[self.ib].copy(), hi[self.ib].copy()
        self.C = np.ascontiguousarray(self.Zf[self.ib])
        # null-space method: Z_e' = [Q1 Q2] [R; 0], so g = Q1 R'^-1 b0 + Q2 z meets Z_e g = b0
        # to rounding whatever the conditioning of H (lambda_y 1e8 makes it ~1e13)
        self.Pb, self.N, self._dep = _null_space(self.Ze)
        # N'H N = (Z_f N)'P (Z_f N) + 2 rho_g I, H = Z_f'P Z_f + 2 rho_g I (which of the
        # products is formed how was chosen by measured accuracy and refinement steps over the
        # bench_solver family; docs/solver.md)
        ZfN, ZfPb = self.Zf @ self.N, self.Zf @ self.Pb
        Hr = ZfN.T @ (self.P @ ZfN)  # (not as (S'Z_f N)'(S'Z_f N), P = SS': less accurate)
        Hr = 0.5 * (Hr + Hr.T)
        Hr.flat[:: Hr.shape[0] + 1] += 2.0 * self.rho_g
        self.Lr = _cholesky(Hr)
        if refine_steps is None:
            ev = np.linalg.eigvalsh(Hr) if Hr.size else np.ones(1)
            refine_steps = 1 if ev[-1] < REFINE_COND * ev[0] else REFINE_STEPS
        self.refine_steps = int(refine_steps)
        # N Lr^-T (W = B B'), as the right-side triangular solve B Lr' = N
        self.B = _trsm(1.0, self.Lr, self.N, side=1, lower=1, trans_a=1) if self.N.size else self.N
        self.CB = self.C @ self.B
        W = self.B @ self.B.T
        # the optimum without bounds is g0 = Kb b0 - W q_g, Kb = (I - W H) Pb
        self.HPb = self.Zf.T @ (self.P @ ZfPb) + 2.0 * self.rho_g * self.Pb  # H Pb
        self._ext = (ZfN, ZfPb)  # for extend
        self._finish(W, self.Pb - W @ self.HPb, self.CB @ self.CB.T, self.B @ self.CB.T)
        # warm start over the bounded rows: which previous bounded row each one inherits
        pos = -np.ones(self.rf, dtype=int)
        pos[self.ib] = np.arange(self.ib.size)
        shift = np.arange(self.rf) if w_shift is None else np.asarray(w_shift, dtype=int)
        src = shift[self.ib]
        self._inherit = np.where(src >= 0, pos[np.clip(src, 0, None)], -1)
        self._inherit_src = np.clip(self._inherit, 0, None)
        self._inherit_ok = (self._inherit >= 0).astype(int)
        self.max_steps = 4 * self.ib.size + 20
        self.extendable = self._dep is None
        self.reset()

    def _finish(self, W, Kb, M, WC):
        """Store the per-call operators (C-ordered for matrix-vector products)."""
        self.W = np.ascontiguousarray(W)
        self.Kb = np.ascontiguousarray(Kb)
        self.M = np.ascontiguousarray(0.5 * (M + M.T))
        self.WC = np.ascontiguousarray(WC)
        self.PbT = np.ascontiguousarray(self.Pb.T)
        self._mdiag = float(self.M.diagonal().max(initial=0.0))
        # M's Cholesky factor for the all-rows hold of the feasible start, on first use;
        # False when M is singular (then that start is left to the caller)
        self._LM = None
        self.extendable = False

    def reset(self):
        """Forget the previous active set (cold start)."""
        self._active = np.zeros(self.ib.size, dtype=int)  # +1 upper, -1 lower, 0 free

    # ------------------------------------------------------------------ more columns
    def extend(self, Zw) -> QuadraticQP:
        """This problem with the columns Zw (re + rf, k) appended to Z, from this one's
        factorizations: N gains the k orthonormal columns of [-T; I] (T = Pb Z_e,w; they are
        orthogonal to [N; 0]), N'H N a block row (block Cholesky), W, M, W C' and Kb
        a rank-k term. The warm start is this problem's. ValueError when it does not apply
        (dependent equality rows) or the new block is not positive definite."""
        if not self.extendable:
            raise ValueError("extend needs independent equality rows and a problem built from Z")
        Zw = np.asarray(Zw, dtype=float)
        k, re, ca = Zw.shape[1], self.re, self.c
        Zew, Zfw = Zw[:re], Zw[re:]
        new = object.__new__(QuadraticQP)
        names = ("re", "rf", "P", "rho_g", "ib", "lo", "hi", "max_steps", "refine_steps")
        for name in (*names, "_inherit", "_inherit_src", "_inherit_ok"):
            setattr(new, name, getattr(self, name))
        new._dep, new.c = None, ca + k
        new.Ze = np.hstack([self.Ze, Zew])
        new.Zf = np.hstack([self.Zf, Zfw])
        new.C = np.ascontiguousarray(new.Zf[self.ib])
        # H enters through Z_f E, E = [-T; I] the new null-space directions (Z_f E = Z_f,w -
        # Z_f,a T, no product with the 1e13-conditioned H is formed and differenced)
        ZfN, ZfPb = self._ext
        T = self.Pb @ Zew  # Z_e,a T = Z_e,w
        Rt = _cholesky(np.eye(k) + T.T @ T)  # lower: N2 = E Rt^-T is orthonormal
        ZE = Zfw - ZfPb @ Zew
        PZE = self.P @ ZE
        X12 = _trsolve(Rt, (ZfN.T @ PZE).T).T  # N1' H N2 (N1' E = 0: no rho term)
        X22 = _trsolve(Rt, _trsolve(Rt, ZE.T @ PZE).T).T  # N2' H N2 - 2 rho_g I
        X22 = 0.5 * (X22 + X22.T) + 2.0 * self.rho_g * np.eye(k)
        Y = Zfw.T @ (self.P @ ZfPb)  # rows of H Pb for the new columns
        L21T = _trsolve(self.Lr, X12)
        S = X22 - L21T.T @ L21T
        Ls = _cholesky(0.5 * (S + S.T))
        D = _trsolve(Rt, np.vstack([-T, np.eye(k)]).T).T  # N2
        D[:ca] -= self.B @ L21T
        B2 = _trsolve(Ls, D.T).T  # (N2 - [B L21'; 0]) Ls^-T: the new column block
        K = new.C @ B2
        Ba, Bb = B2[:ca], B2[ca:]
        W = B2 @ B2.T
        W[:ca, :ca] += self.W
        # Kb = Pb - W H Pb: the new W term times H Pb, whose new rows are Y
        Kb = -(B2 @ (Ba.T @ self.HPb + Bb.T @ Y))
        Kb[:ca] += self.Kb
        WC = B2 @ K.T
        WC[:ca] += self.WC
        new.Pb = np.zeros((new.c, re))
        new.Pb[:ca] = self.Pb
        new._finish(W, Kb, self.M + K @ K.T, WC)
        new._active = self._active.copy()
        return new

    # ------------------------------------------------------------------ pieces
    def objective(self, g, v: QPVectors) -> float:
        """Value of 1/2 w'Pw + q'w + const + rho_g ||g||^2 at g (constraints not checked)."""
        w = self.Zf @ g
        return float(0.5 * w @ (self.P @ w) + v.q @ w + v.const + self.rho_g * (g @ g))

    def infeasibility(self, g, v: QPVectors) -> float:
        """Largest violation of Z_e g = b0 and of the bounds (absolute)."""
        u = self.C @ g
        over = max(float((u - self.hi).max(initial=0.0)), float((self.lo - u).max(initial=0.0)))
        return max(_amax(self.Ze @ g - v.b0), over, 0.0)

    def _factor(self, A):
        """Cholesky factor of M's submatrix on the rows A, or None when it is singular (a
        dependent working set: only possible when M itself is not positive definite)."""
        MA = self.M.take(A, 0).take(A, 1)
        L, info = _potrf(MA, lower=1, clean=1)
        if info != 0 or not (L.diagonal().min() ** 2 > MIN_REL_EIG * self._mdiag):
            return None
        return L

    def _hold(self, u0, act):
        """The optimum with the rows in `act` held at their bounds: its multipliers nu (over
        all bounded rows, zero off the working set), C g, and (rows, Cholesky factor of M's
        submatrix, bounds) or None when no row is held; (None, None, None) when that
        submatrix is singular."""
        A = np.flatnonzero(act)
        if not A.size:
            return np.zeros(act.size), u0, None
        L = self._factor(A)
        if L is None:
            return None, None, None
        bnd = np.where(act[A] > 0, self.hi[A], self.lo[A])
        nu = np.zeros(act.size)
        nu[A] = _potrs(L, u0[A] - bnd, lower=1)[0]
        return nu, u0 - self.M @ nu, (A, L, bnd)

    def _feasible_start(self, u0, act):
        """(lambda, C g, rows at a bound, held) of a feasible point g0 - W C' lambda near the
        warm start's optimum: held is the factor tuple of `_hold` when the point is the
        optimum of its working set (False otherwise); None if there is none here."""
        lam, u, fac = self._hold(u0, act)
        if lam is not None:
            tol = 1e-12 * (1.0 + np.abs(u).max(initial=0.0))
            if (u <= self.hi + tol).all() and (u >= self.lo - tol).all():
                return lam, u, act, (fac,)
        else:
            u = u0
        # hold every bounded row at the clipped value (when M is positive definite)
        if self._LM is None:  # factored on first use (the warm start usually avoids it)
            self._LM = self._factor(np.arange(self.ib.size))
            self._LM = False if self._LM is None else self._LM
        if self._LM is False:
            return None
        target = np.clip(u, self.lo, self.hi)
        lam = _potrs(self._LM, u0 - target, lower=1)[0]
        act = np.where(target >= self.hi, 1, np.where(target <= self.lo, -1, 0))
        return lam, u0 - self.M @ lam, act, None

    # ------------------------------------------------------------------ driver
    def solve(self, v: QPVectors, time_limit=None, max_iter=None) -> QPResult | None:
        """Solve one instance: the optimum ('solved'), the current feasible point
        ('time_limit': the deadline or `max_iter` active-set steps ran out) or None when the
        method did not end within its own cap ``max_steps`` or does not apply to this call
        (the caller falls back; the next call then starts cold)."""
        res = self._solve(v, time_limit, max_iter)
        if res is None:
            self.reset()
        return res

    def _solve(self, v, time_limit, max_iter):
        t0 = time.perf_counter()
        cap = self.max_steps if max_iter is None else min(self.max_steps, int(max_iter))
        if self._dep is not None and not self._consistent(v.b0):
            return None  # b0 contradicts the dependent equality rows: infeasible here
        qg = self.Zf.T @ v.q
        g0 = self.Kb @ v.b0 - self.W @ qg
        u0 = self.C @ g0
        act = self._active[self._inherit_src] * self._inherit_ok
        start = self._feasible_start(u0, act)
        if start is None:
            return None
        # the iterate is g0 - W C' lam with C g = ux; `held` (a 1-tuple with the factors)
        # while it is the optimum of the working set `act`, so that it need not be re-solved
        lam, ux, act, held = start
        scale = 1.0 + np.abs(ux).max(initial=0.0)
        WC, hi, lo = self.WC, self.hi, self.lo
        steps = 0
        while True:
            if steps >= cap:
                if cap < self.max_steps:  # the caller's budget, not this method's own cap
                    return self._result(g0 - WC @ lam, v, "time_limit", steps, act, None)
                return None
            steps += 1
            if time_limit is not None and time.perf_counter() - t0 > time_limit:
                return self._result(g0 - WC @ lam, v, "time_limit", steps, act, None)
            if held is not None:
                nu, u, fac = lam, ux, held[0]
                g = g0 - WC @ nu if fac is not None else g0
                pu, stationary = None, True
            else:
                nu, u, fac = self._hold(u0, act)
                if nu is None:
                    return None
                pu = u - ux
                stationary = np.abs(pu).max(initial=0.0) <= 1e-12 * scale
                if stationary:
                    x, g = g0 - WC @ lam, g0 - WC @ nu
                    stationary = np.abs(g - x).max() <= 1e-12 * (1.0 + np.abs(x).max())
            if stationary:
                wrong = act * nu  # must be >= 0 on every held row
                k = int(np.argmin(wrong)) if fac is not None else -1
                if k < 0 or wrong[k] >= -KKT_TOL * (1.0 + np.abs(nu).max()):
                    return self._certified(g, v, steps, act, nu, qg, fac)
                act[k] = 0
                held = None
                continue
            # ratio test: the first free row the step toward the working set's optimum meets
            with np.errstate(divide="ignore", invalid="ignore"):
                ratios = np.where(pu > 0, hi - ux, lo - ux) / pu
            ratios[(act != 0) | (pu == 0)] = np.inf
            j = int(np.argmin(ratios))  # ties: the lowest row
            if ratios[j] < 1.0:
                alpha = max(float(ratios[j]), 0.0)
                lam = lam + alpha * (nu - lam)
                ux = ux + alpha * pu
                act[j] = 1 if pu[j] > 0 else -1
            else:  # a full step: the iterate is the working set's optimum
                lam, ux, held = nu, u, (fac,)

    def _consistent(self, b0) -> bool:
        """Whether b0 satisfies the linear relations of the dependent equality rows."""
        ind, dep, F = self._dep
        r = b0[dep] - F @ b0[ind]
        return _amax(r) <= KKT_TOL * (1.0 + _amax(b0))

    def _certified(self, g, v, steps, act, nu, qg, fac):
        """Refine the optimum of the final active set by iterative refinement on its KKT
        system (at least ``refine_steps``, at most REFINE_MAX: with lambda_y 1e8 H is
        conditioned ~1e13, a step gains 2-3 digits), then check every KKT condition;
        'solved' if they hold, else None (the caller falls back).

        The gradient H g + q_g is formed as Z_f'(P Z_f g + q) + 2 rho_g g at every step: each
        penalty's residual is formed before its weight multiplies it, so the rounding of a
        1e8-weighted term stays in its own stiff directions (with the explicit H, in H g or in
        an update H d, it spreads over all of them: 1e-7 to 1e-4 on u, docs/solver.md).
        """
        C, Ze, b0, q, Zf, P = self.C, self.Ze, v.b0, v.q, self.Zf, self.P
        tol_b0, two_rho = 1.0 + _amax(b0), 2.0 * self.rho_g
        grad = Zf.T @ (P @ (Zf @ g) + q)
        grad += two_rho * g
        Cnu = C.T @ nu if fac is not None else None
        for k in range(REFINE_MAX + 1):
            res = grad if Cnu is None else grad + Cnu  # must lie in range(Z_e')
            r2 = b0 - Ze @ g
            if k >= self.refine_steps:
                u = C @ g
                u_max = _amax(u)
                tol = KKT_TOL * (1.0 + u_max)
                viol = max(
                    float((u - self.hi).max(initial=0.0)), float((self.lo - u).max(initial=0.0))
                )
                eq = _amax(r2)
                mu = -(self.PbT @ res)  # Z_e' mu = -res: the multipliers of Z_e g = b0
                stat = _amax(res + Ze.T @ mu)  # zero iff res lies in range(Z_e')
                ref = 1.0 + _amax(grad - qg) + _amax(qg) + (0.0 if Cnu is None else _amax(Cnu))
                wrong = 0.0 if fac is None else float(np.maximum(-act * nu, 0.0).max())
                signs = wrong <= KKT_TOL * (1.0 + (0.0 if fac is None else _amax(nu)))
                if viol <= tol and signs and eq <= tol * tol_b0 and stat <= KKT_TOL * ref:
                    break
                if k == REFINE_MAX:
                    return None
            d = self.Kb @ r2 - self.W @ res
            if fac is not None:
                A, L, bnd = fac
                dnu = np.zeros(nu.size)
                dnu[A] = _potrs(L, (C @ (g + d))[A] - bnd, lower=1)[0]
                d -= self.WC @ dnu
                nu = nu + dnu
                Cnu = C.T @ nu
            g = g + d
            grad = Zf.T @ (P @ (Zf @ g) + q)
            grad += two_rho * g
        self._active = act.copy()
        # the gap of a KKT point is its complementarity: nu_i (C_i g - bound_i) on held rows
        gap = float(np.abs(nu[fac[0]] * (u[fac[0]] - fac[2])).sum()) if fac else 0.0
        # 1/2 g'H g + q_g'g + const, with H g = grad - q_g
        obj = float(0.5 * (g @ grad) + 0.5 * (qg @ g) + v.const)
        cert = dict(
            pres=max(viol / (1.0 + u_max), eq / tol_b0),
            dres=max(stat / ref, wrong),
            gap=gap / max(1.0, abs(obj)),
        )
        res = self._result(g, v, "solved", steps, act, mu, gap, cert, obj)
        res.info.update(refine_steps=k, infeasibility=max(viol, eq))
        return res

    def _result(self, g, v, status, steps, act, mu, gap=math.inf, cert=None, obj=None):
        return QPResult(
            g=g,
            objective=self.objective(g, v) if obj is None else obj,
            status=status,
            iterations=0,
            face_solves=steps,
            gap=float(gap),
            nu=mu,
            info={"method": "quadratic_active_set", "active_rows": int(np.count_nonzero(act))},
            cert=cert or {},
        )


def _null_space(Ze):
    """(Pb, N, dep) of the equality rows: Pb (c, re) with Z_e Pb b0 = b0 for every consistent
    b0, N an orthonormal basis of the null space of Z_e, and dep None (independent rows) or
    (independent rows, dependent rows, F) with Z_e[dep] = F Z_e[ind]."""
    re, c = Ze.shape
    if not re:
        return np.zeros((c, 0)), np.eye(c), None
    if re <= c:  # Householder QR of Z_e' and its full Q (LAPACK directly: no wrapper checks)
        qr, tau, _, info = _geqrf(Ze.T)
        R1 = np.triu(qr[:re])
        d = np.abs(np.diag(R1))
        if info == 0 and d.min() > MIN_REL_EIG * d.max():
            full = np.zeros((c, c), order="F")
            full[:, :re] = qr
            Qf = _orgqr(full, tau)[0]
            return _trtrs(R1, Qf[:, :re].T, lower=0)[0].T, Qf[:, re:], None
    # dependent rows: Z_e' Pi = Q [R11 R12; 0 0], rank r, Pi the column pivoting
    Qf, Rf, piv = sl.qr(Ze.T, mode="full", pivoting=True)
    d = np.abs(np.diag(Rf))
    r = int(np.count_nonzero(d > MIN_REL_EIG * d.max())) if d.size and d.max() > 0 else 0
    R11, R12 = Rf[:r, :r], Rf[:r, r:]
    Pb = np.zeros((c, re))
    Pb[:, piv[:r]] = _trtrs(R11, Qf[:, :r].T, lower=0)[0].T if r else 0.0
    F = _trtrs(R11, R12, lower=0)[0].T if r else np.zeros((re - r, 0))
    return Pb, Qf[:, r:], (piv[:r], piv[r:], F)


def _trsolve(L, X):
    """L^-1 X for a lower triangular L (LAPACK trtrs; empty sizes allowed)."""
    if not L.size or not X.size:
        return np.zeros((L.shape[0], X.shape[1]))
    return _trtrs(L, X, lower=1)[0]


def _cholesky(S):
    """Lower Cholesky factor of a symmetric positive definite S (ValueError if it is not)."""
    if not S.size:
        return np.zeros(S.shape)
    L, info = _potrf(S, lower=1, clean=1)
    if info != 0:
        raise ValueError("matrix not positive definite")
    return L


def _amax(a) -> float:
    return float(np.abs(a).max()) if np.size(a) else 0.0

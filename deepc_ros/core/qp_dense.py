"""Exact, structure-exploiting solver for the condensed DeePC problem (6.3).

Eliminating u = Uf g, y = Yf g and sigma = Yp g - y_ini leaves a problem in g alone::

    min_g  1/2 w'P w + q'w + const + lam_g ||g||_1 + rho_g ||g||^2
           + sum_k lam_k max_{i in k} |A_i w - b_i|
    s.t.   Z_e g = b0,   lo <= w <= hi,        where w = Z_f g

Z = [Z_e; Z_f] are rows of the Hankel matrix (Z_e: the rows fixed by the past, Up and, for
lambda_y = inf, Yp; Z_f: the rows the cost sees). The groups k are the inf-norms of the
input steps and accelerations and, as groups of one row, the l1 terms of sigma. P, A, the
groups and the bounds are fixed per controller; q, b, b0 change every call.

Two methods share one epigraph form (x = g, t_g >= |g|, s_k >= |A_i w - b_i|):

* ``ipm``: a Mehrotra predictor-corrector interior point method. The epigraph variables
  are eliminated analytically (in a cancellation-free form, see ``_omega``), so each
  iteration factors one dense c x c matrix Dg + Z_f' Omega Z_f plus the re x re Schur
  complement of the equality rows, with iterative refinement on the full Newton system
  (one step, up to three while the residual is above REFINE_TOL); LAPACK potrf/trtrs and
  BLAS syrk/trmm are called directly. Cold start every call (its Newton matrix depends on
  the data only and is factored once): warm-starting from the previous step's (shifted)
  solution took more iterations in the closed loop.
* ``polish``: a primal-dual active-set method. From the IPM's active-set guess (Tapia's
  indicator) it solves the equality-constrained QP of that face by the null-space method
  (rank-revealing QR; the optimal g of DeePC is often not unique, and flat directions keep
  the IPM's point), checks every KKT condition of the full problem and, if one fails, adds
  the violated rows (or, when none is violated, drops those with negative duals). A face
  that passes is the exact optimum (to rounding) with a duality-gap certificate.

Accuracy (docs/solver.md): a certified face satisfies primal feasibility, dual feasibility,
stationarity and the duality gap to ``CERT_TOL``, each relative to its natural scale (the
row sizes, the lambdas, the cost). When no face passes, the interior point point counts as
'solved' only when its own relative residuals and gap are below ``IPM_CERT_TOL`` (its dual
residual is measured against the linear term, a weaker scale, hence the tighter bound);
otherwise it is 'solved_inaccurate' (below ``INACCURATE_TOL``) with its measures in
``QPResult.cert``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sl

#: Relative residuals and duality gap of a 'solved' point (every back-end, solvers.base).
CERT_TOL = 1e-7
#: Relative residuals and duality gap of a 'solved_inaccurate' point (every back-end).
INACCURATE_TOL = 1e-3
#: Relative residuals and duality gap at which the IPM hands over to the polish.
IPM_TOL = 1e-5
#: Merit below which an IPM point counts as 'solved' when no face could be certified (the
#: issue-22 false 'solved' accepted IPM_TOL here: points up to 5e-4 above the optimum).
IPM_CERT_TOL = 1e-8
#: Face solves per polish (one polish after each of the two IPM stages).
MAX_FACES = 6
#: IPM iterations per stage.
IPM_MAX_ITER = 60
#: Relative residual of a Newton direction above which it gets extra refinement steps (up to
#: ``refine_max``): near the optimum one step leaves the dual residual stalling at ~1e-5.
REFINE_TOL = 1e-8


class _Timeout(Exception):
    """Raised inside a solve when the deadline has passed."""


@dataclass
class QPVectors:
    """The per-call data: linear term q (rf), inf-norm offsets b (na), equality rhs b0 (re)."""

    q: np.ndarray
    b: np.ndarray
    b0: np.ndarray
    const: float = 0.0


@dataclass
class QPResult:
    """Solution of one call: g, objective value, status and how it was reached."""

    g: np.ndarray
    objective: float
    status: str  # 'solved' | 'solved_inaccurate' | 'time_limit' | 'failed'
    iterations: int  # IPM iterations
    face_solves: int  # active-set (polish) iterations
    gap: float  # certified duality gap (absolute), inf if not certified
    active: np.ndarray | None = None  # active-set mask of the epigraph rows
    dual_g: np.ndarray | None = None  # -(gradient of the smooth part) in g: |.| <= lam_g
    nu: np.ndarray | None = None  # multipliers of the equality rows Z_e g = b0
    info: dict = field(default_factory=dict)
    cert: dict = field(default_factory=dict)  # relative pres, dres, gap of the point


class CondensedQP:
    """The condensed problem: fixed matrices, factor-free setup, per-call `solve`.

    Z: (re + rf, c) Hankel rows, the first `re` of them equality rows. P: (rf, rf) PSD.
    A: (na, rf) inf-norm rows, grp: (na,) group of each row (0..ng-1), lam: (ng,) > 0.
    lo, hi: (rf,) bounds on w (+-inf: none). lam_g >= 0, rho_g >= 0 (the squared-g option,
    ``DeePCConfig.g_norm = 'l2'``).
    """

    def __init__(
        self,
        Z,
        re,
        P,
        A,
        grp,
        lam,
        lo,
        hi,
        lam_g,
        blocks=None,
        rho_g=0.0,
    ):
        self.Z = np.ascontiguousarray(Z, dtype=float)
        self.r, self.c = self.Z.shape
        self.re = int(re)
        self.rf = self.r - self.re
        self.Ze, self.Zf = self.Z[: self.re], self.Z[self.re :]
        self.ZfT = np.ascontiguousarray(self.Zf.T)
        self.ZeT = np.ascontiguousarray(self.Ze.T)
        self.P = np.asarray(P, dtype=float)
        self.A = np.asarray(A, dtype=float).reshape(-1, self.rf)
        self.na = self.A.shape[0]
        self.grp = np.asarray(grp, dtype=int).reshape(self.na)
        self.lam = np.asarray(lam, dtype=float).reshape(-1)
        self.ng = self.lam.size
        if self.na and (self.grp.min() < 0 or self.grp.max() >= self.ng):
            raise ValueError("group index out of range")
        if np.any(np.bincount(self.grp, minlength=self.ng) == 0):
            raise ValueError("every inf-norm group needs at least one row")
        self.lam_g = float(lam_g)
        self.rho_g = float(rho_g)
        lo = np.broadcast_to(np.asarray(lo, dtype=float), (self.rf,))
        hi = np.broadcast_to(np.asarray(hi, dtype=float), (self.rf,))
        self.iu = np.flatnonzero(np.isfinite(hi))
        self.il = np.flatnonzero(np.isfinite(lo))
        self.hi, self.lo = hi[self.iu].copy(), lo[self.il].copy()
        self.use_g = self.lam_g > 0
        cg = self.c if self.use_g else 0
        sizes = [cg, cg, self.na, self.na, self.iu.size, self.il.size]
        self.bs, off = [], 0
        for s in sizes:
            self.bs.append(slice(off, off + s))
            off += s
        self.m = off
        # Omega (the w-space Hessian of one Newton system) is block diagonal over `blocks`
        # (contiguous row ranges of w that no term couples), which keeps its inverse cheap.
        self.blocks = blocks or [slice(0, self.rf)]
        # rows of A per w block (every row of A lives in exactly one block), group padding
        self._block_rows = []
        supp = self.A != 0
        for b in self.blocks:
            inside = supp[:, b].any(axis=1)
            if np.any(supp[inside][:, : b.start]) or np.any(supp[inside][:, b.stop :]):
                raise ValueError("an inf-norm row spans two blocks of w")
            self._block_rows.append(np.flatnonzero(inside))
        counts = np.bincount(self.grp, minlength=self.ng)
        gmax = int(counts.max()) if self.ng else 0
        self._gpad = np.zeros((self.ng, gmax), dtype=int)
        self._gmask = np.zeros((self.ng, gmax), dtype=bool)
        fill = np.zeros(self.ng, dtype=int)
        for i, k in enumerate(self.grp):
            self._gpad[k, fill[k]] = i
            self._gmask[k, fill[k]] = True
            fill[k] += 1
        # rows of one group must not share columns of A (true for all DeePC groups): the
        # cancellation-free Omega above relies on it
        for k in range(self.ng):
            rows = self._gpad[k, self._gmask[k]]
            if np.any(supp[rows].sum(axis=0) > 1):
                raise ValueError("rows of one inf-norm group must act on different entries of w")
        # per-block constants of _omega: P block, rows of A restricted to the block, their
        # support, the same-group indicator of those rows and the bounded entries
        self._blk = []
        for b, rows in zip(self.blocks, self._block_rows, strict=True):
            gr = self.grp[rows]
            self._blk.append(
                dict(
                    P=np.array(self.P[b, b]),
                    A=np.ascontiguousarray(self.A[rows][:, b]),
                    supp=supp[rows][:, b],
                    same=(gr[:, None] == gr[None, :]).astype(float),
                    bnd=[_in_block(idx, b) for idx in (self.iu, self.il)],
                )
            )
        scale = max(1.0, float(np.abs(self.P).max()) if self.rf else 1.0)
        self.delta = 1e-13 * scale * max(1.0, float(np.abs(self.Z).max()) ** 2)
        self.refine = 1  # refinement steps per Newton solve
        self.refine_max = 3  # at most this many while the residual is above REFINE_TOL
        self._krel = 0.0  # relative diagonal shift the last factorization of K needed
        self._kkt0 = None  # cached Newton solve at the cold start (scaling D = 1)

    # ------------------------------------------------------------------ objective
    def objective(self, g, v: QPVectors) -> float:
        """Exact value of the condensed objective at g (constraints not checked)."""
        w = self.Zf @ g
        f = 0.5 * w @ (self.P @ w) + v.q @ w + v.const
        if self.use_g:
            f += self.lam_g * np.abs(g).sum()
        f += self.rho_g * (g @ g)
        if self.na:
            e = np.abs(self.A @ w - v.b)
            f += self.lam @ _group_max(e, self.grp, self.ng)
        return float(f)

    def infeasibility(self, g, v: QPVectors) -> float:
        """Largest violation of Z_e g = b0 and of the bounds on w (absolute)."""
        w = self.Zf @ g
        out = float(np.abs(self.Ze @ g - v.b0).max()) if self.re else 0.0
        if self.iu.size:
            out = max(out, float((w[self.iu] - self.hi).max()))
        if self.il.size:
            out = max(out, float((self.lo - w[self.il]).max()))
        return max(out, 0.0)

    # ------------------------------------------------------------------ epigraph form
    def _G(self, g, tg, sk, w):
        """G x for x = (g, tg, sk); rows in the block order of self.bs."""
        parts = []
        if self.use_g:
            parts += [g - tg, -g - tg]
        else:
            parts += [np.zeros(0), np.zeros(0)]
        Aw = self.A @ w
        Ss = sk[self.grp]
        parts += [Aw - Ss, -Aw - Ss, w[self.iu], -w[self.il]]
        return np.concatenate(parts)

    def _h(self, v: QPVectors):
        cg = self.c if self.use_g else 0
        return np.concatenate([np.zeros(2 * cg), v.b, -v.b, self.hi, -self.lo])

    def _GT(self, y):
        """G' y split as (g, tg, sk) parts."""
        y1, y2, y3, y4, y5, y6 = (y[b] for b in self.bs)
        wv = self.A.T @ (y3 - y4)
        wv[self.iu] += y5
        wv[self.il] -= y6
        gg = self.ZfT @ wv
        if self.use_g:
            gg += y1 - y2
            tg = -y1 - y2
        else:
            tg = np.zeros(0)
        sk = -np.bincount(self.grp, y3 + y4, minlength=self.ng)
        return gg, tg, sk

    # ------------------------------------------------------------------ IPM
    def _omega(self, D3, D4, D5, D6):
        """w-space Hessian of the Newton system after eliminating the epigraph variables.

        Per group k the elimination of s_k leaves diag(a) - b b'/sum(a) (a = D3 + D4,
        b = D4 - D3) on its rows. Near the optimum a is huge where both sides of a row are
        active, and the plain formula cancels catastrophically; it is evaluated here as
        diag(4 D3 D4 / a) + sum_i a_i (c_i e_i - m)(c_i e_i - m)' with c = b / a and
        m = sum_j (a_j / sum a) c_j e_j: a sum of PSD terms without cancellation.
        Returns the diagonal blocks of Omega (one per w block), T = sum(a) and b.
        """
        blocks = []
        if self.na:
            a = D3 + D4
            bq = D4 - D3
            T = np.bincount(self.grp, a, minlength=self.ng)
            dsing = 4.0 * D3 * D4 / a
            cc = bq / a
            apad = np.where(self._gmask, a[self._gpad], 0.0)
            pre = np.cumsum(apad, axis=1) - apad
            suf = np.cumsum(apad[:, ::-1], axis=1)[:, ::-1] - apad
            others = np.zeros(self.na)
            others[self._gpad[self._gmask]] = (pre + suf)[self._gmask]
            tot = others + a
            coef = cc * others / tot
            wc = a / tot * cc
        else:
            T, bq = np.zeros(0), np.zeros(0)
        for rows, k in zip(self._block_rows, self._blk, strict=True):
            Ob = k["P"].copy()
            if rows.size:
                Ab = k["A"]
                # Y: rows of sqrt(a_i) (c_i e_i - m) restricted to the block (m: group mean)
                Yb = np.where(
                    k["supp"], coef[rows, None] * Ab, -(k["same"] @ (wc[rows, None] * Ab))
                )
                Ob += (Ab.T * dsing[rows]) @ Ab + (Yb.T * a[rows]) @ Yb
            for (sel, j), d in zip(k["bnd"], (D5, D6), strict=True):
                if sel.size:
                    Ob[j, j] += d[sel]
            blocks.append(Ob)
        return blocks, T, bq

    def _factor(self, D):
        """Factor the reduced Newton matrix for scaling D = z/s; return a solve function."""
        c, re = self.c, self.re
        D1, D2, D3, D4, D5, D6 = (D[b] for b in self.bs)
        if self.use_g:
            atg = D1 + D2
            Dg = 4.0 * D1 * D2 / atg
            bt = D2 - D1
        else:
            atg = bt = None
            Dg = np.zeros(c)
        Dg = Dg + (self.delta + 2.0 * self.rho_g)
        Oms, T, bq = self._omega(D3, D4, D5, D6)
        Zf, ZeT, A, grp, ng = self.Zf, self.ZeT, self.A, self.grp, self.ng
        ZfT = self.ZfT
        # K = Dg + Zf' Omega Zf, accumulated in place (lower triangle) by BLAS syrk
        K = None
        for b, Ob in zip(self.blocks, Oms, strict=True):
            Cb = _trmm_lt(_chol(Ob)[0], Zf[b])  # L' Zf[b], so Zf' Ob Zf = Cb' Cb
            if K is None:
                K = _syrk(1.0, Cb, trans=1, lower=1)
            else:
                K = _syrk(1.0, Cb, beta=1.0, c=K, trans=1, lower=1, overwrite_c=1)
        if K is None:
            K = np.zeros((c, c))
        K.flat[:: c + 1] += Dg
        # near the optimum K is often PD only to rounding: start from the last shift needed
        Lk, self._krel = _chol(K, self._krel)
        if re:  # Schur complement Ze K^-1 Ze' = X'X with X = L^-1 Ze'
            X = _trtrs(Lk, ZeT, lower=1)[0]
            Ls = _chol(_syrk(1.0, X, trans=1, lower=1))[0]
            XT = np.ascontiguousarray(X.T)

        def solve_g(rt, rnu):
            # K^-1 rt, then the correction K^-1 Ze' dnu = L^-T (X dnu): one full solve
            y = _trtrs(Lk, rt, lower=1)[0]
            if not re:
                return _trtrs(Lk, y, lower=1, trans=1)[0], np.zeros(0)
            dnu = _potrs(Ls, XT @ y - rnu, lower=1)[0]
            return _trtrs(Lk, y - X @ dnu, lower=1, trans=1)[0], dnu

        def kkt(rx_g, rx_tg, rx_sk, rnu):
            rt = rx_g
            if self.use_g:
                rt = rt - bt / atg * rx_tg
            if self.na:
                rt = rt - ZfT @ (A.T @ ((rx_sk / T)[grp] * bq))
            dg, dnu = solve_g(rt, rnu)
            dtg = (rx_tg - bt * dg) / atg if self.use_g else np.zeros(0)
            if self.na:
                dsk = (rx_sk - np.bincount(grp, bq * (A @ (Zf @ dg)), minlength=ng)) / T
            else:
                dsk = np.zeros(0)
            return dg, dtg, dsk, dnu

        return kkt

    def ipm(self, v: QPVectors, deadline=None, tol=1e-8, max_iter=60, start=None):
        """Mehrotra predictor-corrector from a cold (or given) start.

        Returns (x, s, z, nu, info) with x = (g, tg, sk); info has 'iterations', 'status'
        ('solved' when the relative residuals and gap are below tol, else 'max_iter',
        'stalled' or 'time_limit'), 'pres', 'dres', 'gap'.
        """
        c, m, re = self.c, self.m, self.re
        h = self._h(v)
        Zf, Ze, ZfT, ZeT, P = self.Zf, self.Ze, self.ZfT, self.ZeT, self.P
        cg = c if self.use_g else 0
        qtg = np.full(cg, self.lam_g)
        self._krel = 0.0  # diagonal shift K needed (see _factor); per call: deterministic
        if start is None:
            if self._kkt0 is None:  # the starting point's Newton matrix depends on data only
                self._krel = 0.0
                self._kkt0 = self._factor(np.ones(m))
            kkt0 = self._kkt0
            hg, htg, hsk = self._GT(h)
            g, tg, sk, nu = kkt0(hg, htg, hsk, v.b0)
            s = h - self._G(g, tg, sk, Zf @ g)
            wg, wtg, wsk, nu = kkt0(-(ZfT @ v.q), -qtg, -self.lam, np.zeros(re))
            z = self._G(wg, wtg, wsk, Zf @ wg)
            for vec in (s, z):
                a = -vec.min() if m else 0.0
                if a >= -1e-8 * max(1.0, np.abs(vec).max() if m else 1.0):
                    vec += 1.0 + a
        else:
            g, tg, sk, s, z, nu = (np.array(a, dtype=float) for a in start)
        nrm_q = max(1.0, float(np.abs(v.q).max()) if v.q.size else 0.0, self.lam_g)
        nrm_q = max(nrm_q, float(self.lam.max()) if self.ng else 0.0)
        nrm_h = max(1.0, float(np.abs(h).max()) if m else 0.0)
        nrm_h = max(nrm_h, float(np.abs(v.b0).max()) if re else 0.0)
        info = dict(status="max_iter", iterations=0)
        best = None
        prev_sz = None
        t_last = time.perf_counter()
        for it in range(max_iter + 1):
            w = Zf @ g
            Pw = P @ w
            rG = self._G(g, tg, sk, w) + s - h
            rp = Ze @ g - v.b0
            zg, ztg, zsk = self._GT(z)
            rd_g = zg + ZfT @ (Pw + v.q) + ZeT @ nu + 2.0 * self.rho_g * g
            rd_tg = qtg + ztg
            rd_sk = self.lam + zsk
            mu = s @ z / max(m, 1)
            gg = self.rho_g * (g @ g)
            pobj = 0.5 * w @ Pw + gg + v.q @ w + qtg @ tg + self.lam @ sk + v.const
            dobj = -0.5 * w @ Pw - gg - h @ z - v.b0 @ nu + v.const
            pres = max(_amax(rG), _amax(rp)) / nrm_h
            dres = max(_amax(rd_g), _amax(rd_tg), _amax(rd_sk)) / nrm_q
            gap = abs(pobj - dobj) / max(1.0, abs(pobj))
            merit = max(pres, dres, gap)
            if best is None or merit < best[0]:
                best = (merit, it, (g, tg, sk, s, z, nu), dict(pres=pres, dres=dres, gap=gap))
                best[3]["prev_sz"] = prev_sz
            prev_sz = (s, z)
            if merit < tol:
                info["status"] = "solved"
                break
            if it == max_iter:
                break
            if best[1] < it - 4 and merit > 10 * best[0]:
                info["status"] = "stalled"  # rounding dominates: keep the best iterate
                break
            now = time.perf_counter()
            if deadline is not None and now + (now - t_last) > deadline:
                info["status"] = "time_limit"  # the next iteration would not finish in time
                break
            t_last = now
            if m == 0:  # an equality-constrained QP: one Newton step is exact
                kkt = self._factor(np.zeros(0))
                dg, dtg, dsk, dnu = kkt(-rd_g, -rd_tg, -rd_sk, -rp)
                g, nu = g + dg, nu + dnu
                continue
            kkt = self._factor(z / s)

            def lin0(e_g, e_tg, e_sk, e_p, e_G, rc, kkt=kkt, s=s, z=z):
                q1 = (z * e_G - rc) / s
                vg, vtg, vsk = self._GT(q1)
                dg, dtg, dsk, dnu = kkt(-e_g - vg, -e_tg - vtg, -e_sk - vsk, -e_p)
                ds = -e_G - self._G(dg, dtg, dsk, Zf @ dg)
                dz = (-rc - z * ds) / s
                return [dg, dtg, dsk, dnu, ds, dz]

            def lin(e_g, e_tg, e_sk, e_p, e_G, rc, s=s, z=z):
                # iterative refinement on the full Newton system (exact operators)
                # (self.refine steps, then more while the residual is above REFINE_TOL)
                d = lin0(e_g, e_tg, e_sk, e_p, e_G, rc)
                for k in range(max(self.refine, self.refine_max)):
                    dg, dtg, dsk, dnu, ds, dz = d
                    r_g, r_tg, r_sk = self._GT(dz)
                    r_g = r_g + ZfT @ (P @ (Zf @ dg)) + ZeT @ dnu + e_g
                    r_g += 2.0 * self.rho_g * dg
                    r_tg = r_tg + e_tg
                    r_sk = r_sk + e_sk
                    r_p = Ze @ dg + e_p
                    r_G = self._G(dg, dtg, dsk, Zf @ dg) + ds + e_G
                    r_c = z * ds + s * dz + rc
                    if k >= self.refine:
                        res = max(_amax(r_g), _amax(r_tg), _amax(r_sk)) / nrm_q
                        if max(res, _amax(r_p) / nrm_h, _amax(r_G) / nrm_h) < REFINE_TOL:
                            break
                    corr = lin0(r_g, r_tg, r_sk, r_p, r_G, r_c)
                    d = [a + b for a, b in zip(d, corr, strict=True)]
                return d

            da = lin(rd_g, rd_tg, rd_sk, rp, rG, s * z)
            a_aff = min(_max_step(s, da[4]), _max_step(z, da[5]))
            mu_aff = (s + a_aff * da[4]) @ (z + a_aff * da[5]) / m
            sigma = min(1.0, (mu_aff / mu) ** 3)
            dg, dtg, dsk, dnu, ds, dz = lin(
                rd_g, rd_tg, rd_sk, rp, rG, s * z + da[4] * da[5] - sigma * mu
            )
            alpha = min(1.0, 0.99 * min(_max_step(s, ds), _max_step(z, dz)))
            g, tg, sk, nu = g + alpha * dg, tg + alpha * dtg, sk + alpha * dsk, nu + alpha * dnu
            s, z = s + alpha * ds, z + alpha * dz
            if not (np.all(np.isfinite(g)) and np.all(np.isfinite(z))):
                info["status"] = "stalled"
                break
        info["iterations"] = it
        x = best[2]
        info.update(best[3])
        return x, info

    # ------------------------------------------------------------------ active set
    def active_from_ipm(self, x, prev_sz=None):
        """Active-set guess from an interior iterate.

        Scale-free rule (Tapia's indicator): a row is active when its slack shrank faster
        than its dual over the last iteration. Without a previous iterate: slack below dual.
        """
        g, tg, sk, s, z, nu = x
        if prev_sz is not None:
            W = s / prev_sz[0] < z / prev_sz[1]
        else:
            W = s < z
        e = self.A @ (self.Zf @ g) - 0.0 if self.na else None
        return self._repair(W, g, sk, e)

    def _repair(self, W, g=None, sk=None, e=None):
        """Make a mask usable: each g_i and each inf-norm group has an active row."""
        W = W.copy()
        if self.use_g:
            b1, b2 = self.bs[0], self.bs[1]
            none = ~(W[b1] | W[b2])
            if none.any():
                gg = np.zeros(self.c) if g is None else g
                W[b1] |= none & (gg >= 0)
                W[b2] |= none & (gg < 0)
        if self.na:
            b3, b4 = self.bs[2], self.bs[3]
            act = W[b3] | W[b4]
            has = np.bincount(self.grp, act, minlength=self.ng) > 0
            if not has.all():
                ee = np.zeros(self.na) if e is None else e
                for k in np.flatnonzero(~has):
                    rows = np.flatnonzero(self.grp == k)
                    i = rows[np.argmax(np.abs(ee[rows]))]
                    if ee[i] >= 0:
                        W[b3.start + i] = True
                    else:
                        W[b4.start + i] = True
        return W

    def face(self, W, v: QPVectors, g_ref=None):
        """Solve the equality-constrained QP of the face W; return the full primal-dual point.

        Returns (g, x, z, nu) where x = (g, tg, sk) and z the duals of all epigraph rows,
        or None when the face's KKT system is singular.
        """
        c, re, rf, na = self.c, self.re, self.rf, self.na
        Zf, A, grp, ng = self.Zf, self.A, self.grp, self.ng
        if self.use_g:
            a1, a2 = W[self.bs[0]], W[self.bs[1]]
            S = np.flatnonzero(a1 ^ a2)
            sS = np.where(a1[S], 1.0, -1.0)
        else:
            S = np.arange(c)
            sS = np.zeros(c)
        a3, a4 = W[self.bs[2]], W[self.bs[3]]
        a5, a6 = W[self.bs[4]], W[self.bs[5]]
        both = a3 & a4
        act = a3 | a4
        zero_grp = np.bincount(grp, both, minlength=ng) > 0 if na else np.zeros(0, bool)
        sig = np.where(a3, 1.0, -1.0)
        # representative row of each nonzero group: its first active row
        rep = np.full(ng, -1)
        if na:
            cand = np.flatnonzero(act & ~zero_grp[grp])
            first = np.unique(grp[cand], return_index=True)
            rep[first[0]] = cand[first[1]]
        nz = np.flatnonzero(~zero_grp) if na else np.zeros(0, int)
        if np.any(rep[nz] < 0):
            return None
        ties = np.flatnonzero(act & ~zero_grp[grp]) if na else np.zeros(0, int)
        ties = ties[rep[grp[ties]] != ties]
        zrows = np.flatnonzero(act & zero_grp[grp]) if na else np.zeros(0, int)
        iu_a, il_a = self.iu[a5], self.il[a6]
        # constraint rows on w: E w = d
        E_parts, d_parts = [], []
        if ties.size:
            r_ = rep[grp[ties]]
            E_parts.append(sig[ties, None] * A[ties] - sig[r_, None] * A[r_])
            d_parts.append(sig[ties] * v.b[ties] - sig[r_] * v.b[r_])
        if zrows.size:
            E_parts.append(A[zrows])
            d_parts.append(v.b[zrows])
        nb = iu_a.size + il_a.size
        if nb:
            Eb = np.zeros((nb, rf))
            Eb[np.arange(iu_a.size), iu_a] = 1.0
            Eb[iu_a.size + np.arange(il_a.size), il_a] = 1.0
            E_parts.append(Eb)
            d_parts.append(np.concatenate([self.hi[a5], self.lo[a6]]))
        E = np.vstack(E_parts) if E_parts else np.zeros((0, rf))
        d = np.concatenate(d_parts) if d_parts else np.zeros(0)
        ZfS = Zf[:, S]
        # linear term: q, the representatives' inf-norm costs, lam_g sign(g)
        aw = v.q.copy()
        if nz.size:
            r_ = rep[nz]
            aw += (self.lam[nz] * sig[r_]) @ A[r_]
        f = ZfS.T @ aw + self.lam_g * sS
        H = ZfS.T @ (self.P @ ZfS)
        H.flat[:: S.size + 1] += 2.0 * self.rho_g
        C = np.vstack([self.Ze[:, S], E @ ZfS])
        rhs_c = np.concatenate([v.b0, d])
        g_ref = np.zeros(c) if g_ref is None else g_ref
        sol = _kkt_solve(H, C, -f, rhs_c, g_ref[S])
        if sol is None:
            return None
        gS, pi = sol
        g = np.zeros(c)
        g[S] = gS
        # ---- multipliers of the epigraph rows
        nu = pi[:re]
        p_t = pi[re : re + ties.size]
        p_z = pi[re + ties.size : re + ties.size + zrows.size]
        p_b = pi[re + ties.size + zrows.size :]
        alpha = np.zeros(na)
        if na:
            alpha[ties] = p_t
            tie_sum = np.bincount(grp[ties], p_t, minlength=ng)
            alpha[rep[nz]] = self.lam[nz] - tie_sum[nz]
        z3 = np.where(a3 & ~zero_grp[grp], alpha, 0.0) if na else np.zeros(0)
        z4 = np.where(a4 & ~zero_grp[grp], alpha, 0.0) if na else np.zeros(0)
        if zrows.size:
            yz = np.zeros(na)
            yz[zrows] = p_z
            one3 = a3 & ~a4 & zero_grp[grp]
            one4 = a4 & ~a3 & zero_grp[grp]
            bz = both & zero_grp[grp]
            z3 = z3 + np.where(one3, yz, 0.0) + np.where(bz, np.maximum(yz, 0.0), 0.0)
            z4 = z4 + np.where(one4, -yz, 0.0) + np.where(bz, np.maximum(-yz, 0.0), 0.0)
            used = np.bincount(grp, np.where(zero_grp[grp], z3 + z4, 0.0), minlength=ng)
            nboth = np.bincount(grp, bz, minlength=ng)
            extra = np.where(zero_grp, (self.lam - used) / np.maximum(nboth, 1), 0.0)
            z3 = z3 + np.where(bz, 0.5 * extra[grp], 0.0)
            z4 = z4 + np.where(bz, 0.5 * extra[grp], 0.0)
        z5 = np.zeros(self.iu.size)
        z6 = np.zeros(self.il.size)
        z5[a5] = p_b[: iu_a.size]
        z6[a6] = -p_b[iu_a.size :]
        # duals of the |g| rows from stationarity in g
        w = Zf @ g
        theta = A.T @ (z3 - z4)
        theta[self.iu] += z5
        theta[self.il] -= z6
        vv = -(self.ZfT @ (self.P @ w + v.q + theta) + self.ZeT @ nu + 2.0 * self.rho_g * g)
        if self.use_g:
            z1 = np.where(a1 & a2, 0.5 * (self.lam_g + vv), np.where(a1, self.lam_g, 0.0))
            z2 = np.where(a1 & a2, 0.5 * (self.lam_g - vv), np.where(a2, self.lam_g, 0.0))
            tg = np.zeros(c)
            tg[S] = sS * gS  # not |g|: a sign change must show up as a violated row
        else:
            z1 = z2 = tg = np.zeros(0)
        e = A @ w - v.b
        sk = np.zeros(ng)
        if nz.size:
            sk[nz] = sig[rep[nz]] * e[rep[nz]]
        z = np.concatenate([z1, z2, z3, z4, z5, z6])
        return dict(g=g, tg=tg, sk=sk, z=z, nu=nu, e=e, w=w, vv=vv, S=S, sS=sS)

    def check(self, F, v: QPVectors):
        """KKT check of a face point: (ok, new active set, certified gap, violation)."""
        g, tg, sk, z, nu = F["g"], F["tg"], F["sk"], F["z"], F["nu"]
        h = self._h(v)
        s = h - self._G(g, tg, sk, F["w"])
        # scales: slacks against the size of the rows, duals against the lambdas
        row_scale = 1.0 + np.abs(h)
        zs = np.ones(self.m)
        if self.use_g:
            zs[self.bs[0]] = zs[self.bs[1]] = self.lam_g
        if self.na:
            zs[self.bs[2]] = zs[self.bs[3]] = self.lam[self.grp]
        zmax = max(1.0, float(np.abs(z).max()) if self.m else 1.0)
        zs[self.bs[4]] = zs[self.bs[5]] = zmax
        # stationarity on the support (the face solve leaves a residual if the face is wrong)
        if self.use_g:
            sup = F["S"]
            sres = (
                float(np.abs(F["vv"][sup] - self.lam_g * F["sS"]).max() / self.lam_g)
                if sup.size
                else 0.0
            )
        else:
            sres = float(np.abs(F["vv"]).max() / max(1.0, float(np.abs(self.ZfT @ v.q).max())))
        pviol = (-s / row_scale).max() if self.m else 0.0
        dviol = (-z / zs).max() if self.m else 0.0
        obj = self.objective(g, v)
        # dual objective (valid when stationarity holds, which the face enforces)
        w = F["w"]
        dobj = -0.5 * w @ (self.P @ w) - self.rho_g * (g @ g)
        dobj += -h @ np.maximum(z, 0.0) - v.b0 @ nu + v.const
        gap = obj - dobj
        eq = float(np.abs(self.Ze @ g - v.b0).max()) if self.re else 0.0
        eqs = 1.0 + (float(np.abs(v.b0).max()) if self.re else 0.0)
        viol = max(pviol, dviol, eq / eqs, sres)
        cert = dict(
            pres=float(max(pviol, eq / eqs, 0.0)),
            dres=float(max(dviol, sres, 0.0)),
            gap=float(abs(gap) / max(1.0, abs(obj))),
        )
        ok = max(cert.values()) <= CERT_TOL
        # primal-dual active set update
        Wn = (z / zs > -CERT_TOL) & (s / row_scale < CERT_TOL)
        Wn |= s / row_scale < -CERT_TOL
        Wn &= ~(z / zs < -CERT_TOL)
        return ok, Wn, gap, viol, obj, cert

    def polish(self, W, v: QPVectors, max_faces=MAX_FACES, deadline=None, g_ref=None):
        """Active-set iterations from the mask W; (best face dict or None, faces used).

        The best face has the key 'certified' when it passed the KKT check.
        """
        seen = set()
        best = None
        t_last = time.perf_counter()
        for k in range(max_faces):
            now = time.perf_counter()
            if deadline is not None and now + (now - t_last) > deadline:
                raise _Timeout(best)  # the next face solve would not finish in time
            t_last = now
            key = np.packbits(W).tobytes()
            if key in seen:  # cycling: give up on this start
                return best, k
            seen.add(key)
            F = self.face(W, v, g_ref)
            if F is None:
                return best, k + 1
            g_ref = F["g"]
            ok, Wn, gap, viol, obj, cert = self.check(F, v)
            F.update(gap=gap, viol=viol, obj=obj, W=W, cert=cert)
            if best is None or viol < best["viol"]:
                best = F
            if ok:
                F["certified"] = True
                return F, k + 1
            adds = Wn & ~W
            # add-first: while rows are violated only add them (dropping at the same time
            # makes the primal-dual active-set method oscillate on these degenerate faces)
            W = self._repair(W | adds if adds.any() else Wn, F["g"], F["sk"], F["e"])
        return best, max_faces

    # ------------------------------------------------------------------ driver
    def solve(self, v: QPVectors, time_limit=None, max_iter=None):
        """Solve one instance: IPM to moderate accuracy, then certified active-set polish.

        If no face passes, the IPM goes on to IPM_CERT_TOL and the polish is tried again.
        Status 'solved': a face passed the KKT check, or the IPM's merit is below
        IPM_CERT_TOL; 'solved_inaccurate': the best point's merit is below INACCURATE_TOL;
        'time_limit': the deadline or `max_iter` (IPM iterations plus face solves, a
        deterministic cap) ran out first, g is the best finite point so far; 'failed'
        otherwise. ``cert`` holds the relative residuals and gap of the returned point.
        """
        t0 = time.perf_counter()
        deadline = None if time_limit is None else t0 + time_limit
        work = 2 * (IPM_MAX_ITER + MAX_FACES) if max_iter is None else int(max_iter)
        faces = iters = 0
        info = {}
        best = None
        try:
            start = None
            for stage, tol in enumerate((IPM_TOL, IPM_CERT_TOL)):
                if work - iters - faces <= 0:
                    break
                x, ipm_info = self.ipm(
                    v,
                    deadline=deadline,
                    tol=tol,
                    max_iter=min(IPM_MAX_ITER, work - iters - faces),
                    start=start,
                )
                iters += ipm_info["iterations"]
                info[f"ipm{stage}"] = {
                    k: ipm_info[k] for k in ("status", "iterations", "pres", "dres", "gap")
                }
                best = self._ipm_point(x, v, ipm_info)
                if ipm_info["status"] == "time_limit":
                    raise _Timeout(best)
                W = self.active_from_ipm(x, ipm_info.get("prev_sz"))
                F, k = self.polish(
                    W,
                    v,
                    max_faces=min(MAX_FACES, work - iters - faces),
                    deadline=deadline,
                    g_ref=x[0],
                )
                faces += k
                if F is not None and F.get("certified"):
                    return self._result(F, v, "solved", iters, faces, info)
                if best["merit"] <= IPM_CERT_TOL or ipm_info["status"] not in (
                    "solved",
                    "max_iter",
                ):
                    break  # accurate enough, or the IPM cannot get more accurate
                start = x
            merit = best["merit"] if best is not None else math.inf
            if merit <= IPM_CERT_TOL:
                status = "solved"
            elif work - iters - faces <= 0:
                status = "time_limit"  # the iteration budget ran out first
            else:
                status = "solved_inaccurate" if merit <= INACCURATE_TOL else "failed"
            if best is None:
                best = dict(g=np.zeros(self.c), cert={})
            return self._result(best, v, status, iters, faces, info)
        except _Timeout as exc:
            # best iterate: a (nearly) feasible face if the polish had one, else the IPM's
            face = exc.args[0] if exc.args else None
            B = face if face is not None and face.get("viol", math.inf) < 1e-6 else best
            if B is None:
                B = dict(g=np.zeros(self.c))
            return self._result(B, v, "time_limit", iters, faces, info)

    def _ipm_point(self, x, v, ipm_info):
        g = x[0]
        cert = {k: float(ipm_info[k]) for k in ("pres", "dres", "gap")}
        merit = max(cert.values())
        return dict(g=g, W=None, gap=math.inf, merit=merit, nu=x[5], cert=cert)

    def _result(self, F, v, status, iters, faces, info):
        g = np.asarray(F["g"], dtype=float)
        if not np.all(np.isfinite(g)):
            g = np.zeros(self.c)
            status = "failed"
        obj = self.objective(g, v)
        gap = F.get("gap", math.inf)
        if "merit" in F and math.isfinite(F["merit"]):  # IPM point: its relative gap
            gap = F["cert"]["gap"] * max(1.0, abs(obj))
        return QPResult(
            g=g,
            objective=obj,
            status=status,
            iterations=iters,
            face_solves=faces,
            gap=float(gap),
            active=F.get("W"),
            dual_g=F.get("vv"),
            nu=F.get("nu"),
            info=info,
            cert=dict(F.get("cert", {})),
        )


# ---------------------------------------------------------------------- helpers
def _amax(a) -> float:
    return float(np.abs(a).max()) if a.size else 0.0


def _max_step(v, dv) -> float:
    neg = dv < 0
    if not neg.any():
        return 1.0
    return min(1.0, float((-v[neg] / dv[neg]).min()))


def _in_block(idx, b):
    """(positions in idx of the entries inside slice b, those entries relative to b)."""
    sel = np.flatnonzero((idx >= b.start) & (idx < b.stop))
    return sel, idx[sel] - b.start


def _group_max(e, grp, ng):
    out = np.zeros(ng)
    np.maximum.at(out, grp, e)
    return out


_potrf, _potrs, _trtrs = sl.lapack.get_lapack_funcs(("potrf", "potrs", "trtrs"), dtype=float)
_syrk, _trmm = sl.blas.get_blas_funcs(("syrk", "trmm"), dtype=float)


def _trmm_lt(L, B):
    """L' B for a lower triangular L (BLAS trmm)."""
    return _trmm(1.0, L, B, lower=1, trans_a=1)


def _chol(M, rel=0.0):
    """Lower Cholesky factor (zero upper triangle) of a PSD matrix, shifted just enough to be PD.

    Only the lower triangle of M is read. The diagonal shift starts at `rel` (relative to
    the largest diagonal entry) and grows by 100x until the factorization succeeds; returns
    (L, relative shift used). The shift only perturbs a Newton direction (the residuals are
    always evaluated exactly), so it never changes the point the methods converge to.
    """
    n = M.shape[0]
    if n == 0:
        return np.zeros((0, 0)), rel
    scale = max(float(np.abs(np.diagonal(M)).max()), 1e-300)
    for _ in range(8):
        if rel == 0.0:
            Mk = M
        else:
            Mk = M.copy()
            Mk.flat[:: n + 1] += rel * scale
        L, info = _potrf(Mk, lower=1, clean=1)
        # a NaN/inf anywhere in the lower triangle reaches the diagonal of L
        if info == 0 and np.all(np.isfinite(np.diagonal(L))):
            return L, rel
        rel = 1e-14 if rel == 0.0 else rel * 100.0
    raise np.linalg.LinAlgError("matrix is not positive semidefinite")


def _kkt_solve(H, C, rhs_x, rhs_c, x_ref):
    """Solve the face problem min 1/2 x'Hx - rhs_x'x s.t. C x = rhs_c by the null-space method.

    Returns (x, pi) with H x + C' pi = rhs_x (pi: least-squares multipliers). A rank-revealing
    QR of C' handles dependent constraints; along directions where the objective is flat
    on the face (the optimal g of DeePC is often not unique), x keeps the component of x_ref,
    so the point is well defined and close to the previous one.
    """
    n, k = H.shape[0], C.shape[0]
    if k:
        Q, R, piv = sl.qr(C.T, pivoting=True, check_finite=False)
        dR = np.abs(np.diag(R))
        rho = int(np.sum(dR > 1e-11 * max(float(dR[0]) if dR.size else 0.0, 1e-300)))
    else:
        Q, R, piv, rho = np.eye(n), np.zeros((n, 0)), np.zeros(0, int), 0
    Qr, N = Q[:, :rho], Q[:, rho:]
    R11 = R[:rho, :rho]
    t = sl.solve_triangular(R11, rhs_c[piv[:rho]], trans="T", check_finite=False)
    x = Qr @ t
    if N.shape[1]:
        Hn = N.T @ H @ N
        b = N.T @ (rhs_x - H @ x)
        y = N.T @ x_ref
        lam, V = np.linalg.eigh(0.5 * (Hn + Hn.T))
        keep = lam > 1e-11 * max(float(lam[-1]) if lam.size else 0.0, 1e-300)
        yv = V.T @ y
        yv[keep] = (V[:, keep].T @ b) / lam[keep]
        x = x + N @ (V @ yv)
    pi = np.zeros(k)
    if rho:
        pi[piv[:rho]] = sl.solve_triangular(R11, Qr.T @ (rhs_x - H @ x), check_finite=False)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(pi))):
        return None
    return x, pi

"""Do PyPI QP libraries solve DeePC (6.3) faster than our dense solver at the same accuracy?

The closed-loop instances of ``bench_solver`` (the dense solver drives the loop) are recorded
and replayed, in order, through PIQP (dense and sparse), proxsuite (dense ProxQP, warm-started
from the previous result) and DAQP (proximal dual active set, workspace reused), each in one
or more formulations built from the matrices of ``CondensedQP`` (the problem in g):

* ``epi``   x = (g, t_g, s_k): |g| <= t_g, |A_i w - b_i| <= s_k, w = Z_f g (dense in g);
* ``split`` x = (g+, g-, s_k), g = g+ - g-, g+- >= 0 as simple bounds;
* ``lift``  x = (g, w, t_g, s_k) with Z_f g - w = 0 as equality rows: the sparse,
  un-condensed form (the Hankel rows are the only dense block);
* ``lift-split`` x = (g+, g-, w, s_k).

Times cover the per-call vector update plus the library call (matrices built once). Cost
gaps are relative to a high-accuracy Clarabel solve (bench_solver.clarabel_reference), the
cost evaluated with DeePC.cost_of; 'eq' is the largest violation of U_p g = u_ini.

Run:  PYTHONPATH=<dir with piqp, daqp, proxsuite> OPENBLAS_NUM_THREADS=1 \
      .venv/bin/python benchmarks/bench_qp_libs.py [--steps N] [--sizes m545_2dof,0]
      [--only piqp-dense-split,...] [--ref-every K]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import numpy as np
import scipy.sparse as sp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_solver as bs  # noqa: E402

from deepc_ros.core.deepc import DeePC  # noqa: E402

#: The versions measured (README, issue 3 note).
PINS = {"piqp": "piqp==0.6.4", "daqp": "daqp==0.11.0", "proxsuite": "proxsuite==0.8.0"}
BIG = 1e20  # "infinite" bound for libraries that want finite numbers


# ---------------------------------------------------------------------- formulations
class Form:
    """min 1/2 x'Hx + f'x  s.t.  Aeq x = beq,  l <= C x <= u,  xl <= x <= xu.

    Built once from a CondensedQP; ``vectors(v)`` gives (f, beq, l, u) for one call and
    ``g_of(x)`` recovers g.
    """

    def __init__(self, qp, kind):
        self.kind = kind
        Zf, Ze, P, A = qp.Zf, qp.Ze, qp.P, qp.A
        c, rf, na, ng = qp.c, qp.rf, qp.na, qp.ng
        S = sp.csr_matrix((np.ones(na), (np.arange(na), qp.grp)), shape=(na, ng))
        # bounded rows of w: lo <= w_j <= hi
        jb = np.union1d(qp.iu, qp.il)
        lo_w, hi_w = np.full(rf, -BIG), np.full(rf, BIG)
        lo_w[qp.il], hi_w[qp.iu] = qp.lo, qp.hi
        self.jb, self.lo_b, self.hi_b = jb, lo_w[jb], hi_w[jb]
        lam_g = qp.lam_g
        I_c = sp.identity(c, format="csr")
        self.qp = qp
        self.na = na
        if kind in ("epi", "split"):
            AZ = A @ Zf
            K = Zf.T @ P @ Zf
            K = 0.5 * (K + K.T)
            self.Zq = Zf.T  # f_g = Zf' q
            if kind == "epi":
                n = 2 * c + ng
                H = sp.block_diag([sp.csr_matrix(K), sp.csr_matrix((c + ng, c + ng))])
                Aeq = sp.hstack([sp.csr_matrix(Ze), sp.csr_matrix((qp.re, c + ng))])
                Zc = sp.csr_matrix((na, c))
                rows = [
                    sp.hstack([I_c, -I_c, sp.csr_matrix((c, ng))]),
                    sp.hstack([I_c, I_c, sp.csr_matrix((c, ng))]),
                    sp.hstack([sp.csr_matrix(AZ), Zc, -S]),
                    sp.hstack([sp.csr_matrix(AZ), Zc, S]),
                    sp.hstack([sp.csr_matrix(Zf[jb]), sp.csr_matrix((jb.size, c + ng))]),
                ]
                self.f0 = np.r_[np.zeros(c), np.full(c, lam_g), qp.lam]
                self.xl, self.xu = np.full(n, -BIG), np.full(n, BIG)
                self.l0 = np.r_[np.full(c, -BIG), np.zeros(c)]
                self.u0 = np.r_[np.zeros(c), np.full(c, BIG)]
                self.g_of = lambda x: x[:c]
            else:
                n = 2 * c + ng
                Ks = sp.csr_matrix(K)
                H = sp.block_diag([sp.bmat([[Ks, -Ks], [-Ks, Ks]]), sp.csr_matrix((ng, ng))])
                Aeq = sp.hstack(
                    [sp.csr_matrix(Ze), sp.csr_matrix(-Ze), sp.csr_matrix((qp.re, ng))]
                )
                AZs = sp.csr_matrix(AZ)
                Zb = sp.csr_matrix(Zf[jb])
                rows = [
                    sp.hstack([AZs, -AZs, -S]),
                    sp.hstack([AZs, -AZs, S]),
                    sp.hstack([Zb, -Zb, sp.csr_matrix((jb.size, ng))]),
                ]
                self.f0 = np.r_[np.full(2 * c, lam_g), qp.lam]
                self.xl = np.r_[np.zeros(2 * c), np.full(ng, -BIG)]
                self.xu = np.full(n, BIG)
                self.l0 = self.u0 = np.zeros(0)
                self.g_of = lambda x: x[:c] - x[c : 2 * c]
            self.qpos = None
        else:  # lifted: w is a variable, Zf g - w = 0
            As = sp.csr_matrix(A)
            Zfs, Zes = sp.csr_matrix(Zf), sp.csr_matrix(Ze)
            I_w = sp.identity(rf, format="csr")
            if kind == "lift":
                n = c + rf + c + ng
                H = sp.block_diag(
                    [sp.csr_matrix((c, c)), sp.csr_matrix(P), sp.csr_matrix((c + ng, c + ng))]
                )
                O = lambda r, k: sp.csr_matrix((r, k))  # noqa: E731
                Aeq = sp.vstack(
                    [
                        sp.hstack([Zes, O(qp.re, rf + c + ng)]),
                        sp.hstack([Zfs, -I_w, O(rf, c + ng)]),
                    ]
                )
                rows = [
                    sp.hstack([I_c, O(c, rf), -I_c, O(c, ng)]),
                    sp.hstack([I_c, O(c, rf), I_c, O(c, ng)]),
                    sp.hstack([O(na, c), As, O(na, c), -S]),
                    sp.hstack([O(na, c), As, O(na, c), S]),
                ]
                self.f0 = np.r_[np.zeros(c + rf), np.full(c, lam_g), qp.lam]
                self.xl, self.xu = np.full(n, -BIG), np.full(n, BIG)
                self.xl[c : c + rf], self.xu[c : c + rf] = lo_w, hi_w
                self.l0 = np.r_[np.full(c, -BIG), np.zeros(c)]
                self.u0 = np.r_[np.zeros(c), np.full(c, BIG)]
                self.qpos = slice(c, c + rf)
                self.g_of = lambda x: x[:c]
            else:  # lift-split
                n = 2 * c + rf + ng
                H = sp.block_diag(
                    [sp.csr_matrix((2 * c, 2 * c)), sp.csr_matrix(P), sp.csr_matrix((ng, ng))]
                )
                O = lambda r, k: sp.csr_matrix((r, k))  # noqa: E731
                Aeq = sp.vstack(
                    [
                        sp.hstack([Zes, -Zes, O(qp.re, rf + ng)]),
                        sp.hstack([Zfs, -Zfs, -I_w, O(rf, ng)]),
                    ]
                )
                rows = [
                    sp.hstack([O(na, 2 * c), As, -S]),
                    sp.hstack([O(na, 2 * c), As, S]),
                ]
                self.f0 = np.r_[np.full(2 * c, lam_g), np.zeros(rf), qp.lam]
                self.xl, self.xu = np.full(n, -BIG), np.full(n, BIG)
                self.xl[: 2 * c] = 0.0
                self.xl[2 * c : 2 * c + rf], self.xu[2 * c : 2 * c + rf] = lo_w, hi_w
                self.l0 = self.u0 = np.zeros(0)
                self.qpos = slice(2 * c, 2 * c + rf)
                self.g_of = lambda x: x[:c] - x[c : 2 * c]
            self.jb = np.zeros(0, int)  # bounds on w are simple bounds here
            self.lo_b = self.hi_b = np.zeros(0)
        self.n = n
        self.H = sp.csc_matrix(H)
        self.Aeq = sp.csc_matrix(Aeq)
        self.C = sp.csc_matrix(sp.vstack(rows))
        self.neq, self.nin = self.Aeq.shape[0], self.C.shape[0]

    def vectors(self, v):
        """(f, beq, l, u) of one call."""
        f = self.f0.copy()
        qp = self.qp
        if self.qpos is None:
            fq = self.Zq @ v.q
            f[: qp.c] += fq
            if self.kind == "split":
                f[qp.c : 2 * qp.c] -= fq
            beq = v.b0
        else:
            f[self.qpos] += v.q
            beq = np.r_[v.b0, np.zeros(qp.rf)]
        nb = self.na
        l = np.r_[self.l0, np.full(nb, -BIG), v.b, self.lo_b]
        u = np.r_[self.u0, v.b, np.full(nb, BIG), self.hi_b]
        return f, beq, l, u

    def dense(self):
        return (
            np.asfortranarray(self.H.toarray()),
            np.asfortranarray(self.Aeq.toarray()),
            np.asfortranarray(self.C.toarray()),
        )


# ---------------------------------------------------------------------- backends
def _inf(a):
    """BIG -> inf."""
    a = np.array(a, dtype=float)
    a[a >= BIG] = np.inf
    a[a <= -BIG] = -np.inf
    return a


class PiqpBackend:
    """piqp.DenseSolver or piqp.SparseSolver; IPM, no warm start in PIQP."""

    def __init__(self, qp, kind, dense, eps=1e-7, kkt=None, gap_eps=None):
        import piqp

        self.piqp, self.F = piqp, Form(qp, kind)
        self.s = piqp.DenseSolver() if dense else piqp.SparseSolver()
        st = self.s.settings
        st.eps_abs, st.eps_rel = eps, eps
        st.eps_duality_gap_abs = st.eps_duality_gap_rel = eps if gap_eps is None else gap_eps
        st.max_iter = 200
        if kkt:
            st.kkt_solver = getattr(piqp.KKTSolver, kkt)
        self.dense = dense
        self.ready = False

    def solve(self, v):
        F = self.F
        f, beq, l, u = F.vectors(v)
        l, u = _inf(l), _inf(u)  # PIQP treats +-inf as "no bound", 1e20 as a real bound
        if not self.ready:
            if self.dense:
                H, Aeq, C = F.dense()
            else:
                H, Aeq, C = sp.triu(F.H, format="csc"), F.Aeq, F.C
            self.s.setup(H, f, Aeq, beq, C, l, u, _inf(F.xl), _inf(F.xu))
            self.ready = True
        else:
            self.s.update(c=f, b=beq, h_l=l, h_u=u)
        st = self.s.solve()
        r = self.s.result
        status = {
            self.piqp.PIQP_SOLVED: "solved",
            self.piqp.PIQP_MAX_ITER_REACHED: "max_iter",
        }.get(st, str(st).split(".")[-1])
        return F.g_of(np.array(r.x)), status, int(r.info.iter)


class ProxBackend:
    """proxsuite.proxqp.dense with warm start from the previous result."""

    def __init__(self, qp, kind, eps=1e-7):
        import proxsuite

        self.px, self.F = proxsuite, Form(qp, kind)
        F = self.F
        self.box = kind == "split"
        self.qp = proxsuite.proxqp.dense.QP(F.n, F.neq, F.nin, self.box)
        self.qp.settings.eps_abs = eps
        self.qp.settings.eps_rel = 0.0
        self.qp.settings.check_duality_gap = True
        self.qp.settings.eps_duality_gap_abs = eps
        self.qp.settings.eps_duality_gap_rel = eps
        self.qp.settings.max_iter = 500  # ALM iterations; more only burns seconds
        self.qp.settings.max_iter_in = 200
        self.qp.settings.initial_guess = (
            proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
        )
        self.ready = False

    def solve(self, v):
        F = self.F
        f, beq, l, u = F.vectors(v)
        if not self.ready:
            H, Aeq, C = F.dense()
            if self.box:
                self.qp.init(H, f, Aeq, beq, C, l, u, F.xl, F.xu)
            else:
                self.qp.init(H, f, Aeq, beq, C, l, u)
            self.ready = True
        else:
            self.qp.settings.initial_guess = (
                self.px.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            )
            self.qp.update(g=f, b=beq, l=l, u=u)
        self.qp.solve()
        res = self.qp.results
        st = str(res.info.status).split(".")[-1].replace("PROXQP_", "").lower()
        return F.g_of(np.array(res.x)), st, int(res.info.iter)


class DaqpBackend:
    """daqp.Model (dual active set), proximal outer loop for the singular Hessian."""

    def __init__(self, qp, kind, eps_prox=1e-6, ridge=0.0):
        import daqp

        self.F = Form(qp, kind)
        self.d = daqp.Model()
        self.eps_prox, self.ridge = eps_prox, ridge
        self.ready = False

    def solve(self, v):
        F = self.F
        f, beq, l, u = F.vectors(v)
        # simple bounds on all n variables first, then Aeq (sense 5), then C
        bu = np.r_[F.xu, beq, u]
        bl = np.r_[F.xl, beq, l]
        if not self.ready:
            H, Aeq, C = F.dense()
            H = np.ascontiguousarray(H)
            if self.ridge:
                H = H + self.ridge * np.eye(F.n)
            A = np.ascontiguousarray(np.vstack([Aeq, C]))
            self.sense = np.r_[np.zeros(F.n), np.full(F.neq, 5), np.zeros(F.nin)].astype(np.int32)
            self.d.setup(H, f, A, bu, bl, self.sense)
            s = self.d.settings
            s["eps_prox"] = self.eps_prox
            s["iter_limit"] = 100000
            self.d.settings = s
            self.ready = True
        else:
            self.d.update(f=f, bupper=bu, blower=bl)
        x, _, flag, info = self.d.solve()
        st = "solved" if flag == 1 else f"flag{flag}"
        return F.g_of(np.asarray(x)), st, int(info["iterations"])


BACKENDS = {
    "piqp-dense-epi": lambda qp, **kw: PiqpBackend(qp, "epi", True, **kw),
    "piqp-dense-split": lambda qp, **kw: PiqpBackend(qp, "split", True, **kw),
    "piqp-sparse-lift": lambda qp, **kw: PiqpBackend(qp, "lift", False, **kw),
    "piqp-sparse-lift-split": lambda qp, **kw: PiqpBackend(qp, "lift-split", False, **kw),
    "piqp-sparse-epi": lambda qp, **kw: PiqpBackend(qp, "epi", False, **kw),
    "piqp-sparse-split": lambda qp, **kw: PiqpBackend(qp, "split", False, **kw),
    "proxsuite-dense-split": lambda qp, **kw: ProxBackend(qp, "split", **kw),
    "proxsuite-dense-epi": lambda qp, **kw: ProxBackend(qp, "epi", **kw),
    "daqp-split": lambda qp: DaqpBackend(qp, "split"),
    "daqp-epi": lambda qp: DaqpBackend(qp, "epi"),
}


#: The run of the report: the best tolerance found per formulation (loosest with gap <= 1e-3).
DEFAULT = (
    "piqp-dense-epi@1e-5,piqp-dense-split@1e-5,piqp-sparse-lift@1e-6,piqp-sparse-lift@3e-6,"
    "piqp-sparse-lift-split@1e-5,piqp-sparse-epi@1e-5,proxsuite-dense-split@1e-5,"
    "proxsuite-dense-epi@1e-5,daqp-split,daqp-epi"
)


def make_backend(name, qp):
    """Backend by name; an optional suffix '@EPS' sets the tolerance (PIQP, proxsuite)."""
    name, _, kkt = name.partition("#")
    base, _, eps = name.partition("@")
    kw = dict(eps=float(eps)) if eps else {}
    if kkt:
        kw["kkt"] = kkt
    return BACKENDS[base](qp, **kw)


# ---------------------------------------------------------------------- driver
def record(key, steps, seed=0):
    """Closed loop of a bench_solver member (e.g. '0', 'm545_2dof') driven by the dense
    back-end; (member, data, controller, instances, records)."""
    mem = bs.members(key, seed)[0]
    cfg = bs.DeePCConfig(**mem.cfg)
    recs, inst, ctrl = bs.closed_loop(mem, cfg, steps)
    return mem, mem.data, ctrl, inst, recs


def clarabel_cost(ctrl, inst):
    """The oracle's cost (test/deepc_reference: Clarabel's point made exactly feasible)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "test"))
    from deepc_reference import reference

    return reference(ctrl, *inst).upper


def cost_of_g(ctrl, inst, g):
    u_ini, y_ini, r = inst
    d = ctrl.data
    return ctrl.cost_of(
        u_ini,
        y_ini,
        r,
        g,
        np.clip(d.Uf @ g, np.tile(ctrl.u_min, ctrl.config.n), np.tile(ctrl.u_max, ctrl.config.n)),
        d.Yf @ g,
        d.Yp @ g - y_ini.reshape(-1),
    )


def run_size(key, args, names):
    sz, data, ctrl, inst, _ = record(key, args.steps, args.seed)
    qp = ctrl.backend.qp
    print(
        f"\n## {sz.name} ({sz.desc}): c = {qp.c}, rf = {qp.rf}, "
        f"na = {qp.na}, ng = {qp.ng}, re = {qp.re}, steps = {len(inst)}"
    )
    t0 = time.perf_counter()
    idx = list(range(0, len(inst), args.ref_every))
    ref = {i: clarabel_cost(ctrl, inst[i]) for i in idx}
    print(f"(Clarabel references: {len(idx)} in {time.perf_counter() - t0:.0f} s)")
    vecs = [ctrl.backend.vectors(*x) for x in inst]
    rows = []
    # ours: a fresh controller replays the instances (cold start per call, as in the loop)
    ours = DeePC(data, ctrl.config)
    rr = []
    for x in inst:
        sol = ours.solve(*x)
        rr.append((sol.solve_time, sol.status, sol.iterations, sol.g))
    rows.append(("dense (ours)", rr))
    for name in names:
        be = make_backend(name, qp)
        rr = []
        for v in vecs:
            t1 = time.perf_counter()
            try:
                g, st, it = be.solve(v)
            except Exception as exc:  # a library error is a 'failed' step, not a crash
                g, st, it = np.full(qp.c, np.nan), f"error:{type(exc).__name__}", 0
            dt = time.perf_counter() - t1
            rr.append((dt, st, it, g))
            if dt > args.give_up and len(rr) >= 3:
                break  # clearly too slow: a few samples are enough
        rows.append((name, rr))
        print(
            f"  ... {name}: {len(rr)} steps, median {1e3 * np.median([r[0] for r in rr]):.1f} ms",
            flush=True,
        )
    print(
        "| solver | steps | median ms | p99 ms | iterations (median/max) | statuses "
        "| max rel. cost gap | max eq viol. |"
    )
    print("|---|---|---|---|---|---|---|---|")
    out = {}
    for name, rr in rows:
        t = np.array([r[0] for r in rr]) * 1e3
        it = np.array([r[2] for r in rr])
        cnt = {}
        for r in rr:
            cnt[r[1]] = cnt.get(r[1], 0) + 1
        gaps, eqv = [], []
        for i, r in enumerate(rr):
            g = r[3]
            if not np.all(np.isfinite(g)):
                gaps.append(math.inf)
                continue
            eqv.append(float(np.abs(data.Up @ g - inst[i][0].reshape(-1)).max()))
            if i in ref and math.isfinite(ref[i]):
                gaps.append((cost_of_g(ctrl, inst[i], g) - ref[i]) / max(1.0, abs(ref[i])))
        gmax = max(gaps, key=abs) if gaps else math.nan
        print(
            f"| {name} | {len(rr)} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} | "
            f"{int(np.median(it))}/{int(it.max())} | "
            f"{', '.join(f'{k} {v}' for k, v in sorted(cnt.items()))} | {gmax:.1e} | "
            f"{max(eqv) if eqv else math.nan:.1e} |"
        )
        out[name] = (float(np.median(t)), gmax)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--sizes", default="m545_2dof,0", help="bench_solver members")
    ap.add_argument(
        "--only",
        default=DEFAULT,
        help="comma-separated backends, NAME[@EPS][#KKT] (PIQP: KKT = piqp.KKTSolver member)",
    )
    ap.add_argument("--ref-every", type=int, default=1)
    ap.add_argument(
        "--give-up",
        type=float,
        default=2.0,
        help="stop a backend after a solve slower than this [s]",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    bad = [n for n in names if n.partition("#")[0].partition("@")[0] not in BACKENDS]
    if bad:
        print(
            f"bench_qp_libs: unknown backend {bad[0]!r} (choose from {', '.join(BACKENDS)})",
            file=sys.stderr,
        )
        return 2
    import importlib.util

    libs = sorted({n.split("-")[0] for n in names})
    missing = [lib for lib in libs if importlib.util.find_spec(lib) is None]
    if missing:
        print(
            f"bench_qp_libs: {', '.join(missing)} not importable; they are not dependencies of "
            f"the package: `pip install --target DIR {' '.join(PINS[x] for x in missing)}` and "
            "run with PYTHONPATH=DIR",
            file=sys.stderr,
        )
        return 2
    for key in args.sizes.split(","):
        run_size(key.strip(), args, names)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Regularized DeePC with the M545 extensions (thesis eqs. 5.1 and 6.3).

The problem (DESIGN.md section 4, the contract for ``DeePCSolution.cost``)::

    min  sum_{k=0}^{N-1} ( ||y_k - r_k||^2_Q + ||u_k - u_ref,k||^2_R + lambda_u ||du_k||_inf )
       + sum_{k=0}^{N-2} lambda_a ||a_k||_inf + lambda_g ||g||_1 + lambda_y ||sigma||_1
    s.t. [Up; Yp; Uf; Yf] g = [u_ini; y_ini + sigma; u; y]
         du_0 = u_0 - u_ini[-1],  du_k = u_k - u_{k-1}
         a_0 = (y_1 - 2 y_0 + y_ini[-1]) / dt^2,  a_k = (y_{k+1} - 2 y_k + y_{k-1}) / dt^2
         u_min <= u_k <= u_max,  y_min <= y_k <= y_max (when given)

u_ref is zero unless the caller passes one (``solve(..., u_ref=...)``): the thesis's
||u_k||^2_R. The controller passes a small velocity toward a hold pose for redundant joints
(4-DOF: telescope and shovel, ``control_loop.LoopConfig.hold``), so that their null-space
motion, which the tracking cost does not see, stays inside the data's range.

``sigma_norm='l2'`` replaces lambda_y ||sigma||_1 by lambda_y ||sigma||_2^2: a different
problem (not the thesis's), offered as an explicit option for noisy outputs. The l1 slack
is sparse, so most rows of y_ini are matched exactly and their noise enters the prediction;
the squared slack spreads a least-squares fit over the whole past window (eta = 0.02, README).
``g_norm='l2'`` likewise replaces lambda_g ||g||_1 by lambda_g ||g||_2^2 (the quadratic
regularization of the DeePC literature): every column shares the fit instead of a few being
picked. Also a changed problem and an explicit option; measured on noisy data in the README.
``rate_norm='l2'`` squares the rate terms: lambda_u ||du_k||_2^2 and lambda_a ||a_k||_2^2
per step instead of the inf-norms (a changed problem, an explicit option). With all three
options 'l2' and lambda_g > 0 every term is quadratic and only the input box remains, which
the dense solver solves exactly in about a millisecond at 4-DOF (``qp_quadratic``).

Two solvers, both exact (``DeePCConfig.solver``):

* ``'dense'`` (default): u, y and sigma are eliminated, leaving a problem in g alone that
  ``qp_dense.CondensedQP`` solves with a structure-exploiting interior point method followed
  by an active-set polish that certifies the optimum (see that module). With a finite
  lambda_y it first solves the sigma = 0 variant (lambda_y = inf) and keeps it when every
  multiplier of Yp g = y_ini is at most lambda_y: by exact-penalty theory that point is then
  the optimum of (6.3) itself. With the thesis's lambda_y = 1e5 this is most steps, and the
  variant has no 1e5-weighted slack rows, so it is faster and certifies where the soft
  problem often stalls at a relative gap of 1e-4; otherwise the soft problem is solved.
  In a closed loop the next call starts from the last accepted set of freed sigma rows, and
  after the shortcut gave up it is skipped for PENALTY_RETRY calls (ill-conditioned data).
  When every term is quadratic (above) the problem goes to ``qp_quadratic.QuadraticQP``
  instead, a primal active-set method on precomputed factorizations, warm-started from the
  previous step's shifted active set and certified by a KKT check; the interior point
  method remains its fallback (``info["quadratic"]``: its status, or 'fell_back').
* ``'osqp'``: the straightforward sparse formulation (variables g, u, y, sigma and epigraph
  variables t_g >= |g|, t_s >= |sigma|, s_k >= |du_k|_inf, e_k >= |a_k|_inf with the a-rows
  scaled by dt^2), built once; each call updates only q, l, u and warm-starts from the
  previous solution shifted by one step. The reference point of ``benchmarks/bench_solver.py``
  (it needs thousands of ADMM iterations to reach 1e-6 at the M545 sizes), and, with a loose
  eps and ``refine_eps`` (an anytime second stage to a tight tolerance in the time left), what
  the pipeline runs inside the 45 ms deadline on 2-core machines.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from deepc_ros.core.hankel import HankelData
from deepc_ros.core.qp_dense import CondensedQP, QPResult, QPVectors
from deepc_ros.core.qp_quadratic import QuadraticQP

#: Seconds of an OSQP call's time budget left unused by the solver itself: copying the result
#: out and building the solution happen after OSQP's own time check (polishing, which would
#: too, is off under a deadline).
DEADLINE_RESERVE = 0.002
STATUSES = ("solved", "solved_inaccurate", "time_limit", "infeasible", "failed")
#: The statuses whose plan may be used: a (possibly inaccurate) optimum.
GOOD_STATUSES = ("solved", "solved_inaccurate")
#: 'dense': the exact structure-exploiting solver of qp_dense (default); 'osqp': the
#: straightforward sparse OSQP formulation (kept as the reference point of the benchmark).
SOLVERS = ("dense", "osqp")
#: Norms of the sigma penalty: 'l1' is (6.3); 'l2' (squared) is the noise option.
SIGMA_NORMS = ("l1", "l2")
#: Norms of the g regularizer: the thesis's l1, or squared l2 (a changed problem).
G_NORMS = ("l1", "l2")
#: Norms of the rate terms (input steps du_k, output accelerations a_k): the thesis's inf-norm
#: per step, or the squared 2-norm per step (a changed problem).
RATE_NORMS = ("inf", "l2")
#: [Up; Yp] counts as full row rank (sigma = 0 always feasible) above this relative
#: singular value; below it the dense solver does not try the sigma = 0 variant first.
PENALTY_RANK_TOL = 1e-10
#: Rounds of the exact-penalty active set on the sigma rows before the soft problem is solved,
#: and how many of its variants (one CondensedQP per set of free sigma rows) are kept.
PENALTY_ROUNDS = 3
PENALTY_VARIANT_CACHE = 16
#: After the shortcut gave no answer (the soft problem had to be solved), this many calls go
#: to the soft problem directly: on ill-conditioned data (4-DOF, Yp of numerical rank 11/20)
#: the shortcut's extra rounds cost 2.3x the time for the same result (median 107 vs 47 ms).
PENALTY_RETRY = 20
#: OSQP under a deadline: adaptive rho is turned off when one refactorization of its KKT
#: system (timed once at build) takes more than this share of the time limit, because each
#: rho update refactors without checking the deadline. 0.2 of the pipeline's 45 ms bounds an
#: overrun to 9 ms. Measured: the pipeline's own problems refactor in 1.0 ms (2-DOF) and
#: 2.8 ms (4-DOF, c = 150): adaptive rho stays on; the benchmark's 4-DOF size (c = 401) takes
#: 17 ms and its squared-rate p = 6 variant 61 ms (it overran the deadline by up to 59 ms).
RHO_UPDATE_SHARE = 0.2

_OSQP_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: "solved",
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: "solved_inaccurate",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE: "infeasible",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE: "infeasible",
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: "time_limit",
}


@dataclass
class DeePCConfig:
    """Horizons, weights, bounds and solver settings of DeePC (contract, DESIGN.md s. 3).

    Q, R: (p, p)/(m, m) matrices or length-p/m vectors (diagonal) or scalars (times I).
    u_min/u_max, y_min/y_max: scalar or per-channel vectors, physical units; None: no bound.
    lambda_y = math.inf imposes sigma = 0 (hard constraint of 4.7); a lambda of 0 drops its term.
    time_limit: seconds the solver may spend per call (None: no deadline); when reached the
    call returns status 'time_limit' with the best (finite) iterate so far. With 'osqp' and a
    time_limit, rho stays fixed when one KKT refactorization (timed at build) takes more than
    RHO_UPDATE_SHARE of it (``adaptive_rho``, ``refactor_time``; a rho update ignores it).
    solver: 'dense' (default) or 'osqp' (see the module docstring). max_iter, eps_abs,
    eps_rel, polish, warm_start and refine_eps configure OSQP only; the dense solver has fixed
    tolerances (qp_dense.CERT_TOL, qp_dense.IPM_TOL) and is deterministic.
    polish: OSQP's solution polishing, applied only without a time_limit: it does not check
    the deadline (it overran the pipeline's 45 ms by up to 7 ms at 4-DOF).
    sigma_norm: 'l1' (default, thesis 6.3: lambda_y ||sigma||_1) or 'l2' (lambda_y
    ||sigma||_2^2, a changed problem for noisy outputs, see the module docstring).
    g_norm: 'l1' (default, thesis: lambda_g ||g||_1) or 'l2' (lambda_g ||g||_2^2, a changed
    problem, see the module docstring).
    rate_norm: 'inf' (default, thesis: lambda_u ||du_k||_inf, lambda_a ||a_k||_inf) or 'l2'
    (lambda_u ||du_k||_2^2, lambda_a ||a_k||_2^2, a changed problem). With all three norms
    'l2' and lambda_g > 0 the dense solver solves the problem exactly in well under a
    millisecond (``qp_quadratic``; module docstring).
    refine_eps: 0 (off) or a tolerance below eps_abs and eps_rel: a call that solved to
    eps_abs/eps_rel (and was not polished) continues from its iterate to refine_eps while the
    time budget lasts, and keeps the refined point only if it meets that tolerance (or 10x it
    when that is still at least as tight as the first stage). An anytime solve: never less
    accurate than the first stage, more accurate when the budget allows.
    """

    t_ini: int = 25
    n: int = 25
    dt: float = 0.05
    Q: object = 1.0
    R: object = 1.0
    lambda_g: float = 0.0
    lambda_y: float = math.inf
    lambda_u: float = 0.0
    lambda_a: float = 0.0
    u_min: object = -math.inf
    u_max: object = math.inf
    y_min: object = None
    y_max: object = None
    time_limit: float | None = None
    max_iter: int = 200000
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    refine_eps: float = 0.0
    polish: bool = True
    warm_start: bool = True
    verbose: bool = False
    solver: str = "dense"
    sigma_norm: str = "l1"
    g_norm: str = "l1"
    rate_norm: str = "inf"
    problem: str = "thesis"  # TEMPORARY shim until the solver branch lands
    blas_threads: int = 1  # TEMPORARY shim

    def __post_init__(self):
        if self.problem == "quadratic":  # TEMPORARY shim
            self.sigma_norm = self.g_norm = self.rate_norm = "l2"
            self.rate_norm = "l2"
        if self.solver in ("auto", "quadratic"):  # TEMPORARY shim
            self.solver = "dense"
        if int(self.t_ini) != self.t_ini or self.t_ini < 1:
            raise ValueError(f"t_ini must be a positive integer, got {self.t_ini}")
        if int(self.n) != self.n or self.n < 1:
            raise ValueError(f"n must be a positive integer, got {self.n}")
        self.t_ini, self.n = int(self.t_ini), int(self.n)
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt}")
        for name in ("lambda_g", "lambda_u", "lambda_a"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
            setattr(self, name, v)
        self.lambda_y = float(self.lambda_y)
        if math.isnan(self.lambda_y) or self.lambda_y < 0:
            raise ValueError(f"lambda_y must be >= 0 or inf, got {self.lambda_y}")
        if self.time_limit is not None and not (self.time_limit > 0):
            raise ValueError(f"time_limit must be > 0 seconds or None, got {self.time_limit}")
        if int(self.max_iter) < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        for name in ("eps_abs", "eps_rel"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        self.refine_eps = float(self.refine_eps)
        if self.refine_eps != 0 and not (0 < self.refine_eps < min(self.eps_abs, self.eps_rel)):
            raise ValueError(
                f"refine_eps must be 0 (off) or in (0, min(eps_abs, eps_rel)), "
                f"got {self.refine_eps}"
            )
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.sigma_norm not in SIGMA_NORMS:
            raise ValueError(
                f"sigma_norm must be one of {', '.join(SIGMA_NORMS)}, got {self.sigma_norm!r}"
            )
        if self.g_norm not in G_NORMS:
            raise ValueError(f"g_norm must be one of {', '.join(G_NORMS)}, got {self.g_norm!r}")
        if self.rate_norm not in RATE_NORMS:
            raise ValueError(
                f"rate_norm must be one of {', '.join(RATE_NORMS)}, got {self.rate_norm!r}"
            )


@dataclass
class DeePCSolution:
    """Result of one DeePC solve (contract). Rows are time steps, oldest first.

    On 'infeasible' or 'failed' with no usable iterate, u is zero (the safe command) and
    y, g, sigma are NaN with cost = inf: check ``status`` (or ``ok``) before using a plan.
    """

    u: np.ndarray
    y: np.ndarray
    g: np.ndarray
    sigma: np.ndarray
    cost: float
    status: str
    solve_time: float
    iterations: int = 0
    info: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when the plan is a (possibly inaccurate) optimum."""
        return self.status in GOOD_STATUSES


def _weight(w, dim: int, name: str) -> np.ndarray:
    a = np.asarray(w, dtype=float)
    if a.ndim == 0:
        a = np.full(dim, float(a))
    if a.ndim == 1:
        if a.shape[0] != dim:
            raise ValueError(f"{name} has {a.shape[0]} entries, expected {dim}")
        a = np.diag(a)
    if a.shape != (dim, dim):
        raise ValueError(f"{name} must be ({dim}, {dim}), a length-{dim} vector or a scalar")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    if not np.allclose(a, a.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    if np.linalg.eigvalsh(a).min() < -1e-10 * max(1.0, np.abs(a).max()):
        raise ValueError(f"{name} must be positive semidefinite")
    return 0.5 * (a + a.T)


def _bound(b, dim: int, name: str, default: float) -> np.ndarray:
    if b is None:
        return np.full(dim, default)
    a = np.asarray(b, dtype=float)
    if a.ndim == 0:
        a = np.full(dim, float(a))
    if a.shape != (dim,):
        raise ValueError(f"{name} must be a scalar or have {dim} entries, got shape {a.shape}")
    if np.any(np.isnan(a)):
        raise ValueError(f"{name} contains NaN")
    return a


def _differences(n: int, m: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    """The rate operators over the horizon: Du (n m, n m), rows du_k = u_k - u_{k-1} (u_{-1}
    enters as an offset), and Da ((n - 1) p, n p), rows y_{k-1} - 2 y_k + y_{k+1}."""
    Du = np.kron(np.eye(n) - np.eye(n, k=-1), np.eye(m))
    D2 = (np.eye(n, k=-1) - 2.0 * np.eye(n) + np.eye(n, k=1))[: n - 1]
    return Du, np.kron(D2, np.eye(p))


def _solve_until(var: dict, v: QPVectors, deadline) -> QPResult:
    """Solve a condensed variant with the time left until `deadline` (None: none).

    The all-quadratic active-set solver first when the variant has one; the interior point
    method of qp_dense if it did not end (info["quadratic"] says so). 'time_limit' if no
    time is left.
    """
    qp, fast = var["qp"], var.get("fast")
    out = None
    for solver in (fast, qp):
        left = None if deadline is None else deadline - time.perf_counter()
        if left is not None and left <= 0:
            return QPResult(np.zeros(qp.c), math.inf, "time_limit", 0, 0, math.inf)
        if solver is not None:
            out = solver.solve(v, time_limit=left)
            if out is not None:
                break
    if fast is not None:
        # the quadratic solver's own status (solved, time_limit), or that it gave up
        out.info["quadratic"] = out.status if out.info.get("method") else "fell_back"
    return out


class DeePC:
    """DeePC controller core: the QP of (6.3) built once, solved per control step (contract)."""

    def __init__(self, data: HankelData, config: DeePCConfig):
        if not isinstance(data, HankelData):
            raise TypeError("data must be a HankelData")
        cfg = config
        if cfg.t_ini != data.t_ini or cfg.n != data.n:
            raise ValueError(
                f"config t_ini={cfg.t_ini}, n={cfg.n} do not match the data "
                f"(t_ini={data.t_ini}, n={data.n})"
            )
        if not math.isclose(cfg.dt, data.dt, rel_tol=1e-9):
            raise ValueError(f"config dt={cfg.dt} does not match the data dt={data.dt}")
        self.data, self.config = data, cfg
        m, p = data.m, data.p
        self.m, self.p = m, p
        self.Q = _weight(cfg.Q, p, "Q")
        self.R = _weight(cfg.R, m, "R")
        self.u_min = _bound(cfg.u_min, m, "u_min", -math.inf)
        self.u_max = _bound(cfg.u_max, m, "u_max", math.inf)
        self.y_min = _bound(cfg.y_min, p, "y_min", -math.inf)
        self.y_max = _bound(cfg.y_max, p, "y_max", math.inf)
        if np.any(self.u_min > self.u_max):
            raise ValueError("u_min must be <= u_max for every input")
        if np.any(self.y_min > self.y_max):
            raise ValueError("y_min must be <= y_max for every output")
        self._has_y_bounds = bool(np.any(np.isfinite(self.y_min) | np.isfinite(self.y_max)))
        self._prev = None  # previous solution (OSQP: primal/dual; dense: active set)
        self._rates = self._rate_operators() if cfg.rate_norm == "l2" else None
        if cfg.solver == "osqp":
            self._build()
        else:
            self._build_dense()

    # --- problem construction ------------------------------------------------------------
    def _rate_operators(self) -> dict:
        """The squared rate terms (rate_norm 'l2') as quadratics in u and y.

        lambda_u sum_k ||du_k||^2 = lambda_u ||Du u - e_u||^2 and lambda_a sum_k ||a_k||^2 =
        (lambda_a / dt^4) ||Da y - e_a||^2, with the offsets e_u, e_a from u_ini[-1] and
        y_ini[-1] (``_rate_linear``). Returns the operators, weights and Hessian blocks.
        """
        cfg, n = self.config, self.config.n
        Du, Da = _differences(n, self.m, self.p)
        wu, wa = cfg.lambda_u, cfg.lambda_a / cfg.dt**4 if n >= 2 else 0.0
        return dict(Du=Du, Da=Da, wu=wu, wa=wa, Puu=2.0 * wu * Du.T @ Du, Pyy=2.0 * wa * Da.T @ Da)

    def _rate_linear(self, u_ini, y_ini):
        """(q_u, q_y, const) of the squared rate terms for this call's u_ini[-1], y_ini[-1]."""
        rt, m, p = self._rates, self.m, self.p
        e_u = np.zeros(rt["Du"].shape[0])
        e_u[:m] = u_ini[-1]
        e_a = np.zeros(rt["Da"].shape[0])
        e_a[:p] = -y_ini[-1]
        q_u = -2.0 * rt["wu"] * (rt["Du"].T @ e_u)
        q_y = -2.0 * rt["wa"] * (rt["Da"].T @ e_a)
        return q_u, q_y, float(rt["wu"] * (e_u @ e_u) + rt["wa"] * (e_a @ e_a))

    def _build_dense(self):
        """The condensed problem(s) in g (qp_dense).

        With a finite lambda_y > 0 a second, hard-constrained variant (sigma = 0) is built
        when [Up; Yp] has full row rank: exact-penalty theory makes its optimum the optimum
        of (6.3) whenever the multipliers of the rows Yp g = y_ini are at most lambda_y in
        magnitude, and it is far better conditioned (no 1e5-weighted slack rows). `solve`
        tries it first and falls back to the soft problem when that check fails.
        """
        cfg, d = self.config, self.data
        rows = np.arange(cfg.t_ini * self.p)
        none = rows[:0]
        hard = cfg.lambda_y == math.inf
        soft = not hard and cfg.lambda_y > 0
        # the problem itself: sigma rows all soft, all hard (lambda_y = inf) or absent (0)
        self._dense = self._condensed(rows if hard else none, rows if soft else none)
        self._penalty_variants = None  # {soft rows J: variant}, when the shortcut applies
        self._reset_penalty()
        if soft:
            E = np.vstack([d.Up, d.Yp])
            sv = np.linalg.svd(E, compute_uv=False)
            l1 = cfg.sigma_norm == "l1"  # exact penalty theory needs the l1 norm
            if l1 and E.shape[0] <= E.shape[1] and sv[-1] > PENALTY_RANK_TOL * sv[0]:
                self._penalty_variants = {}

    def _reset_penalty(self):
        # warm start of the shortcut: the free sigma rows of the last accepted variant (any
        # start is exact: acceptance is checked the same way), and calls left to skip it
        self._penalty_J = np.zeros(0, int)
        self._penalty_skip = 0

    def _variant(self, J: np.ndarray) -> dict:
        """The variant with sigma_j free (cost lambda_y |sigma_j|) for j in J, zero elsewhere."""
        key = J.tobytes()
        var = self._penalty_variants.get(key)
        if var is None:
            if len(self._penalty_variants) >= PENALTY_VARIANT_CACHE:
                self._penalty_variants.pop(next(iter(self._penalty_variants)))
            rows = np.arange(self.config.t_ini * self.p)
            var = self._condensed(np.setdiff1d(rows, J), J)
            self._penalty_variants[key] = var
        return var

    @property
    def _dense_hard(self):
        """The sigma = 0 variant, or None when the exact-penalty shortcut does not apply."""
        return None if self._penalty_variants is None else self._variant(np.zeros(0, int))

    def _condensed(self, eq_rows, soft_rows) -> dict:
        """One condensed variant: its CondensedQP and how to assemble the per-call vectors.

        eq_rows: rows of Yp held as equalities (sigma_j = 0); soft_rows: rows with a free
        sigma_j at cost lambda_y |sigma_j|; rows in neither have a free, costless sigma_j.
        """
        cfg, d = self.config, self.data
        m, p, n = self.m, self.p, cfg.n
        eq_rows, soft_rows = np.asarray(eq_rows, int), np.asarray(soft_rows, int)
        eq = [d.Up] + ([d.Yp[eq_rows]] if eq_rows.size else [])
        ny = soft_rows.size  # sigma rows of w (only those that carry a cost)
        nu_, nyf = n * m, n * p
        rf = ny + nu_ + nyf
        Z = np.vstack(eq + ([d.Yp[soft_rows]] if ny else []) + [d.Uf, d.Yf])
        re = sum(a.shape[0] for a in eq)
        P = np.zeros((rf, rf))
        iu, iy = slice(ny, ny + nu_), slice(ny + nu_, rf)
        P[iu, iu] = np.kron(np.eye(n), 2.0 * self.R)
        P[iy, iy] = np.kron(np.eye(n), 2.0 * self.Q)
        A_rows, grp, lam = [], [], []
        ng = 0
        b_parts = []  # (kind, rows) to assemble the per-call offsets b
        if ny and cfg.sigma_norm == "l2":  # lambda_y (w_j - y_j)^2: quadratic, q set per call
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
        Du, Da = _differences(n, m, p)
        if cfg.lambda_u > 0 and self._rates is None:  # lambda_u ||u_k - u_{k-1}||_inf
            Au = np.zeros((nu_, rf))
            Au[:, iu] = Du
            A_rows.append(Au)
            grp.append(ng + np.repeat(np.arange(n), m))
            lam.append(np.full(n, cfg.lambda_u))
            ng += n
            b_parts.append(("du", nu_))
        if cfg.lambda_a > 0 and n >= 2 and self._rates is None:  # lambda_a ||a_k||_inf
            Aa = np.zeros(((n - 1) * p, rf))
            Aa[:, iy] = Da
            A_rows.append(Aa)
            grp.append(ng + np.repeat(np.arange(n - 1), p))
            lam.append(np.full(n - 1, cfg.lambda_a / cfg.dt**2))
            ng += n - 1
            b_parts.append(("acc", (n - 1) * p))
        A = np.vstack(A_rows) if A_rows else np.zeros((0, rf))
        lo, hi = np.full(rf, -np.inf), np.full(rf, np.inf)
        lo[iu], hi[iu] = np.tile(self.u_min, n), np.tile(self.u_max, n)
        lo[iy], hi[iy] = np.tile(self.y_min, n), np.tile(self.y_max, n)
        blocks = [b for b in (slice(0, ny), iu, iy) if b.stop > b.start]
        qp = CondensedQP(
            Z,
            re,
            P,
            A,
            np.concatenate(grp) if grp else np.zeros(0, int),
            np.concatenate(lam) if lam else np.zeros(0),
            lo,
            hi,
            0.0 if cfg.g_norm == "l2" else cfg.lambda_g,
            blocks=blocks,
            rho_g=cfg.lambda_g if cfg.g_norm == "l2" else 0.0,
        )
        fast = None
        if not A_rows and qp.rho_g > 0 and not qp.use_g:  # every term quadratic
            shift = np.arange(rf)  # receding horizon: row k inherits row k + 1's state
            for blk, width in ((iu, m), (iy, p)):
                shift[blk.start : blk.stop - width] += width
            try:
                fast = QuadraticQP(Z, re, P, lo, hi, qp.rho_g, w_shift=shift)
            except ValueError:
                fast = None  # data not fit for it (e.g. rank deficient): the IPM copes
        return dict(qp=qp, fast=fast, ny=ny, b_parts=b_parts, eq_rows=eq_rows, soft_rows=soft_rows)

    @property
    def _qp(self) -> CondensedQP:
        """The condensed form of (6.3) itself (the soft variant when lambda_y is finite)."""
        return self._dense["qp"]

    def _dense_vectors(self, u_ini, y_ini, r, variant=None, u_ref=None) -> QPVectors:
        var = self._dense if variant is None else variant
        m, p, n = self.m, self.p, self.config.n
        ny = var["ny"]
        q = np.zeros(var["qp"].rf)
        q[ny + n * m :] = -2.0 * (r @ self.Q).reshape(-1)
        const = float(np.einsum("ki,ij,kj->", r, self.Q, r))
        if u_ref is not None:  # ||u_k - u_ref,k||_R^2
            q[ny : ny + n * m] = -2.0 * (u_ref @ self.R).reshape(-1)
            const += float(np.einsum("ki,ij,kj->", u_ref, self.R, u_ref))
        if self._rates is not None:
            q_u, q_y, c_r = self._rate_linear(u_ini, y_ini)
            q[ny : ny + n * m] += q_u
            q[ny + n * m :] += q_y
            const += c_r
        if ny and self.config.sigma_norm == "l2":  # lambda_y ||Yp_J g - y_J||^2
            y_soft = y_ini.reshape(-1)[var["soft_rows"]]
            q[:ny] = -2.0 * self.config.lambda_y * y_soft
            const += self.config.lambda_y * float(y_soft @ y_soft)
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
        b0 = [u_ini.reshape(-1), y_ini.reshape(-1)[var["eq_rows"]]]
        return QPVectors(
            q=q,
            b=np.concatenate(b) if b else np.zeros(0),
            b0=np.concatenate(b0),
            const=const,
        )

    def _solve_penalty_shortcut(self, u_ini, y_ini, r, u_ref, deadline):
        """Exact penalty, as an active set on the sigma rows: (QPResult, vectors, variant, route).

        Solve with sigma_j = 0 on all rows but those freed in the last accepted variant; while
        a multiplier of a row Yp_j g = y_j exceeds lambda_y, free those sigma_j (cost
        lambda_y |sigma_j|) and solve again. A variant
        whose remaining multipliers are all within lambda_y satisfies the optimality
        conditions of (6.3) itself (to the accuracy of its status: a 'solved_inaccurate'
        variant gives a 'solved_inaccurate' answer, as the soft problem would, only sooner).
        Returns (None, ...) when it gives up (the soft problem is then solved), or a
        'time_limit' result when the deadline passed.
        """
        cfg = self.config
        J = self._penalty_J
        for _ in range(PENALTY_ROUNDS):
            var = self._variant(J)
            v = self._dense_vectors(u_ini, y_ini, r, var, u_ref)
            res = _solve_until(var, v, deadline)
            if res.status == "time_limit":
                return res, v, var, "time_limit"
            nu = None if res.nu is None else res.nu[cfg.t_ini * self.m :]
            if res.status not in GOOD_STATUSES or nu is None or not np.all(np.isfinite(nu)):
                break
            over = np.abs(nu) > cfg.lambda_y
            if not over.any():
                self._penalty_J = J
                return res, v, var, "sigma_zero" if J.size == 0 else "sigma_partial"
            if res.status != "solved":
                break  # multipliers of an inaccurate point do not say which rows to free
            J = np.union1d(J, var["eq_rows"][over])
        self._penalty_J = np.zeros(0, int)
        self._penalty_skip = PENALTY_RETRY
        return None, None, None, "soft"

    def _solve_dense(self, u_ini, y_ini, r, u_ref) -> DeePCSolution:
        cfg, n, m, p, t = self.config, self.config.n, self.m, self.p, self.config.t_ini
        t0 = time.perf_counter()
        deadline = None if cfg.time_limit is None else t0 + cfg.time_limit
        res, var, route, shortcut = None, self._dense, "soft", "none"
        if self._penalty_variants is not None and self._penalty_skip > 0:
            self._penalty_skip -= 1
            shortcut = "skipped"
        elif self._penalty_variants is not None:
            res, v, var, route = self._solve_penalty_shortcut(u_ini, y_ini, r, u_ref, deadline)
            shortcut = "tried"
        if res is None:
            var = self._dense
            v = self._dense_vectors(u_ini, y_ini, r, None, u_ref)
            res = _solve_until(var, v, deadline)
        qp = var["qp"]
        solve_time = time.perf_counter() - t0
        g = res.g
        info = {
            "face_solves": res.face_solves,
            "gap": res.gap,
            "infeasibility": qp.infeasibility(g, v),
            "route": route,
            "shortcut": shortcut,  # 'tried', 'skipped' (PENALTY_RETRY) or 'none' (n/a)
            **res.info,
        }
        if res.status == "failed" or not np.all(np.isfinite(g)):
            return self._failed(solve_time, res.iterations + res.face_solves, info)
        uu = np.clip((self.data.Uf @ g).reshape(n, m), self.u_min, self.u_max)
        yy = (self.data.Yf @ g).reshape(n, p)
        sigma = (self.data.Yp @ g).reshape(t, p) - y_ini
        if res.status == "solved" and var["eq_rows"].size:  # held rows: exactly zero
            flat = sigma.reshape(-1)
            flat[var["eq_rows"]] = 0.0
        return DeePCSolution(
            u=uu,
            y=yy,
            g=g.copy(),
            sigma=sigma,
            cost=self.cost_of(u_ini, y_ini, r, g, uu, yy, sigma, u_ref),
            status=res.status,
            solve_time=solve_time,
            iterations=res.iterations + res.face_solves,
            info=info,
        )

    def _failed(self, solve_time, iterations, info, status="failed"):
        n, m, p, t = self.config.n, self.m, self.p, self.config.t_ini
        return DeePCSolution(
            u=np.zeros((n, m)),
            y=np.full((n, p), np.nan),
            g=np.full(self.data.columns, np.nan),
            sigma=np.full((t, p), np.nan),
            cost=math.inf,
            status=status,
            solve_time=solve_time,
            iterations=iterations,
            info=info,
        )

    @property
    def _polishes(self) -> bool:
        """OSQP polishes only calls without a deadline: its polish (a factorization of the
        active set's KKT system) does not check the time limit, and under the pipeline's
        45 ms deadline at 4-DOF it ran solves up to 7 ms past it (refine_eps is the
        deadline-safe way to a tight point)."""
        return bool(self.config.polish) and not self.config.time_limit

    def _build(self):
        cfg, d = self.config, self.data
        m, p, n, t, c = self.m, self.p, cfg.n, cfg.t_ini, d.columns
        use_sigma = cfg.lambda_y != math.inf
        l2 = cfg.sigma_norm == "l2"
        use_ts = use_sigma and cfg.lambda_y > 0 and not l2  # epigraph of ||sigma||_1
        g2 = cfg.g_norm == "l2"
        use_tg = cfg.lambda_g > 0 and not g2  # epigraph of ||g||_1
        use_su = cfg.lambda_u > 0 and self._rates is None  # epigraphs of the inf-norm rates
        use_sa = cfg.lambda_a > 0 and n >= 2 and self._rates is None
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
        nx = off
        self._nx = nx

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
        # Data equations.
        add("Up", cols("g", d.Up), 0.0, 0.0)
        yp = cols("g", d.Yp)
        if use_sigma:
            yp = yp - cols("sigma", I(t * p))
        add("Yp", yp, 0.0, 0.0)
        add("Uf", cols("g", d.Uf) - cols("u", I(n * m)), 0.0, 0.0)
        add("Yf", cols("g", d.Yf) - cols("y", I(n * p)), 0.0, 0.0)
        # Bounds.
        add("ubox", cols("u", I(n * m)), np.tile(self.u_min, n), np.tile(self.u_max, n))
        if self._has_y_bounds:
            add("ybox", cols("y", I(n * p)), np.tile(self.y_min, n), np.tile(self.y_max, n))
        # ||g||_1 and ||sigma||_1 epigraphs.
        if use_tg:
            add("tg_hi", cols("g", I(c)) - cols("tg", I(c)), -np.inf, 0.0)
            add("tg_lo", cols("g", I(c)) + cols("tg", I(c)), 0.0, np.inf)
        if use_ts:
            add("ts_hi", cols("sigma", I(t * p)) - cols("ts", I(t * p)), -np.inf, 0.0)
            add("ts_lo", cols("sigma", I(t * p)) + cols("ts", I(t * p)), 0.0, np.inf)
        # sum_k lambda_u ||du_k||_inf: -s_k <= du_k,i <= s_k.
        if use_su:
            D = sp.csr_matrix(_differences(n, m, p)[0])
            S = sp.kron(sp.eye(n), np.ones((m, 1)))
            add("su_hi", cols("u", D) - cols("su", S), -np.inf, 0.0)
            add("su_lo", cols("u", D) + cols("su", S), 0.0, np.inf)
        # sum_k lambda_a ||a_k||_inf with dt^2 a_k = second difference of y.
        if use_sa:
            Dy = sp.csr_matrix(_differences(n, m, p)[1])
            S = sp.kron(sp.eye(n - 1), np.ones((p, 1))) * cfg.dt**2
            add("sa_hi", cols("y", Dy) - cols("sa", S), -np.inf, 0.0)
            add("sa_lo", cols("y", Dy) + cols("sa", S), 0.0, np.inf)

        A = sp.vstack(rows, format="csc")
        self._l0, self._u0 = np.concatenate(lo), np.concatenate(hi)
        P = sp.lil_matrix((nx, nx))
        P[self._sl["u"], self._sl["u"]] = sp.kron(sp.eye(n), 2.0 * self.R)
        P[self._sl["y"], self._sl["y"]] = sp.kron(sp.eye(n), 2.0 * self.Q)
        if use_sigma and l2:
            P[self._sl["sigma"], self._sl["sigma"]] = 2.0 * cfg.lambda_y * sp.eye(t * p)
        if g2 and cfg.lambda_g > 0:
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
        self._q0 = q0
        self._A, self._P = A, P
        settings = dict(
            eps_abs=cfg.eps_abs,
            eps_rel=cfg.eps_rel,
            max_iter=int(cfg.max_iter),
            polishing=self._polishes,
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
        # A rho update refactors OSQP's KKT system, and OSQP checks its time limit only
        # between iterations, so under a deadline one slow refactorization overruns it by that
        # much (measured: 104 ms on a 45 ms deadline). Time one (same rho: the state is
        # unchanged); if it is too slow, rho stays fixed.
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
        self._flags = dict(sigma=use_sigma, ts=use_ts, tg=use_tg, su=use_su, sa=use_sa)

    # --- per-step data -------------------------------------------------------------------
    def _check_inputs(self, u_ini, y_ini, r, u_ref=None):
        """(u_ini, y_ini, r, u_ref) as float arrays of their shapes; u_ref (m,) is one row
        for every step, None stays None (the thesis's ||u_k||_R)."""
        t, n, m, p = self.config.t_ini, self.config.n, self.m, self.p
        out = []
        if u_ref is not None and np.ndim(u_ref) == 1 and np.size(u_ref) == m:
            u_ref = np.tile(np.asarray(u_ref, dtype=float), (n, 1))
        for name, a, shape in (
            ("u_ini", u_ini, (t, m)),
            ("y_ini", y_ini, (t, p)),
            ("r", r, (n, p)),
            ("u_ref", u_ref, (n, m)),
        ):
            if a is None and name == "u_ref":
                out.append(None)
                continue
            a = np.asarray(a, dtype=float)
            if a.shape != shape:
                if a.size == shape[0] * shape[1] and a.ndim == 1:
                    a = a.reshape(shape)
                else:
                    raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contains NaN or inf")
            out.append(a)
        return out

    def _vectors(self, u_ini, y_ini, r, u_ref=None):
        l, u = self._l0.copy(), self._u0.copy()
        rw = self._rows
        l[rw["Up"]] = u[rw["Up"]] = u_ini.reshape(-1)
        l[rw["Yp"]] = u[rw["Yp"]] = y_ini.reshape(-1)
        if self._flags["su"]:
            m = self.m
            u[rw["su_hi"].start : rw["su_hi"].start + m] = u_ini[-1]
            l[rw["su_lo"].start : rw["su_lo"].start + m] = u_ini[-1]
        if self._flags["sa"]:
            p = self.p
            u[rw["sa_hi"].start : rw["sa_hi"].start + p] = -y_ini[-1]
            l[rw["sa_lo"].start : rw["sa_lo"].start + p] = -y_ini[-1]
        q = self._q0.copy()
        q[self._sl["y"]] = -2.0 * (r @ self.Q).reshape(-1)
        if u_ref is not None:
            q[self._sl["u"]] = -2.0 * (u_ref @ self.R).reshape(-1)
        if self._rates is not None:
            q_u, q_y, _ = self._rate_linear(u_ini, y_ini)
            q[self._sl["u"]] += q_u
            q[self._sl["y"]] += q_y
        return q, l, u

    def _shifted(self, x: np.ndarray) -> np.ndarray:
        """Previous solution advanced one step: the natural guess for the next problem."""
        x = x.copy()
        g = x[self._sl["g"]]
        gs = np.zeros_like(g)
        start = 0
        L = self.config.t_ini + self.config.n
        for T in self.data.window_lengths or (self.data.columns + L - 1,):
            cnt = T - L + 1
            gs[start + 1 : start + cnt] = g[start : start + cnt - 1]
            start += cnt
        if start != g.size:  # window lengths unknown or inconsistent: plain warm start
            return x
        x[self._sl["g"]] = gs
        for name, width in (("u", self.m), ("y", self.p)):
            v = x[self._sl[name]]
            x[self._sl[name]] = np.concatenate([v[width:], v[-width:]])
        return x

    def reset(self):
        """Forget the previous solution (e.g. after a pause): the next solve starts cold."""
        self._prev = None
        self._reset_penalty()
        if self.config.solver == "osqp":
            return
        for var in [self._dense, *(self._penalty_variants or {}).values()]:
            if var["fast"] is not None:
                var["fast"].reset()

    # --- the objective -------------------------------------------------------------------
    def cost_of(self, u_ini, y_ini, r, g, u, y, sigma=None, u_ref=None) -> float:
        """Value of the section-4 objective at (g, u, y, sigma); no 1/2, r'Qr included."""
        cfg = self.config
        u_ini, y_ini, r = (np.asarray(a, dtype=float) for a in (u_ini, y_ini, r))
        u = np.asarray(u, dtype=float).reshape(cfg.n, self.m)
        y = np.asarray(y, dtype=float).reshape(cfg.n, self.p)
        e = y - r
        du_ref = u if u_ref is None else u - np.broadcast_to(np.asarray(u_ref, float), u.shape)
        cost = float(
            np.einsum("ki,ij,kj->", e, self.Q, e) + np.einsum("ki,ij,kj->", du_ref, self.R, du_ref)
        )

        def rate(x):  # per-step norm of the rate terms, summed over the steps
            if cfg.rate_norm == "l2":
                return float((x * x).sum())
            return float(np.abs(x).max(axis=1).sum())

        if cfg.lambda_u > 0:
            cost += cfg.lambda_u * rate(np.diff(np.vstack([u_ini[-1:], u]), axis=0))
        if cfg.lambda_a > 0 and cfg.n >= 2:
            yy = np.vstack([y_ini[-1:], y])
            cost += cfg.lambda_a * rate((yy[2:] - 2 * yy[1:-1] + yy[:-2]) / cfg.dt**2)
        if cfg.lambda_g > 0:
            g = np.asarray(g, dtype=float).ravel()
            cost += cfg.lambda_g * float(g @ g if cfg.g_norm == "l2" else np.abs(g).sum())
        if cfg.lambda_y != math.inf and cfg.lambda_y > 0 and sigma is not None:
            s = np.asarray(sigma, dtype=float).ravel()
            cost += cfg.lambda_y * float(s @ s if cfg.sigma_norm == "l2" else np.abs(s).sum())
        return cost

    # --- solve ---------------------------------------------------------------------------
    def _osqp_run(self) -> dict:
        """One OSQP solve from its current iterate, copied out (the next solve reuses it)."""
        res = self._solver.solve(raise_error=False)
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

    def _time_left(self, t0: float) -> float | None:
        """Seconds of this call's budget OSQP may still use (None: no deadline)."""
        if self.config.time_limit is None:
            return None
        return self.config.time_limit - DEADLINE_RESERVE - (time.perf_counter() - t0)

    def _refine(self, first: dict, t0: float) -> dict:
        """Continue a solve that met eps_abs/eps_rel to refine_eps in the time left.

        The second stage starts from the first one's iterate (OSQP keeps it). Its point is
        kept when 'solved', or 'solved_inaccurate' (10 x refine_eps) if that is still at least
        as tight as the first stage's tolerance (so it is 'solved' to eps_abs/eps_rel too);
        otherwise the first stage's point stands.
        info["refine"] is the second stage's status, info["refined"] whether it was kept.
        """
        cfg = self.config
        left = self._time_left(t0)
        if left is not None and left < 1e-3:
            return {**first, "refine": "no_time", "refined": False}
        settings = {"eps_abs": cfg.refine_eps, "eps_rel": cfg.refine_eps}
        if left is not None:
            settings["time_limit"] = left
        self._solver.update_settings(**settings)
        try:
            second = self._osqp_run()
        finally:
            self._solver.update_settings(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel)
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

    def solve(self, u_ini, y_ini, r, u_ref=None) -> DeePCSolution:
        """Solve (6.3) for the past u_ini (t_ini, m), y_ini (t_ini, p) and reference r (n, p).

        u_ref: optional input reference, (n, m) or (m,) for every step; the input cost is then
        ||u_k - u_ref,k||_R^2 (None: ||u_k||_R^2, the thesis's problem).
        """
        u_ini, y_ini, r, u_ref = self._check_inputs(u_ini, y_ini, r, u_ref)
        if self.config.solver != "osqp":
            return self._solve_dense(u_ini, y_ini, r, u_ref)
        q, l, u = self._vectors(u_ini, y_ini, r, u_ref)
        t0 = time.perf_counter()
        self._solver.update(q=q, l=l, u=u)
        if self.config.warm_start and self._prev is not None:
            self._solver.warm_start(x=self._shifted(self._prev[0]), y=self._prev[1])
        left = self._time_left(t0)  # the update and warm start count against the deadline
        if left is not None:
            self._solver.update_settings(time_limit=max(left, 1e-4))
        run = self._osqp_run()
        if self.config.refine_eps and run["status"] == "solved" and not run["polished"]:
            run = self._refine(run, t0)
        solve_time = time.perf_counter() - t0
        status, x, iters = run.pop("status"), run.pop("x"), run.pop("iterations")
        y_dual = run.pop("y")
        info = run
        n, m, p, t = self.config.n, self.m, self.p, self.config.t_ini
        if x.shape != (self._nx,) or not np.all(np.isfinite(x)) or status == "infeasible":
            self._prev = None
            nan = np.full
            return DeePCSolution(
                u=np.zeros((n, m)),
                y=nan((n, p), np.nan),
                g=nan(self.data.columns, np.nan),
                sigma=nan((t, p), np.nan),
                cost=math.inf,
                status="infeasible" if status == "infeasible" else "failed",
                solve_time=solve_time,
                iterations=iters,
                info=info,
            )
        self._prev = (x.copy(), y_dual.copy())
        g = x[self._sl["g"]]
        uu = np.clip(x[self._sl["u"]].reshape(n, m), self.u_min, self.u_max)
        yy = x[self._sl["y"]].reshape(n, p)
        if self._flags["sigma"]:
            sigma = x[self._sl["sigma"]].reshape(t, p)
        else:
            sigma = (self.data.Yp @ g).reshape(t, p) - y_ini
        return DeePCSolution(
            u=uu,
            y=yy,
            g=g.copy(),
            sigma=sigma,
            cost=self.cost_of(u_ini, y_ini, r, g, uu, yy, sigma, u_ref),
            status=status,
            solve_time=solve_time,
            iterations=iters,
            info=info,
        )

"""Regularized DeePC with the M545 extensions (thesis eqs. 5.1 and 6.3): config, solve, cost.

The problem (docs/design.md section 5, the contract for ``DeePCSolution.cost``), ``problem =
'thesis'``::

    min  sum_{k=0}^{N-1} ( ||y_k - r_k||^2_Q + ||u_k - u_ref,k||^2_R + lambda_u ||du_k||_inf )
       + sum_{k=0}^{N-2} lambda_a ||a_k||_inf + lambda_g ||g||_1 + lambda_y ||sigma||_1
    s.t. [Up; Yp; Uf; Yf] g = [u_ini; y_ini + sigma; u; y]
         du_0 = u_0 - u_ini[-1],  du_k = u_k - u_{k-1}
         a_0 = (y_1 - 2 y_0 + y_ini[-1]) / dt^2,  a_k = (y_{k+1} - 2 y_k + y_{k-1}) / dt^2
         u_min <= u_k <= u_max,  y_min <= y_k <= y_max (when given)

``problem = 'quadratic'`` squares every penalty: lambda_g ||g||^2, lambda_y ||sigma||^2,
lambda_u ||du_k||^2 and lambda_a ||a_k||^2 per step (a changed problem, not the thesis's: every
column shares the fit, the past window is fitted in least squares, and with lambda_g > 0 it is
a strictly convex QP with only the box constraints, solved exactly in about a millisecond).

u_ref is zero unless the caller passes one (``solve(..., u_ref=...)``): the thesis's
||u_k||^2_R. The controller passes a small velocity toward a hold pose for redundant joints.

The back-ends (``DeePCConfig.solver``; classes in ``deepc_ros.core.solvers``, statuses,
certificates and measurements in docs/solver.md): 'dense', the exact condensed interior
point method with a certified active-set polish; 'quadratic', qp_quadratic's active-set
method with the dense back-end as its fallback (quadratic problem only); 'osqp', the sparse
formulation in OSQP, certified afterwards; 'auto' picks the exact one of the problem.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import ThreadpoolController

from deepc_ros.core.hankel import HankelData
from deepc_ros.core.solvers import AUTO, BACKENDS, PROBLEMS, Backend, Budget, Problem
from deepc_ros.core.solvers.osqp_backend import DEADLINE_RESERVE, RHO_UPDATE_SHARE

__all__ = [
    "DEADLINE_RESERVE",
    "GOOD_STATUSES",
    "PROBLEMS",
    "RHO_UPDATE_SHARE",
    "SOLVERS",
    "DeePC",
    "DeePCConfig",
    "DeePCSolution",
]

#: The statuses whose plan may be used: a certified or an honestly inaccurate optimum.
GOOD_STATUSES = ("solved", "solved_inaccurate")
#: DeePCConfig.solver: 'auto' (the exact back-end of the problem) or a back-end by name.
SOLVERS = ("auto", *BACKENDS)


@dataclass
class DeePCConfig:
    """Horizons, weights, bounds and solver settings of DeePC (contract, docs/design.md section 5).

    Q, R: (p, p)/(m, m) matrices or length-p/m vectors (diagonal) or scalars (times I).
    u_min/u_max, y_min/y_max: scalar or per-channel vectors, physical units; None: no bound.
    lambda_y = math.inf imposes sigma = 0 (hard constraint of 4.7); a lambda of 0 drops its term.
    problem: 'thesis' (eq. 6.3) or 'quadratic' (every penalty squared; module docstring).
    solver: 'auto' (the exact back-end of the problem: 'dense' for 'thesis', 'quadratic' for
    'quadratic'), or 'dense', 'quadratic' or 'osqp' by name.
    time_limit: seconds per call (None: no deadline, and a deterministic result); when it is
    reached the call returns 'time_limit' with the best finite point so far.
    max_iter: a deterministic cap on a call's iterations, 0 for the back-end's default. What
    it counts: 'osqp' ADMM iterations, 'dense' interior point iterations plus face solves,
    'quadratic' active-set steps plus those of its fallback. When it runs out first the call
    returns 'time_limit' (info["budget"] = 'iterations').
    blas_threads: BLAS threads the solvers use, set by the library around each solve and
    build (threadpoolctl), whatever the environment says; 0 leaves the process's setting.
    eps_abs, eps_rel, refine_eps, polish, warm_start, verbose: OSQP only. refine_eps (0: off,
    else below eps_abs and eps_rel): a call that met eps goes on from its iterate to
    refine_eps while the budget lasts (anytime). polish: only without a time_limit (OSQP's
    polish does not check the deadline). With a time_limit, rho stays fixed when one KKT
    refactorization takes more than RHO_UPDATE_SHARE of it.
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
    problem: str = "thesis"
    solver: str = "auto"
    max_iter: int = 0
    blas_threads: int = 1
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    refine_eps: float = 0.0
    polish: bool = True
    warm_start: bool = True
    verbose: bool = False

    def __post_init__(self):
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
        for name in ("max_iter", "blas_threads"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {v}")
            setattr(self, name, int(v))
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
        if self.problem not in PROBLEMS:
            raise ValueError(f"problem must be one of {', '.join(PROBLEMS)}, got {self.problem!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")

    @property
    def backend(self) -> str:
        """The back-end this configuration runs ('auto' resolved)."""
        return AUTO[self.problem] if self.solver == "auto" else self.solver


@dataclass
class DeePCSolution:
    """Result of one DeePC solve (contract). Rows are time steps, oldest first.

    On 'infeasible' or 'failed' with no usable iterate, u is zero (the safe command) and
    y, g, sigma are NaN with cost = inf: check ``status`` (or ``ok``) before using a plan.
    info["certificate"]: the relative primal and dual residuals and duality gap of the
    returned point for the problem the back-end solved (docs/solver.md); info["backend"].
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


_THREADS: list = []


def blas_limit(threads: int):
    """A context that runs BLAS with `threads` threads (0: unchanged), for numpy and scipy.

    The BLAS libraries are found once per process (threadpoolctl, on first use: after scipy's
    BLAS is loaded by the solver modules); a call reads their thread counts and sets (and
    restores) only those that differ, which is cheaper than threadpoolctl's own ``limit``
    (that re-reads every library's info per call; docs/solver.md).
    """
    if not threads:
        return _Nothing()
    if not _THREADS:
        libs = ThreadpoolController().lib_controllers
        _THREADS.append([lib for lib in libs if lib.user_api == "blas"])
    return _BlasLimit(_THREADS[0], int(threads))


class _BlasLimit:
    def __init__(self, libs, threads):
        self.libs, self.threads, self.old = libs, threads, ()

    def __enter__(self):
        self.old = [lib.get_num_threads() for lib in self.libs]
        for lib, n in zip(self.libs, self.old, strict=True):
            if n != self.threads:
                lib.set_num_threads(self.threads)
        return self

    def __exit__(self, *exc):
        for lib, n in zip(self.libs, self.old, strict=True):
            if n != self.threads:
                lib.set_num_threads(n)
        return False


class _Nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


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


class DeePC:
    """DeePC controller core: the problem built once, solved per control step (contract).

    DeePC validates and resolves the configuration, picks the back-end
    (``DeePCConfig.backend``), bounds the BLAS threads, and turns the back-end's point into
    a ``DeePCSolution`` with the section-4 cost; the back-end solves.
    """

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
        prob = Problem(data, cfg, self.Q, self.R, self.u_min, self.u_max, self.y_min, self.y_max)
        with blas_limit(cfg.blas_threads):
            self.backend: Backend = BACKENDS[cfg.backend](prob)

    # --- what callers read from the back-end ---------------------------------------------
    @property
    def adaptive_rho(self) -> bool:
        """OSQP: whether rho adapts (False when a refactorization could overrun the
        deadline); True for the other back-ends, which have no rho."""
        return getattr(self.backend, "adaptive_rho", True)

    @property
    def refactor_time(self) -> float:
        """OSQP: seconds of one KKT refactorization, timed at build under a deadline."""
        return getattr(self.backend, "refactor_time", 0.0)

    def reset(self):
        """Forget the previous solution (e.g. after a pause): the next solve starts cold."""
        self.backend.reset()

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

    # --- the objective -------------------------------------------------------------------
    def cost_of(self, u_ini, y_ini, r, g, u, y, sigma=None, u_ref=None) -> float:
        """Value of the configured problem's objective at (g, u, y, sigma): section 4 for
        'thesis'; no 1/2, r'Qr included."""
        cfg = self.config
        quad = cfg.problem == "quadratic"
        u_ini, y_ini, r = (np.asarray(a, dtype=float) for a in (u_ini, y_ini, r))
        u = np.asarray(u, dtype=float).reshape(cfg.n, self.m)
        y = np.asarray(y, dtype=float).reshape(cfg.n, self.p)
        e = y - r
        du_ref = u if u_ref is None else u - np.broadcast_to(np.asarray(u_ref, float), u.shape)
        cost = float(
            np.einsum("ki,ij,kj->", e, self.Q, e) + np.einsum("ki,ij,kj->", du_ref, self.R, du_ref)
        )

        def rate(x):  # per-step norm of the rate terms, summed over the steps
            return float((x * x).sum()) if quad else float(np.abs(x).max(axis=1).sum())

        def norm(x):
            x = np.asarray(x, dtype=float).ravel()
            return float(x @ x) if quad else float(np.abs(x).sum())

        if cfg.lambda_u > 0:
            cost += cfg.lambda_u * rate(np.diff(np.vstack([u_ini[-1:], u]), axis=0))
        if cfg.lambda_a > 0 and cfg.n >= 2:
            yy = np.vstack([y_ini[-1:], y])
            cost += cfg.lambda_a * rate((yy[2:] - 2 * yy[1:-1] + yy[:-2]) / cfg.dt**2)
        if cfg.lambda_g > 0:
            cost += cfg.lambda_g * norm(g)
        if cfg.lambda_y != math.inf and cfg.lambda_y > 0 and sigma is not None:
            cost += cfg.lambda_y * norm(sigma)
        return cost

    # --- solve ---------------------------------------------------------------------------
    def solve(self, u_ini, y_ini, r, u_ref=None, *, time_limit=None) -> DeePCSolution:
        """Solve the problem for the past u_ini (t_ini, m), y_ini (t_ini, p) and reference
        r (n, p).

        u_ref: optional input reference, (n, m) or (m,) for every step; the input cost is then
        ||u_k - u_ref,k||_R^2 (None: ||u_k||_R^2, the thesis's problem).
        time_limit: seconds for this call instead of ``config.time_limit`` (None: the
        config's), for a caller whose budget changes from tick to tick (the node's period
        minus its measured overhead).
        """
        u_ini, y_ini, r, u_ref = self._check_inputs(u_ini, y_ini, r, u_ref)
        cfg, d = self.config, self.data
        n, m, p, t = cfg.n, self.m, self.p, cfg.t_ini
        limit = cfg.time_limit if time_limit is None else float(time_limit)
        if limit is not None and not limit > 0:
            raise ValueError(f"time_limit must be > 0 seconds or None, got {time_limit}")
        t0 = time.perf_counter()
        deadline = None if limit is None else t0 + limit
        budget = Budget(deadline, cfg.max_iter or self.backend.default_max_iter)
        with blas_limit(cfg.blas_threads):
            out = self.backend.solve(u_ini, y_ini, r, u_ref, budget)
        solve_time = time.perf_counter() - t0
        info = {"backend": self.backend.name, **out.info}
        g = out.g
        if out.status in ("failed", "infeasible") or not np.all(np.isfinite(g)):
            return DeePCSolution(
                u=np.zeros((n, m)),
                y=np.full((n, p), np.nan),
                g=np.full(d.columns, np.nan),
                sigma=np.full((t, p), np.nan),
                cost=math.inf,
                status="infeasible" if out.status == "infeasible" else "failed",
                solve_time=solve_time,
                iterations=out.iterations,
                info=info,
            )
        uu = (d.Uf @ g).reshape(n, m) if out.u is None else np.asarray(out.u).reshape(n, m)
        uu = np.clip(uu, self.u_min, self.u_max)
        yy = (d.Yf @ g).reshape(n, p) if out.y is None else np.asarray(out.y).reshape(n, p)
        sigma = out.sigma
        if sigma is None:
            sigma = (d.Yp @ g).reshape(t, p) - y_ini
        return DeePCSolution(
            u=uu,
            y=yy.copy(),
            g=np.array(g, dtype=float),
            sigma=np.array(sigma, dtype=float).reshape(t, p),
            cost=self.cost_of(u_ini, y_ini, r, g, uu, yy, sigma, u_ref),
            status=out.status,
            solve_time=solve_time,
            iterations=out.iterations,
            info=info,
        )

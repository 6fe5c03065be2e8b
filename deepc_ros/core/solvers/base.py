"""The solver interface: the problem a back-end is built for, what it returns, the budget.

A back-end is built once per controller from a ``Problem`` and solves one instance per
call (``Backend.solve``). It reports an ``Outcome``: its status, its point (g, and u, y,
sigma when its formulation has them) and, in ``info["certificate"]``, the primal and dual
residuals and the duality gap of the problem it solved, relative to that problem's natural
scales (docs/solver.md). 'solved' means every one of them is within ``CERT_TOL``;
'solved_inaccurate' means within ``INACCURATE_TOL``; a budget that ran out first gives
'time_limit' with the best point so far.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from deepc_ros.core.hankel import HankelData
from deepc_ros.core.qp_dense import CERT_TOL, INACCURATE_TOL

__all__ = ["CERT_TOL", "INACCURATE_TOL", "PROBLEMS", "Backend", "Budget", "Outcome", "Problem"]

#: The problems DeePC solves: the thesis's (6.3), and every penalty squared.
PROBLEMS = ("thesis", "quadratic")


@dataclass
class Problem:
    """Everything a back-end needs, resolved once by DeePC from its data and config.

    quadratic: the 'quadratic' problem (lambda_g ||g||^2, lambda_y ||sigma||^2, squared rate
    terms per step) instead of (6.3). Q (p, p), R (m, m); bounds (m,)/(p,), +-inf: none.
    """

    data: HankelData
    config: object  # DeePCConfig (not imported: the back-ends sit below deepc.py)
    Q: np.ndarray
    R: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray

    @property
    def quadratic(self) -> bool:
        return self.config.problem == "quadratic"

    @property
    def m(self) -> int:
        return self.data.m

    @property
    def p(self) -> int:
        return self.data.p

    @property
    def has_y_bounds(self) -> bool:
        return bool(np.any(np.isfinite(self.y_min) | np.isfinite(self.y_max)))

    def rate_operators(self) -> dict | None:
        """The squared rate terms of the quadratic problem as quadratics in u and y.

        lambda_u sum_k ||du_k||^2 = lambda_u ||Du u - e_u||^2 and lambda_a sum_k ||a_k||^2 =
        (lambda_a / dt^4) ||Da y - e_a||^2, with the offsets e_u, e_a from u_ini[-1] and
        y_ini[-1] (``rate_linear``). None for (6.3), whose rate terms are inf-norms.
        """
        if not self.quadratic:
            return None
        cfg, n = self.config, self.config.n
        Du, Da = differences(n, self.m, self.p)
        wu, wa = cfg.lambda_u, cfg.lambda_a / cfg.dt**4 if n >= 2 else 0.0
        return dict(Du=Du, Da=Da, wu=wu, wa=wa, Puu=2.0 * wu * Du.T @ Du, Pyy=2.0 * wa * Da.T @ Da)

    @staticmethod
    def rate_linear(rates: dict, u_ini, y_ini):
        """(q_u, q_y, const) of the squared rate terms for this call's u_ini[-1], y_ini[-1]."""
        m, p = u_ini.shape[1], y_ini.shape[1]
        e_u = np.zeros(rates["Du"].shape[0])
        e_u[:m] = u_ini[-1]
        e_a = np.zeros(rates["Da"].shape[0])
        e_a[:p] = -y_ini[-1]
        q_u = -2.0 * rates["wu"] * (rates["Du"].T @ e_u)
        q_y = -2.0 * rates["wa"] * (rates["Da"].T @ e_a)
        return q_u, q_y, float(rates["wu"] * (e_u @ e_u) + rates["wa"] * (e_a @ e_a))


@dataclass
class Outcome:
    """One back-end call: status, the point, iterations (see each back-end) and info."""

    status: str
    g: np.ndarray
    iterations: int = 0
    u: np.ndarray | None = None  # (n, m); None: Uf g
    y: np.ndarray | None = None  # (n, p); None: Yf g
    sigma: np.ndarray | None = None  # (t_ini, p); None: Yp g - y_ini
    info: dict = field(default_factory=dict)


class Budget:
    """A call's budget: a deadline on the wall clock (optional) and an iteration cap.

    The cap is deterministic (``DeePCConfig.max_iter``; each back-end documents what it
    counts), the deadline is not; ``time_limit=None`` leaves only the cap.
    """

    def __init__(self, deadline: float | None, max_iter: int):
        self.deadline = deadline
        self.left = int(max_iter)

    def time_left(self) -> float | None:
        return None if self.deadline is None else self.deadline - time.perf_counter()

    def spend(self, n: int) -> None:
        self.left -= int(n)

    @property
    def exhausted(self) -> bool:
        if self.left <= 0:
            return True
        return self.deadline is not None and time.perf_counter() >= self.deadline


def grade(cert: dict) -> str:
    """Status of a point from its certificate (relative residuals and gap)."""
    worst = max(cert.get("pres", math.inf), cert.get("dres", math.inf), cert.get("gap", math.inf))
    if worst <= CERT_TOL:
        return "solved"
    return "solved_inaccurate" if worst <= INACCURATE_TOL else "failed"


class Backend:
    """One way of solving the problem: built once, ``solve`` per call, ``reset`` to forget.

    Subclasses set ``name`` and implement ``solve``; ``problems`` lists those they accept.
    """

    name = ""
    problems: tuple[str, ...] = PROBLEMS
    #: the default of DeePCConfig.max_iter = 0 for this back-end (what it counts: subclass)
    default_max_iter = 1

    def __init__(self, prob: Problem):
        if prob.config.problem not in self.problems:
            raise ValueError(
                f"solver {self.name!r} does not solve the {prob.config.problem!r} problem "
                f"(it solves: {', '.join(self.problems)})"
            )
        self.prob = prob

    def solve(self, u_ini, y_ini, r, u_ref, budget: Budget) -> Outcome:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget the warm start (the next call starts cold)."""


def differences(n: int, m: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    """The rate operators over the horizon: Du (n m, n m), rows du_k = u_k - u_{k-1} (u_{-1}
    enters as an offset), and Da ((n - 1) p, n p), rows y_{k-1} - 2 y_k + y_{k+1}."""
    Du = np.kron(np.eye(n) - np.eye(n, k=-1), np.eye(m))
    D2 = (np.eye(n, k=-1) - 2.0 * np.eye(n) + np.eye(n, k=1))[: n - 1]
    return Du, np.kron(D2, np.eye(p))

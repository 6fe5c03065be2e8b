"""Model predictive control with a known linear model (thesis eq. 4.2), solved with OSQP.

The reference DeePC is compared against: on an LTI system with noise-free, persistently exciting
data, DeePC with lambda_g = lambda_u = lambda_a = 0 and lambda_y = inf gives the same inputs as
this MPC with the true model (thesis Fig. 4.4). Also the core of the model-based baselines.

Condensed form: y = O x0 + G u over k = 0..N-1 (y_k = C x_k + D u_k, x_0 the current state), so
the only decision is u and the QP is min ||G u + O x0 - r||^2_Q + ||u||^2_R, u_min <= u <= u_max.
"""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from deepc_ros.core.solvers.osqp_backend import osqp_solve


def prediction_matrices(A, B, C, D, n: int):
    """(O, G) with stacked outputs y = O x0 + G u for horizon n (Toeplitz T_N of section 4.1)."""
    A, B, C, D = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (A, B, C, D))
    nx, m = B.shape
    p = C.shape[0]
    O = np.zeros((n * p, nx))
    G = np.zeros((n * p, n * m))
    Ak = np.eye(nx)
    markov = [D]  # D, CB, CAB, ...
    for k in range(n):
        O[k * p : (k + 1) * p] = C @ Ak
        if k < n - 1:
            markov.append(C @ Ak @ B)
        Ak = A @ Ak
    for i in range(n):
        for j in range(i + 1):
            G[i * p : (i + 1) * p, j * m : (j + 1) * m] = markov[i - j]
    return O, G


class LinearMPC:
    """MPC (4.2) with Q, R (matrices) and input bounds; QP set up once, vectors per call."""

    def __init__(self, A, B, C, D, n: int, Q, R, u_min=-np.inf, u_max=np.inf, eps=1e-9):
        self.n = n
        self.O, self.G = prediction_matrices(A, B, C, D, n)
        self.m = np.atleast_2d(B).shape[1]
        self.p = np.atleast_2d(C).shape[0]
        self.Qb = np.kron(np.eye(n), np.asarray(Q, dtype=float))
        Rb = np.kron(np.eye(n), np.asarray(R, dtype=float))
        P = 2.0 * (self.G.T @ self.Qb @ self.G + Rb)
        lo = np.tile(np.broadcast_to(u_min, (self.m,)), n).astype(float)
        hi = np.tile(np.broadcast_to(u_max, (self.m,)), n).astype(float)
        self._solver = osqp.OSQP()
        self._solver.setup(
            sp.triu(sp.csc_matrix(P), format="csc"),
            np.zeros(n * self.m),
            sp.identity(n * self.m, format="csc"),
            lo,
            hi,
            eps_abs=eps,
            eps_rel=eps,
            max_iter=100000,
            polishing=True,
            adaptive_rho_interval=25,
            verbose=False,
        )
        self.solve_time = 0.0

    def solve(self, x0, r) -> np.ndarray:
        """Optimal input sequence (n, m) from state x0 for the reference r (n, p)."""
        e0 = self.O @ np.asarray(x0, dtype=float) - np.asarray(r, dtype=float).reshape(-1)
        q = 2.0 * self.G.T @ self.Qb @ e0
        t0 = time.perf_counter()
        self._solver.update(q=q)
        res = osqp_solve(self._solver)
        self.solve_time = time.perf_counter() - t0
        if res.info.status_val not in (1, 2):
            raise RuntimeError(f"MPC QP not solved: {res.info.status}")
        return np.asarray(res.x).reshape(self.n, self.m)

"""The baselines DeePC is compared against: ARX-model MPC and a joint-space PID on IK.

Both are drop-in "solvers" for `core.control_loop.ControlLoop` (``solve(u_ini, y_ini, r)``
returning a plan with ``u, y, g, sigma, cost, status, solve_time``), so they run through the
same controller node, history, limits, fallback and reference as DeePC.

* `ARXModel` is identified by least squares from the same data windows as the Hankel
  artifact (every column of [Up; Uf], [Yp; Yf] is one recorded trajectory of length
  T_ini + N). `ARXMPC` realises it in state space (non-minimal state: the last na outputs,
  the last nb inputs and a constant 1 for the offset) and solves the *same* cost as DeePC
  (6.3) without the g and sigma terms: ||y - r||^2_Q + ||u||^2_R + lambda_u ||du||_inf +
  lambda_a ||a||_inf over the same horizon and input limits (condensed OSQP, set up once).
* `JointPID` converts the reference and the measured shovel point to boom/dipper angles by
  inverse kinematics (telescope and shovel held at their frozen values), and commands the
  reference's joint velocity (feedforward, taken `lookahead` ahead to cover the valve dead
  time and lag) plus PI feedback on the joint error. Telescope and shovel get zero.

Data convention (`pairing`, see control_loop): the artifacts of build_hankel are 'same'
(row k: u_k sent in answer to y_k); the model is identified in that convention as
y_k = sum_i A_i y_{k-i} + sum_{i>=1} B_i u_{k-i} + b, and used in either convention.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from deepc_ros.core.hankel import HankelData
from deepc_ros.core.kinematics import inverse_kinematics_2dof
from deepc_ros.core.mpc import prediction_matrices
from deepc_ros.core.solvers.osqp_backend import osqp_solve

#: OSQP iterations per ARX-MPC solve: a deterministic work budget (the closed loop without a
#: wall-clock deadline stays reproducible and fast).
MAX_ITER = 4000
#: Primal residual up to which the iterate of a solve that ran out of iterations is used.
ITERATE_TOL = 1e-3


@dataclass
class Plan:
    """A baseline's answer, shaped like DeePCSolution (g and sigma are empty)."""

    u: np.ndarray
    y: np.ndarray
    cost: float
    status: str
    solve_time: float
    g: np.ndarray = field(default_factory=lambda: np.zeros(1))
    sigma: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))


def trajectories(data: HankelData) -> tuple[np.ndarray, np.ndarray]:
    """(u, y) of every column: (c, L, m) and (c, L, p)."""
    L = data.t_ini + data.n
    u = np.vstack((data.Up, data.Uf)).T.reshape(data.columns, L, data.m)
    y = np.vstack((data.Yp, data.Yf)).T.reshape(data.columns, L, data.p)
    return u, y


@dataclass
class ARXModel:
    """y_k = sum_{i=1..na} A_i y_{k-i} + sum_{i=1..nb} B_i u_{k-i} + b (pairing 'same')."""

    A: np.ndarray  #: (na, p, p)
    B: np.ndarray  #: (nb, p, m)
    b: np.ndarray  #: (p,)
    rmse: float = float("nan")  #: one-step residual on the identification data

    @property
    def na(self) -> int:
        return self.A.shape[0]

    @property
    def nb(self) -> int:
        return self.B.shape[0]

    @classmethod
    def identify(cls, data: HankelData, na: int = 2, nb: int = 10, ridge: float = 1e-8):
        """Least squares on all trajectories of the Hankel data (rows at k >= max(na, nb))."""
        u, y = trajectories(data)
        L = u.shape[1]
        k0 = max(na, nb)
        if k0 >= L:
            raise ValueError(f"ARX orders na={na}, nb={nb} need trajectories longer than {L}")
        rows, targets = [], []
        for k in range(k0, L):
            past_y = [y[:, k - i, :] for i in range(1, na + 1)]
            past_u = [u[:, k - i, :] for i in range(1, nb + 1)]
            rows.append(np.hstack(past_y + past_u + [np.ones((u.shape[0], 1))]))
            targets.append(y[:, k, :])
        X, Y = np.vstack(rows), np.vstack(targets)
        scale = np.maximum(np.abs(X).max(axis=0), 1e-12)
        Xs = X / scale
        theta = np.linalg.solve(Xs.T @ Xs + ridge * np.eye(Xs.shape[1]), Xs.T @ Y) / scale[:, None]
        p, m = data.p, data.m
        A = np.stack([theta[i * p : (i + 1) * p].T for i in range(na)])
        off = na * p
        B = np.stack([theta[off + i * m : off + (i + 1) * m].T for i in range(nb)])
        b = theta[-1]
        rmse = float(np.sqrt(np.mean((X @ theta - Y) ** 2)))
        return cls(A, B, b, rmse)

    def state_space(self):
        """(A, B, C) of x_k = [y_{k-1..k-na}, u_{k-1..k-nb}, 1], y_k = C x_k."""
        na, nb = self.na, self.nb
        p, m = self.b.size, self.B.shape[2]
        nx = na * p + nb * m + 1
        C = np.hstack(list(self.A) + list(self.B) + [self.b[:, None]])
        A = np.zeros((nx, nx))
        A[:p] = C  # the new y_{k} enters the first slot
        A[p : na * p, : (na - 1) * p] = np.eye((na - 1) * p)
        o = na * p
        A[o + m : o + nb * m, o : o + (nb - 1) * m] = np.eye((nb - 1) * m)
        A[-1, -1] = 1.0
        B = np.zeros((nx, m))
        B[o : o + m] = np.eye(m)
        return A, B, C

    def state(self, y_past, u_past) -> np.ndarray:
        """x from the newest-last histories y_past (>= na, p) and u_past (>= nb, m)."""
        ys = [y_past[-i] for i in range(1, self.na + 1)]
        us = [u_past[-i] for i in range(1, self.nb + 1)]
        return np.concatenate(ys + us + [np.ones(1)])


def _second_difference(n: int, p: int) -> np.ndarray:
    """(n-1)p x np matrix of y_{k+1} - 2 y_k + y_{k-1} for k = 0..n-2 (row 0 misses y_{-1})."""
    D = np.zeros(((n - 1) * p, n * p))
    eye = np.eye(p)
    for k in range(n - 1):
        D[k * p : (k + 1) * p, (k + 1) * p : (k + 2) * p] = eye
        D[k * p : (k + 1) * p, k * p : (k + 1) * p] = -2 * eye
        if k > 0:
            D[k * p : (k + 1) * p, (k - 1) * p : k * p] = eye
    return D


class ARXMPC:
    """MPC on an ARX model with the DeePC cost (6.3) minus the g/sigma terms; OSQP, built once.

    Decision z = [u (n m), s (n), e (n-1)]: s_k >= |du_k|_inf, e_k >= |a_k|_inf.
    """

    def __init__(
        self, model: ARXModel, *, n, dt, Q, R, lambda_u=0.0, lambda_a=0.0,
        u_min=-np.inf, u_max=np.inf, pairing="same", time_limit=None, eps=1e-4,
        max_iter=MAX_ITER,
    ):  # fmt: skip
        self.model, self.n, self.dt, self.pairing = model, int(n), float(dt), pairing
        A, B, C = model.state_space()
        p, m = model.b.size, B.shape[1]
        self.p, self.m = p, m
        if pairing == "same":  # horizon row 0 = the current tick, predicted from the past
            self.O, self.G = prediction_matrices(A, B, C, np.zeros((p, m)), n)
        else:  # 'next': row 0 = y_{t+1}; the newest measurement y_t is y_ini[-1]
            # x_{t+1} = xh + B u_t with xh = state of (y_ini, [u_ini, 0]), so
            # y_{t+1+k} = C A^k xh + sum_{j<k} C A^(k-j) B u_j + C B u_k
            self.O, self.G = prediction_matrices(A, A @ B, C, C @ B, n)
        self.Q = np.kron(np.eye(n), np.diag(np.broadcast_to(Q, (p,)).astype(float)))
        Rb = np.kron(np.eye(n), np.diag(np.broadcast_to(R, (m,)).astype(float)))
        self.lu, self.la = float(lambda_u), float(lambda_a)
        nu, ns, ne = n * m, n, n - 1
        self.sizes = (nu, ns, ne)
        nz = nu + ns + ne
        H = np.zeros((nz, nz))
        H[:nu, :nu] = 2 * (self.G.T @ self.Q @ self.G + Rb)
        # du rows: Du u - c, c = [u_prev, 0...]
        Du = np.eye(nu) - np.eye(nu, k=-m)
        S = np.kron(np.eye(n), np.ones((m, 1)))
        Dy = _second_difference(n, p) / self.dt**2
        self.Dy = Dy
        DaG = Dy @ self.G
        E = np.kron(np.eye(ne), np.ones((p, 1)))
        rows = [
            np.hstack((Du, -S, np.zeros((nu, ne)))),
            np.hstack((Du, S, np.zeros((nu, ne)))),
            np.hstack((DaG, np.zeros((ne * p, ns)), -E)),
            np.hstack((DaG, np.zeros((ne * p, ns)), E)),
            np.eye(nz),
        ]
        Acon = np.vstack(rows)
        self._lo_box = np.concatenate(
            (np.tile(np.broadcast_to(u_min, (m,)), n), np.zeros(ns + ne))
        ).astype(float)
        self._hi_box = np.concatenate(
            (np.tile(np.broadcast_to(u_max, (m,)), n), np.full(ns + ne, np.inf))
        ).astype(float)
        if self.lu == 0:  # the term is dropped: s free
            self._hi_box[nu : nu + ns] = 0.0
        if self.la == 0:
            self._hi_box[nu + ns :] = 0.0
        self._nrows = (nu, nu, ne * p, ne * p)
        self._solver = osqp.OSQP()
        settings = dict(
            eps_abs=eps, eps_rel=eps, max_iter=int(max_iter), polishing=True, verbose=False,
            adaptive_rho_interval=25, warm_starting=True,
        )  # fmt: skip
        if time_limit:
            settings["time_limit"] = float(time_limit)
        lo, hi = self._bounds(np.zeros(m), np.zeros(ne * p))
        self._solver.setup(
            sp.triu(sp.csc_matrix(H), format="csc"), np.zeros(nz), sp.csc_matrix(Acon),
            lo, hi, **settings,
        )  # fmt: skip
        self._Rb = Rb

    def _bounds(self, u_prev, h):
        nu, ns, ne = self.sizes
        c = np.zeros(nu)
        c[: self.m] = u_prev
        inf = np.full(nu, np.inf)
        infa = np.full(ne * self.p, np.inf)
        lo = np.concatenate((-inf, c, -infa, -h, self._lo_box))
        hi = np.concatenate((c, inf, -h, infa, self._hi_box))
        return lo, hi

    def solve(self, u_ini, y_ini, r, u_ref=None) -> Plan:
        """Plan for the histories (oldest row first) and reference r (n, p).

        u_ref (m,): input reference of the input cost ||u - u_ref||_R^2, as in DeePC.solve.
        """
        u_ini, y_ini = np.asarray(u_ini, float), np.asarray(y_ini, float)
        r = np.asarray(r, float).reshape(-1)
        ur = np.zeros((self.n, self.m)) if u_ref is None else np.tile(u_ref, (self.n, 1))
        ur = np.asarray(ur, float).reshape(-1)
        if self.pairing == "same":
            x0 = self.model.state(y_ini, u_ini)
        else:
            x0 = self.model.state(y_ini, np.vstack((u_ini, np.zeros((1, self.m)))))
        free = self.O @ x0
        nu, ns, ne = self.sizes
        # y_{-1} of the acceleration term: the newest measurement before horizon row 0
        y_prev = y_ini[-1]
        h = self.Dy @ free
        h[: self.p] += y_prev / self.dt**2
        q_u = 2 * self.G.T @ self.Q @ (free - r) - 2 * self._Rb @ ur
        q = np.concatenate((q_u, np.full(ns, self.lu), np.full(ne, self.la)))
        lo, hi = self._bounds(u_ini[-1], h)
        t0 = time.perf_counter()
        self._solver.update(q=q, l=lo, u=hi)
        res = osqp_solve(self._solver)
        dt = time.perf_counter() - t0
        status = {1: "solved", 2: "solved_inaccurate"}.get(res.info.status_val, "failed")
        if "time limit" in str(res.info.status).lower():
            status = "time_limit"
        elif res.info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED:
            # the work budget ran out: the iterate is usable when it is nearly feasible
            status = "solved_inaccurate" if res.info.prim_res <= ITERATE_TOL else "failed"
        if status == "failed" or res.x is None or not np.all(np.isfinite(res.x)):
            return Plan(np.zeros((self.n, self.m)), np.zeros((self.n, self.p)), math.nan,
                        status if status != "solved" else "failed", dt)  # fmt: skip
        u = res.x[:nu]
        y = free + self.G @ u
        du = np.diff(np.concatenate((u_ini[-1], u)).reshape(-1, self.m), axis=0)
        acc = self.Dy @ y + np.concatenate((y_prev / self.dt**2, np.zeros((ne - 1) * self.p)))
        cost = float(
            (y - r) @ self.Q @ (y - r) + (u - ur) @ self._Rb @ (u - ur)
            + self.lu * np.abs(du).max(axis=1).sum()
            + self.la * (np.abs(acc.reshape(ne, self.p)).max(axis=1).sum() if ne else 0.0)
        )  # fmt: skip
        return Plan(u.reshape(self.n, self.m), y.reshape(self.n, self.p), cost, status, dt)


class JointPID:
    """Joint-space PI(D) on inverse kinematics of the reference (boom and dipper).

    `ik(x, z) -> (q1, q2) or None` is the arm's inverse kinematics at the frozen telescope
    and shovel; `m` the number of commanded joints (2 or 4: boom, dipper first).
    """

    def __init__(self, ik, *, m=2, n=20, dt=0.05, kp=1.2, ki=0.3, kd=0.0, lookahead=0.4,
                 u_min=-np.inf, u_max=np.inf):  # fmt: skip
        self.ik, self.m, self.n, self.dt = ik, int(m), int(n), float(dt)
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.ahead = max(0, min(int(round(lookahead / dt)), n - 2))
        self.u_min = np.broadcast_to(np.asarray(u_min, float), (m,))
        self.u_max = np.broadcast_to(np.asarray(u_max, float), (m,))
        self.reset()

    def reset(self):
        """Forget the integral and derivative state."""
        self._integral = np.zeros(2)
        self._prev_err = None

    def solve(self, u_ini, y_ini, r, u_ref=None) -> Plan:
        """Plan from the IK joint error; u_ref (the hold) is not used: the joints beyond boom
        and dipper are commanded zero, which holds them."""
        t0 = time.perf_counter()
        r = np.asarray(r, float)
        q = self.ik(*np.asarray(y_ini, float)[-1][:2])
        q_now = self.ik(*r[0, :2])
        q_a = self.ik(*r[self.ahead, :2])
        q_b = self.ik(*r[self.ahead + 1, :2])
        if q is None or q_now is None or q_a is None or q_b is None:
            return Plan(np.zeros((self.n, self.m)), np.zeros_like(r), math.nan, "failed",
                        time.perf_counter() - t0)  # fmt: skip
        err = np.asarray(q_now) - np.asarray(q)
        ff = (np.asarray(q_b) - np.asarray(q_a)) / self.dt
        d = 0.0 if self._prev_err is None else (err - self._prev_err) / self.dt
        self._prev_err = err
        u2 = ff + self.kp * err + self.ki * self._integral + self.kd * d
        u = np.zeros(self.m)
        u[:2] = u2
        u_sat = np.clip(u, self.u_min, self.u_max)
        if np.all(u_sat[:2] == u[:2]):  # anti-windup: integrate only when not saturated
            self._integral += err * self.dt
        plan = np.tile(u_sat, (self.n, 1))
        return Plan(plan, np.tile(r[0], (self.n, 1)), 0.0, "solved", time.perf_counter() - t0)


# --- factories for the controller node (solver_factory(data, settings)) ----------------------
def arx_mpc_factory(na: int = 2, nb: int = 10):
    """Build ARXMPC from the artifact and the controller's settings (same cost and limits).

    `s`: the DeePCConfig fields of the controller plus ``joints`` and ``pairing``.
    """

    def make(data, s):
        model = ARXModel.identify(data, na=na, nb=nb)
        return ARXMPC(
            model, n=s["n"], dt=s["dt"], Q=s["Q"], R=s["R"], lambda_u=s["lambda_u"],
            lambda_a=s["lambda_a"], u_min=s["u_min"], u_max=s["u_max"],
            pairing=s["pairing"], time_limit=s["time_limit"],
        )  # fmt: skip

    return make


def pid_factory(telescope_stroke: float, shovel_angle: float, **gains):
    """Build JointPID with the M545's 2-DOF inverse kinematics at the frozen joints."""

    def ik(x, z):
        return inverse_kinematics_2dof(x, z, telescope_stroke, shovel_angle)

    def make(data, s):
        return JointPID(ik, m=len(s["joints"]), n=s["n"], dt=s["dt"], u_min=s["u_min"],
                        u_max=s["u_max"], **gains)  # fmt: skip

    return make

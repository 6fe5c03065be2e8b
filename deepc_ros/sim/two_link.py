"""The 2-link robotic arm of thesis section 2.1: linearized (2.17-2.25) and nonlinear models.

Two point masses m1, m2 at the ends of massless links l1, l2, absolute angles theta (link 1)
and phi (link 2) measured from the downward vertical, damped joints d1, d2 and torque inputs
(F_theta, F_phi). State x = (theta, theta_dot, phi, phi_dot), outputs y = (theta, phi).

The nonlinear equations are derived from the same Lagrangian as the thesis (2.10-2.16, with the
kinetic energy K = 1/2 (M l1^2 th'^2 + m2 l2^2 ph'^2) + m2 l1 l2 cos(th - ph) th' ph');
c = th - ph:

    M l1^2 th'' + m2 l1 l2 cos(c) ph''
        = F_th - d1 th' - M g l1 sin(th) - m2 l1 l2 sin(c) ph'^2
    m2 l1 l2 cos(c) th'' + m2 l2^2 ph''
        = F_ph - d2 ph' - m2 g l2 sin(ph) + m2 l1 l2 sin(c) th'^2

The printed (2.28) contains typesetting slips; this form linearizes exactly to (2.21)-(2.22),
which test_two_link.py checks against the Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class TwoLinkParams:
    """Physical parameters (SI units)."""

    m1: float = 1.0
    m2: float = 1.0
    l1: float = 1.0
    l2: float = 1.0
    d1: float = 0.5
    d2: float = 0.5
    g: float = 9.81


def continuous_linear(p: TwoLinkParams = TwoLinkParams()):
    """(A, B, C, D) of the linearization at theta = phi = 0 (eqs. 2.21-2.24)."""
    m1, m2, l1, l2, d1, d2, g = p.m1, p.m2, p.l1, p.l2, p.d1, p.d2, p.g
    M = m1 + m2
    A = np.array(
        [
            [0, 1, 0, 0],
            [-M * g / (m1 * l1), -d1 / (m1 * l1**2), m2 * g / (m1 * l1), d2 / (m1 * l1 * l2)],
            [0, 0, 0, 1],
            [
                M * g / (m1 * l2),
                d1 / (m1 * l1 * l2),
                -M * g / (m1 * l2),
                -M * d2 / (m1 * m2 * l2**2),
            ],
        ],
        dtype=float,
    )
    B = np.array(
        [
            [0, 0],
            [1 / (m1 * l1**2), -1 / (m1 * l1 * l2)],
            [0, 0],
            [-1 / (m1 * l1 * l2), M / (m1 * m2 * l2**2)],
        ],
        dtype=float,
    )
    C = np.array([[1, 0, 0, 0], [0, 0, 1, 0]], dtype=float)
    D = np.zeros((2, 2))
    return A, B, C, D


def zoh(A: np.ndarray, B: np.ndarray, dt: float):
    """Zero-order-hold discretization (eq. 2.25): Ad = e^{A dt}, Bd = int_0^dt e^{A s} ds B."""
    n, m = B.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = A, B
    E = expm(big * dt)
    return E[:n, :n], E[:n, n:]


class LinearTwoLink:
    """Discrete linearized 2-link (2.25): x+ = Ad x + Bd u, y = C x."""

    def __init__(self, dt: float = 0.05, params: TwoLinkParams = TwoLinkParams()):
        self.dt = dt
        A, B, self.C, self.D = continuous_linear(params)
        self.Ad, self.Bd = zoh(A, B, dt)
        self.x = np.zeros(4)

    def reset(self, x0=None) -> np.ndarray:
        """Set the state (default: hanging down at rest); returns the output."""
        self.x = np.zeros(4) if x0 is None else np.asarray(x0, dtype=float).copy()
        return self.C @ self.x

    def output(self) -> np.ndarray:
        """Current output y = C x."""
        return self.C @ self.x

    def step(self, u) -> np.ndarray:
        """Apply u for one period; return the output at the next sample."""
        self.x = self.Ad @ self.x + self.Bd @ np.asarray(u, dtype=float)
        return self.C @ self.x


def nonlinear_rhs(x: np.ndarray, u: np.ndarray, p: TwoLinkParams = TwoLinkParams()) -> np.ndarray:
    """x_dot = f(x, u) of the nonlinear 2-link (section 2.1, eq. 2.26)."""
    th, thd, ph, phd = x
    m1, m2, l1, l2, d1, d2, g = p.m1, p.m2, p.l1, p.l2, p.d1, p.d2, p.g
    M = m1 + m2
    zc, zs = np.cos(th - ph), np.sin(th - ph)
    mass = np.array([[M * l1**2, m2 * l1 * l2 * zc], [m2 * l1 * l2 * zc, m2 * l2**2]])
    rhs = np.array(
        [
            u[0] - d1 * thd - M * g * l1 * np.sin(th) - m2 * l1 * l2 * zs * phd**2,
            u[1] - d2 * phd - m2 * g * l2 * np.sin(ph) + m2 * l1 * l2 * zs * thd**2,
        ]
    )
    thdd, phdd = np.linalg.solve(mass, rhs)
    return np.array([thd, thdd, phd, phdd])


class NonlinearTwoLink:
    """Nonlinear 2-link integrated with RK4 substeps under a zero-order-hold input.

    Optional measurement noise per thesis eq. (5.9): y~ = y + eta * sign(w) * |y|, w ~ N(0, I).
    """

    def __init__(
        self,
        dt: float = 0.05,
        params: TwoLinkParams = TwoLinkParams(),
        substeps: int = 10,
        noise_eta: float = 0.0,
        seed: int = 0,
    ):
        self.dt, self.params, self.substeps, self.noise_eta = dt, params, substeps, noise_eta
        self.rng = np.random.default_rng(seed)
        self.x = np.zeros(4)

    def reset(self, x0=None) -> np.ndarray:
        """Set the state (default: hanging down at rest); returns the measured output."""
        self.x = np.zeros(4) if x0 is None else np.asarray(x0, dtype=float).copy()
        return self.output()

    def true_output(self) -> np.ndarray:
        """Angles (theta, phi) without noise."""
        return self.x[[0, 2]].copy()

    def output(self) -> np.ndarray:
        """Measured angles, with the noise of (5.9) when noise_eta > 0."""
        y = self.true_output()
        if self.noise_eta > 0:
            w = self.rng.standard_normal(y.shape)
            y = y + self.noise_eta * np.sign(w) * np.abs(y)
        return y

    def step(self, u) -> np.ndarray:
        """Apply torques u for one period (RK4 substeps); return the measured output."""
        u = np.asarray(u, dtype=float)
        h = self.dt / self.substeps
        x = self.x
        for _ in range(self.substeps):
            k1 = nonlinear_rhs(x, u, self.params)
            k2 = nonlinear_rhs(x + 0.5 * h * k1, u, self.params)
            k3 = nonlinear_rhs(x + 0.5 * h * k2, u, self.params)
            k4 = nonlinear_rhs(x + h * k3, u, self.params)
            x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        self.x = x
        return self.output()

    def tip(self) -> np.ndarray:
        """Cartesian position of the second mass (eqs. 2.1-2.4)."""
        th, _, ph, _ = self.x
        p = self.params
        return np.array(
            [p.l1 * np.sin(th) + p.l2 * np.sin(ph), -p.l1 * np.cos(th) - p.l2 * np.cos(ph)]
        )

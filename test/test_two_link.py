"""The 2-link models of thesis section 2.1."""

import numpy as np

from deepc_ros.sim.two_link import (
    LinearTwoLink,
    NonlinearTwoLink,
    TwoLinkParams,
    continuous_linear,
    nonlinear_rhs,
    zoh,
)


def _jacobian(f, x0, eps=1e-6):
    f0 = f(x0)
    J = np.zeros((f0.size, x0.size))
    for i in range(x0.size):
        dx = np.zeros_like(x0)
        dx[i] = eps
        J[:, i] = (f(x0 + dx) - f(x0 - dx)) / (2 * eps)
    return J


def test_nonlinear_model_linearizes_to_equations_2_21_and_2_22():
    p = TwoLinkParams(m1=1.3, m2=0.7, l1=0.9, l2=1.4, d1=0.3, d2=0.6)
    A, B, _, _ = continuous_linear(p)
    Jx = _jacobian(lambda x: nonlinear_rhs(x, np.zeros(2), p), np.zeros(4))
    Ju = _jacobian(lambda u: nonlinear_rhs(np.zeros(4), u, p), np.zeros(2))
    np.testing.assert_allclose(Jx, A, atol=1e-6)
    np.testing.assert_allclose(Ju, B, atol=1e-6)


def test_zoh_matches_fine_integration():
    A, B, _, _ = continuous_linear()
    Ad, Bd = zoh(A, B, 0.05)
    x, u = np.array([0.1, 0.0, -0.05, 0.2]), np.array([1.0, -0.5])
    h, xf = 0.05 / 5000, x.copy()
    for _ in range(5000):
        xf = xf + h * (A @ xf + B @ u)
    np.testing.assert_allclose(Ad @ x + Bd @ u, xf, atol=1e-5)


def test_linear_and_nonlinear_agree_for_small_angles_and_differ_for_large():
    lin, nl = LinearTwoLink(0.05), NonlinearTwoLink(0.05)
    for x0, close in ((np.array([0.01, 0, -0.01, 0]), True), (np.array([1.2, 0, 1.5, 0]), False)):
        lin.reset(x0)
        nl.reset(x0)
        for _ in range(20):
            yl, yn = lin.step([0.0, 0.0]), nl.step([0.0, 0.0])
        err = np.abs(yl - yn).max() / np.abs(x0).max()
        assert (err < 0.01) == close, err


def test_nonlinear_static_equilibrium_and_noise_model():
    p = TwoLinkParams()
    th, ph = 0.4, 0.7
    u_hold = np.array([(p.m1 + p.m2) * p.g * p.l1 * np.sin(th), p.m2 * p.g * p.l2 * np.sin(ph)])
    nl = NonlinearTwoLink(0.05, p)
    nl.reset([th, 0, ph, 0])
    for _ in range(40):
        nl.step(u_hold)
    np.testing.assert_allclose(nl.true_output(), [th, ph], atol=1e-9)
    noisy = NonlinearTwoLink(0.05, p, noise_eta=0.02, seed=1)
    noisy.reset([th, 0, ph, 0])
    ys = np.array([noisy.output() for _ in range(2000)])
    # eq. (5.9): y + eta*sign(w)*|y| -> exactly two values, +-2 % of the true output
    dev = np.abs(ys - [th, ph])
    expected = np.broadcast_to(0.02 * np.array([th, ph]), dev.shape)
    np.testing.assert_allclose(dev, expected, rtol=1e-9)
    assert 0.4 < np.mean(ys[:, 0] > th) < 0.6

"""Online data update (core/online.py): the appended columns are the loop's own rows, the
problem is rebuilt on schedule and exactly, a history break restarts the collection, and
bad settings are refused."""

import numpy as np
import pytest
from deepc_reference import two_link_closed_loop

from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.online import OnlineDeePC
from deepc_ros.sim.two_link import LinearTwoLink

T_INI, N = 4, 8
L = T_INI + N


def _data(seed=0, T=120):
    rng = np.random.default_rng(seed)
    plant = LinearTwoLink(0.05)
    plant.reset()
    u, y = rng.uniform(-3, 3, size=(T, 2)), np.zeros((T, 2))
    for k in range(T):
        y[k] = plant.output()
        plant.step(u[k])
    return HankelData.from_trajectories(u, y, T_INI, N, dt=0.05), u, y


def _config(**kw):
    args = dict(
        t_ini=T_INI, n=N, dt=0.05, Q=100.0, R=0.01, lambda_g=0.1, lambda_y=1e4,
        lambda_u=0.5, lambda_a=1e-4, u_min=-3.0, u_max=3.0,
        problem="quadratic",
    )  # fmt: skip
    args.update(kw)
    return DeePCConfig(**args)


def test_with_window_is_the_mosaic_with_one_more_window():
    d, u, y = _data()
    u2, y2 = u[:30] * 0.5, y[:30] + 1.0
    a = d.with_window(u2, y2)
    b = HankelData.from_trajectories([u, u2], [y, y2], T_INI, N, dt=0.05)
    for name in ("Up", "Yp", "Uf", "Yf"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.window_lengths == (120, 30) and a.columns == d.columns + 30 - L + 1
    with pytest.raises(ValueError, match="at least 12"):
        d.with_window(u2[:5], y2[:5])
    with pytest.raises(ValueError, match=r"u \(T, 2\) and y \(T, 2\)"):
        d.with_window(u2[:, :1], y2)


def _closed_loop(ctrl, steps, break_at=None):
    sols, calls = two_link_closed_loop(ctrl, T_INI, N, steps, break_at=break_at)
    return calls, sols


def test_rebuilds_on_schedule_from_the_rows_the_loop_passed():
    d, _, _ = _data()
    window, every = 20, 5
    ctrl = OnlineDeePC(d, _config(), window, every)
    calls, sols = _closed_loop(ctrl, 40)
    # the window fills after window - T_INI + 1 calls, then a rebuild every `every` calls
    first = window - T_INI  # index of the call that completes the window
    appended = [s.info["online_columns"] for s in sols]
    assert appended[:first] == [0] * first
    assert appended[first] == window - L + 1
    rebuilt = [k for k, s in enumerate(sols) if s.info["rebuild_time"] > 0]
    assert rebuilt == list(range(first, 40, every)), rebuilt
    assert ctrl.rebuilds == len(rebuilt)
    assert all(s.solve_time >= s.info["rebuild_time"] for s in sols)
    # the appended window is the stitched rows of the calls: the same columns, the same plan
    k = rebuilt[-1]
    span = calls[k - window + T_INI : k + 1]  # the calls whose rows make up the window
    rows_u = np.vstack([span[0][0][:-1]] + [c[0][-1:] for c in span])
    rows_y = np.vstack([span[0][1][:-1]] + [c[1][-1:] for c in span])
    fresh = DeePC(d.with_window(rows_u, rows_y), _config())
    sol = fresh.solve(*calls[k])
    assert sol.status == "solved" and sols[k].status == "solved"
    assert abs(sol.cost - sols[k].cost) <= 1e-9 * sol.cost
    np.testing.assert_allclose(sol.u, sols[k].u, atol=1e-9)


def test_a_history_break_restarts_the_collection_and_reset_returns_to_the_artifact():
    d, _, _ = _data()
    ctrl = OnlineDeePC(d, _config(), 20, 5)
    _, sols = _closed_loop(ctrl, 40, break_at=25)
    appended = [s.info["online_columns"] for s in sols]
    assert appended[24] > 0  # filled and rebuilt before the break
    # after the break no rows from before it: the window refills before the next rebuild
    assert all(s.info["rebuild_time"] == 0 for s in sols[25 : 25 + 20 - T_INI])
    ctrl.reset()
    assert ctrl.columns == d.columns
    z = np.zeros((T_INI, 2))
    assert ctrl.solve(z, z, np.zeros((N, 2))).info["online_columns"] == 0


def test_bad_settings_are_refused_by_name():
    d, _, _ = _data()
    with pytest.raises(ValueError, match="online window must be 0 or an integer >= t_ini \\+ n"):
        OnlineDeePC(d, _config(), 11, 5)
    with pytest.raises(ValueError, match="online every must be an integer >= 1"):
        OnlineDeePC(d, _config(), 20, 0)
    with pytest.raises(ValueError, match="online select must be 0 .all. or >= 2"):
        OnlineDeePC(d, _config(), 0, 5, select=1)


def test_nearest_columns_keeps_the_columns_closest_to_the_past_and_the_reference():
    """The selected columns are exactly the `count` smallest distances of [Yp; Yf] to
    [y_ini; r], in their recorded order; all columns when count covers them."""
    from deepc_ros.core.online import nearest_columns

    d, _, _ = _data()
    rng = np.random.default_rng(0)
    j = 7
    y_ini = d.Yp[:, j] + 1e-3 * rng.standard_normal(d.Yp.shape[0])
    r = d.Yf[:, j].reshape(N, 2)
    sub = nearest_columns(d, y_ini.reshape(T_INI, 2), r, 10)
    dist = ((d.Yp - y_ini[:, None]) ** 2).sum(0) + ((d.Yf - r.reshape(-1, 1)) ** 2).sum(0)
    want = np.sort(np.argsort(dist)[:10])
    assert j in want and sub.columns == 10
    np.testing.assert_array_equal(sub.Up, d.Up[:, want])
    np.testing.assert_array_equal(sub.Yf, d.Yf[:, want])
    assert nearest_columns(d, y_ini.reshape(T_INI, 2), r, d.columns + 5) is d


def test_selecting_rebuilds_on_the_nearest_columns_every_few_calls():
    """online.select: the first call builds on the selected columns, then every `every` calls
    anew; the plans are those of DeePC on exactly those columns."""
    from deepc_ros.core.online import nearest_columns

    d, _, _ = _data()
    ctrl = OnlineDeePC(d, _config(), 0, 3, select=d.columns // 2)
    assert ctrl.columns == d.columns // 2  # checked on the first columns at construction
    calls, sols = _closed_loop(ctrl, 7)
    assert ctrl.rebuilds == 3  # calls 1, 4, 7
    assert ctrl.columns == d.columns // 2
    u_ini, y_ini, r = calls[-1]
    ref = DeePC(nearest_columns(d, y_ini, r, d.columns // 2), _config()).solve(u_ini, y_ini, r)
    np.testing.assert_allclose(sols[-1].u, ref.u, atol=1e-9)
    assert all(s.info["online_columns"] == 0 for s in sols)
    # the quadratic back-end was rebuilt on the selection, its fallback not built yet
    assert ctrl._ctrl.backend.main["qp"] is None and ctrl._ctrl.data.columns == d.columns // 2


def test_a_failed_rebuild_keeps_the_previous_data(monkeypatch):
    from deepc_ros.core import online
    from deepc_ros.core.solvers.quadratic import QuadraticBackend

    d, _, _ = _data()
    ctrl = OnlineDeePC(d, _config(), 20, 5)
    built = []

    def failing(data, config):
        built.append(data.columns)
        raise ValueError("singular data")

    # neither the update of the artifact's factorizations nor a build from scratch works
    monkeypatch.setattr(QuadraticBackend, "extended", lambda self, prob, warm=None: None)
    monkeypatch.setattr(online, "DeePC", failing)
    calls, sols = _closed_loop(ctrl, 25)
    assert built and ctrl.rebuilds == 0
    assert all(s.status == "solved" and s.info["online_columns"] == 0 for s in sols)
    assert "singular data" in sols[20 - T_INI].info["online_error"]


def test_a_rebuild_updates_the_artifact_factorizations_or_builds_from_scratch(monkeypatch):
    """The quadratic back-end's rebuild extends the artifact controller's factorizations
    (its interior point fallback not built until needed); where that does not apply the
    controller is built from scratch; the plans agree and both continue the active set of
    the controller they replace."""
    from deepc_ros.core.solvers.quadratic import QuadraticBackend

    d, _, _ = _data()
    fast = OnlineDeePC(d, _config(), 20, 5)
    _, sols = _closed_loop(fast, 40)
    assert fast.rebuilds > 0 and fast._ctrl is not fast._base
    main = fast._ctrl.backend.main
    assert main["qp"] is None and main["fast"].c == fast.columns  # the fallback: not yet
    assert not main["fast"].extendable  # an extension of the artifact's problem
    monkeypatch.setattr(QuadraticBackend, "extended", lambda self, prob, warm=None: None)
    slow = OnlineDeePC(d, _config(), 20, 5)
    _, again = _closed_loop(slow, 40)
    assert slow._ctrl.backend.main["fast"].extendable  # built from scratch
    for a, b in zip(sols, again, strict=True):
        assert a.status == b.status == "solved"
        np.testing.assert_allclose(a.u, b.u, atol=1e-9)
    # the warm start across a rebuild saves active-set steps on the rebuild's own call
    monkeypatch.setattr(QuadraticBackend, "take_warm_start", lambda self, other: None)
    _, cold = _closed_loop(OnlineDeePC(d, _config(), 20, 5), 40)
    rebuilt = [k for k, s in enumerate(sols) if s.info["rebuild_time"] > 0]
    steps = [sum(x[k].iterations for k in rebuilt) for x in (sols, again, cold)]
    assert steps[0] == steps[1] < steps[2], steps

"""The controller's per-tick decision logic (core.control_loop): history, staleness, fallback,
limits, the hold of redundant joints and the run statistics. No ROS."""

from types import SimpleNamespace

import numpy as np
import pytest

from deepc_ros.core.control_loop import ERROR, OK, WARN, ControlLoop, JointHold, LoopConfig

DT = 0.05
U_MAX = 0.5


class FakeSolver:
    """Returns plans whose rows are distinguishable; statuses scripted per call."""

    def __init__(self, m=2, n=4, t_ini=3, p=2, statuses=(), plan=None):
        self.m, self.n, self.t_ini, self.p = m, n, t_ini, p
        self.statuses = list(statuses)
        self.plan = plan
        self.calls = []
        self.u_refs = []
        self.resets = 0

    def solve(self, u_ini, y_ini, r, **kwargs):
        self.calls.append((u_ini.copy(), y_ini.copy(), r.copy()))
        self.u_refs.append(kwargs.pop("u_ref", None))
        assert not kwargs, kwargs
        status = self.statuses.pop(0) if self.statuses else "solved"
        if status == "raise":
            raise RuntimeError("solver crashed")
        k = len(self.calls)
        u = (
            self.plan
            if self.plan is not None
            else (0.01 * k + 0.001 * np.arange(self.n)[:, None] * np.ones((1, self.m)))
        )
        return SimpleNamespace(
            u=np.array(u, dtype=float), status=status, cost=2.0, solve_time=0.001,
            g=np.zeros(5), sigma=np.zeros((self.t_ini, self.p)),
        )  # fmt: skip

    def reset(self):
        self.resets += 1


def make_loop(pairing="same", statuses=(), max_fallback_ticks=2, plan=None, **kw):
    solver = FakeSolver(statuses=statuses, plan=plan)
    cfg = LoopConfig(
        m=2, p=2, t_ini=3, n=4, dt=DT, u_min=-U_MAX, u_max=U_MAX, stale_timeout=2 * DT,
        max_fallback_ticks=max_fallback_ticks, pairing=pairing, **kw,
    )  # fmt: skip
    return ControlLoop(solver, cfg), solver


def run_ticks(loop, k0, k1, y_of=lambda k: [k, -k], fresh=True):
    out = []
    for k in range(k0, k1):
        t = k * DT
        out.append(loop.tick(t, y_of(k), 0.0 if fresh else t, np.zeros((4, 2))))
    return out


@pytest.mark.parametrize("pairing", ["same", "next"])
def test_loop_fills_history_with_zero_then_uses_the_commands_it_sent(pairing):
    loop, solver = make_loop(pairing)
    res = run_ticks(loop, 0, 3)
    assert [r.mode for r in res] == ["filling"] * 3
    assert all(r.level == OK and not np.any(r.u) for r in res)
    assert not solver.calls
    first = run_ticks(loop, 3, 5)
    assert [r.mode for r in first] == ["deepc", "deepc"]
    u_ini, y_ini, _ = solver.calls[0]
    np.testing.assert_array_equal(u_ini, np.zeros((3, 2)))  # the zeros actually sent
    # 'same': rows (u_i, y_i) of ticks 0..2; 'next': y one tick after each command, 1..3
    rows = [0, 1, 2] if pairing == "same" else [1, 2, 3]
    np.testing.assert_array_equal(y_ini, [[k, -k] for k in rows])
    u_ini2, _, _ = solver.calls[1]
    np.testing.assert_array_equal(u_ini2[-1], first[0].u)  # the command sent at tick 3
    assert loop.cfg.horizon_offset == (0 if pairing == "same" else 1)


def test_hold_pulls_held_joints_toward_the_pose_of_the_first_tick():
    """JointHold: u_ref = clip(gain (pose - q)) on the held inputs, 0 elsewhere; the pose is
    latched at the first tick; missing joint positions are a fault (zero, ERROR)."""
    hold = JointHold(inputs=(1,), gain=0.5, max_rate=0.1)
    loop, solver = make_loop(hold=hold)
    q_of = lambda k: np.array([0.0, 1.0 + 0.02 * k])  # noqa: E731  the held joint drifts
    for k in range(6):
        loop.tick(k * DT, [k, -k], 0.0, np.zeros((4, 2)), joints=q_of(k))
    assert loop.hold_position == (1.0,)
    assert len(solver.u_refs) == 3
    for k, u_ref in zip(range(3, 6), solver.u_refs, strict=True):
        np.testing.assert_allclose(u_ref, [0.0, 0.5 * (1.0 - q_of(k)[1])])
    far = loop.tick(6 * DT, [6, -6], 0.0, np.zeros((4, 2)), joints=[0.0, 3.0])
    np.testing.assert_allclose(solver.u_refs[-1], [0.0, -0.1])  # clipped at max_rate
    assert far.mode == "deepc"
    missing = loop.tick(7 * DT, [7, -7], 0.0, np.zeros((4, 2)), joints=[0.0, np.nan])
    assert missing.level == ERROR and not np.any(missing.u) and "held joints" in missing.message
    # a configured pose is used as given; without a hold the solver gets no u_ref at all
    fixed, solver2 = make_loop(hold=JointHold(inputs=(0,), position=(0.5,)))
    run = [fixed.tick(k * DT, [k, -k], 0.0, np.zeros((4, 2)), joints=[0.2, 0.0])
           for k in range(4)]  # fmt: skip
    assert run[-1].mode == "deepc" and fixed.hold_position == (0.5,)
    np.testing.assert_allclose(solver2.u_refs[-1], [0.3 * 0.3, 0.0])
    plain, solver3 = make_loop()
    run_ticks(plain, 0, 4)
    assert solver3.u_refs == [None]


@pytest.mark.parametrize(
    ("kw", "expect"),
    [
        (dict(inputs=()), "distinct input indices"),
        (dict(inputs=(1, 1)), "distinct input indices"),
        (dict(inputs=(0,), gain=-1.0), "gain must be >= 0"),
        (dict(inputs=(0,), max_rate=0.0), "max_rate must be > 0"),
        (dict(inputs=(0, 1), position=(0.1,)), "one finite value per hold joint \\(2\\)"),
    ],
)
def test_bad_hold_settings_are_named(kw, expect):
    with pytest.raises(ValueError, match=expect):
        JointHold(**kw)
    with pytest.raises(ValueError, match="exceed the 2 inputs"):
        make_loop(hold=JointHold(inputs=(2,)))


def test_stale_or_non_finite_input_gives_zero_error_and_recovers():
    loop, solver = make_loop()
    run_ticks(loop, 0, 6)
    assert loop.history_ready and solver.calls
    stale = loop.tick(6 * DT, [6, -6], 3 * DT, np.zeros((4, 2)))  # 3 periods old
    assert stale.mode == "stopped" and stale.level == ERROR and "stale" in stale.message
    assert not np.any(stale.u) and not loop.history_ready and solver.resets == 1
    ok_age = loop.tick(7 * DT, [7, -7], 2 * DT, np.zeros((4, 2)))  # exactly 2 periods: fine
    assert ok_age.mode == "filling" and ok_age.level == WARN  # recovering
    nan = loop.tick(8 * DT, [np.nan, 1.0], 0.0, np.zeros((4, 2)))
    assert nan.mode == "stopped" and nan.level == ERROR and not np.any(nan.u)
    missing = loop.tick(9 * DT, [1.0, 1.0], None, np.zeros((4, 2)))
    assert missing.level == ERROR and "measurements stopped" in missing.message
    calls = len(solver.calls)
    rec = run_ticks(loop, 10, 14)
    assert [r.mode for r in rec] == ["filling"] * 3 + ["deepc"]  # fresh T_ini history
    assert rec[-1].level == OK and len(solver.calls) == calls + 1
    assert loop.counts["stale"] == 2 and loop.counts["non_finite"] == 1


def test_tracking_error_guard_latches_zero_command_until_a_new_loop():
    loop, solver = make_loop(max_tracking_error=0.5)
    ok = [loop.tick(k * DT, [k, -k], 0.0, np.zeros((4, 2)), point=[5.0, 0.0],
                    point_ref=[5.3, 0.0]) for k in range(6)]  # fmt: skip
    assert ok[-1].mode == "deepc" and np.any(ok[-1].u)  # 0.3 m: within the guard
    far = loop.tick(6 * DT, [6, -6], 0.0, np.zeros((4, 2)), point=[5.0, 0.0],
                    point_ref=[5.0, 0.6])  # fmt: skip
    assert far.mode == "stopped" and far.level == ERROR and not np.any(far.u)
    assert "tracking error 0.600 m" in far.message
    calls = len(solver.calls)
    # latched: back near the reference, fresh measurements, still zero and no solve
    later = [loop.tick(k * DT, [k, -k], 0.0, np.zeros((4, 2)), point=[5.0, 0.0],
                       point_ref=[5.0, 0.0]) for k in range(7, 15)]  # fmt: skip
    assert all(r.mode == "stopped" and not np.any(r.u) for r in later)
    assert len(solver.calls) == calls and loop.counts["tracking_error_stops"] == 1
    with pytest.raises(ValueError, match="max_tracking_error"):
        make_loop(max_tracking_error=0.0)


def test_fallback_walks_the_previous_plan_then_stops_with_error():
    statuses = ["solved", "time_limit", "raise", "failed", "infeasible", "solved"]
    loop, solver = make_loop(statuses=statuses, max_fallback_ticks=2)
    run_ticks(loop, 0, 3)
    res = run_ticks(loop, 3, 9)
    plan = 0.01 + 0.001 * np.arange(4)  # plan of call 1, per row (both joints equal)
    assert [r.mode for r in res] == ["deepc", "fallback", "fallback", "stopped", "stopped",
                                     "deepc"]  # fmt: skip
    # one or two fallbacks are normal operation; the zero commands are errors; the recent
    # trouble keeps the level at WARN after recovery (TROUBLE_WARN in TROUBLE_WINDOW ticks)
    assert [r.level for r in res] == [OK, OK, OK, ERROR, ERROR, WARN]
    np.testing.assert_allclose(res[1].u, plan[1])
    np.testing.assert_allclose(res[2].u, plan[2])
    assert "RuntimeError" in res[2].message
    assert not np.any(res[3].u) and not np.any(res[4].u)
    assert loop.counts["fallbacks"] == 2 and loop.counts["zero_after_fallback"] == 2
    assert all(np.all(np.isfinite(r.u)) for r in res)


def test_commands_are_clipped_and_non_finite_plans_never_sent():
    loop, _ = make_loop(plan=np.full((4, 2), 7.0))
    run_ticks(loop, 0, 3)
    (res,) = run_ticks(loop, 3, 4)
    np.testing.assert_array_equal(res.u, [U_MAX, U_MAX])
    bad = np.full((4, 2), 0.1)
    bad[0, 1] = np.nan
    loop2, _ = make_loop(plan=bad, max_fallback_ticks=3)
    run_ticks(loop2, 0, 3)
    (res2,) = run_ticks(loop2, 3, 4)
    assert res2.mode == "stopped" and res2.level == ERROR and not np.any(res2.u)
    assert "non-finite plan" in res2.message


def test_clock_jump_back_restarts_history_and_log_covers_tracking_only():
    loop, _ = make_loop()
    for k in range(6):
        loop.tick(k * DT, [k, -k], 0.0, np.zeros((4, 2)), point=[1.0, 0.0], point_ref=[1, 1])
    m = loop.metrics()
    assert m["tracked_ticks"] == 3  # ticks 3..5: filling ticks are not tracking
    assert m["c_prec"] == pytest.approx(1.0) and m["e_max"] == pytest.approx(1.0)
    assert m["c_obj"] == pytest.approx(6.0) and m["solves"] == 3
    res = loop.tick(0.0, [0, 0], 0.0, np.zeros((4, 2)))  # simulation was reset
    assert res.mode == "filling"

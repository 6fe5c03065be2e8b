"""Tests of the pymunk M545 simulator (no ROS): kinematics, hydraulics, chassis, modes."""

import math

import numpy as np
import pytest

from deepc_ros.core.kinematics import (
    JOINT_LIMITS,
    NOMINAL_SHOVEL_XZ,
    RECOMMENDED_CIRCLE,
    forward_kinematics,
    inverse_kinematics_2dof,
    nominal_pose,
    reachable_2dof,
)
from deepc_ros.sim.m545 import M545Params, M545Sim

DT = 0.05


def run(sim, cmd, steps):
    """Step `steps` periods with a constant command; list of measurements."""
    return [sim.step(np.asarray(cmd, dtype=float)) for _ in range(steps)]


def onset_period(meas, j, threshold=1e-3):
    """Index of the first period whose end shows joint j moving."""
    for k, m in enumerate(meas):
        if abs(m.joint_velocities[j]) > threshold:
            return k
    return None


# --- kinematics -------------------------------------------------------------------------------


def test_forward_kinematics_hand_computed_poses():
    # boom level, dipper straight down, retracted, shovel along the dipper
    assert forward_kinematics([0.0, 0.0, 0.0, 0.0]) == pytest.approx([3.65, 1.2 - 2.93])
    # dipper horizontal (q1 + q2 = pi/2), stroke 1 m: reach = boom tip + 1.5 + 1 + 0.53 + 0.9
    q1 = 0.5
    x, z = forward_kinematics([q1, math.pi / 2 - q1, 1.0, 0.0])
    assert x == pytest.approx(0.8 + 2.85 * math.cos(q1) + 3.93)
    assert z == pytest.approx(1.2 + 2.85 * math.sin(q1))
    # dipper down, shovel turned 90 deg: the shovel points forward from the shovel joint
    assert forward_kinematics([0.0, 0.0, 0.5, math.pi / 2]) == pytest.approx(
        [3.65 + 0.9, 1.2 - 2.53]
    )
    # batch evaluation gives the same rows
    qs = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.5, math.pi / 2]])
    assert forward_kinematics(qs) == pytest.approx(np.array([[3.65, -1.73], [4.55, -1.33]]))


def test_inverse_kinematics_round_trip_and_workspace():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = np.array([rng.uniform(-0.1, 1.28), rng.uniform(-1.1, 1.0), 0.8, 0.0])
        sol = inverse_kinematics_2dof(*forward_kinematics(q), 0.8, 0.0)
        assert sol == pytest.approx(q[:2], abs=1e-9)
    assert forward_kinematics(nominal_pose()) == pytest.approx(NOMINAL_SHOVEL_XZ)
    (cx, cz), r = RECOMMENDED_CIRCLE
    th = np.linspace(0, 2 * np.pi, 90)
    circle = (cx + r * np.cos(th), cz + r * np.sin(th))
    assert reachable_2dof(*circle, margin=0.1).all()
    assert reachable_2dof(*circle, shovel_angle=-math.pi / 4, margin=0.1).all()
    assert not reachable_2dof(9.5, 0.0)  # beyond the reach
    assert not reachable_2dof(1.0, 0.0)  # inside the cabin
    assert M545Sim().reachable(cx, cz) is True


def test_reported_shovel_point_matches_the_physical_bodies():
    """FK of the joint readings equals the shovel body's tip in the chassis frame."""
    sim = M545Sim({"dof": 4})
    meas = run(sim, [0.3, -0.3, 0.2, 0.4], 40)[-1]
    tip_world = sim._shovel.local_to_world((0.9, 0.0))
    tip_cabin = sim._chassis.world_to_local(tip_world)
    assert np.abs(meas.true_joint_positions - nominal_pose()).max() > 0.1  # it moved
    assert meas.shovel_xz == pytest.approx(np.array(tip_cabin), abs=2e-3)


# --- hydraulics -------------------------------------------------------------------------------


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_dead_time_per_joint_and_direction(sign):
    sim = M545Sim({"dof": 4})
    pos, neg = sim.dead_times
    for j in range(4):
        sim.reset()
        cmd = np.zeros(4)
        cmd[j] = 0.2 * sign
        k = onset_period(run(sim, cmd, 20), j)
        expected = (pos if sign > 0 else neg)[j] / DT
        # the joint starts moving in the period that begins dead time after the command
        assert k is not None and abs(k - expected) <= 1, (j, k, expected)


def test_dead_time_grows_with_load_and_is_capped():
    light = M545Sim({"dof": 2})
    heavy = M545Sim({"dof": 2, "load_mass": 3000.0})
    assert heavy.dead_times[0] == pytest.approx(light.dead_times[0] + 0.15)
    k_light = onset_period(run(light, [0.2, 0, 0, 0], 20), 0)
    k_heavy = onset_period(run(heavy, [0.2, 0, 0, 0], 20), 0)
    assert k_heavy - k_light == 3
    capped = M545Params(load_mass=3000.0, dead_time_per_tonne=1.0)
    assert max(capped.dead_times()[0].max(), capped.dead_times()[1].max()) == 0.7


def test_first_order_lag_and_saturation():
    sim = M545Sim({"dof": 2, "initial_pose": (0.1, 0.6, 0.8, 0.0)})  # room to move up
    meas = run(sim, [0.3, 0, 0, 0], 50)
    v = np.array([m.joint_velocities[0] for m in meas])
    k0 = onset_period(meas, 0)
    tau = 1.0 / (2 * math.pi * 0.5)
    # 63 % of the final value one time constant after the onset (within one period)
    k63 = int(np.argmax(v >= 0.63 * 0.3))
    assert abs((k63 - k0) * DT - tau) <= DT + 1e-9
    assert v[-1] == pytest.approx(0.3, rel=0.02)
    # a command far beyond the valve saturates at the velocity limit
    sim.reset()
    fast = run(sim, [5.0, -5.0, 0, 0], 28)[-1]
    assert fast.joint_velocities[0] == pytest.approx(0.6, rel=0.03)
    assert fast.joint_velocities[1] == pytest.approx(-0.8, rel=0.03)


def test_watchdog_closes_valves_when_commands_stop():
    sim = M545Sim({"dof": 2})
    run(sim, [0.3, 0, 0, 0], 30)
    held = [sim.step(None) for _ in range(4)]  # within the 0.25 s watchdog: keeps moving
    assert all(m.joint_velocities[0] > 0.25 for m in held)
    later = [sim.step(None) for _ in range(60)]
    # valves closed: the target decays with the lag (time constant 0.32 s) to zero
    assert later[-1].actuator_targets[0] == pytest.approx(0.0, abs=1e-3)
    assert abs(later[-1].joint_velocities[0]) < 5e-3


def test_force_limit_boom_cannot_lift_past_its_limit_load():
    limit = 1.2e5  # a weak boom: 120 kN m
    params = {"dof": 2, "force_limits": (limit, 1.5e5, 6e4, 4e4)}

    def lift(load):
        sim = M545Sim({**params, "load_mass": load})
        need = sim.holding_loads()[0]
        start = sim.reset().true_joint_positions[0]
        end = run(sim, [0.2, 0, 0, 0], 40)[-1].true_joint_positions[0]
        return need, end - start

    need, moved = lift(600.0)
    assert need < 0.8 * limit and moved > 0.25  # light load: lifts at the command
    need, moved = lift(2000.0)
    assert need > 1.1 * limit and moved < 0  # over the limit: the boom sags despite "up"


def test_joint_limits_hold_under_large_commands():
    sim = M545Sim({"dof": 4})
    lo = np.array([a for a, _ in JOINT_LIMITS])
    hi = np.array([b for _, b in JOINT_LIMITS])
    for sign in (1.0, -1.0):
        for m in run(sim, sign * np.array([10.0, 10.0, 10.0, 10.0]), 120):
            q = m.true_joint_positions
            assert np.all(q >= lo - 0.01) and np.all(q <= hi + 0.01), q
            assert np.all(np.isfinite(m.shovel_xz))
        # and it reached the stops it was driven into
        end = m.true_joint_positions
        assert np.all(np.abs(end - (hi if sign > 0 else lo)) < 0.02), end


def test_frozen_joints_stay_frozen_in_2dof():
    sim = M545Sim({"dof": 2, "telescope_stroke": 1.2, "shovel_angle": -0.785})
    for m in run(sim, [0.3, -0.4, 0.5, 1.0], 60):
        assert m.true_joint_positions[2] == 1.2
        assert m.true_joint_positions[3] == -0.785
        assert m.joint_velocities[2] == 0.0 and m.joint_velocities[3] == 0.0
    assert abs(m.true_joint_positions[0] - nominal_pose(1.2, -0.785)[0]) > 0.2


# --- chassis ----------------------------------------------------------------------------------


def test_chassis_at_rest_is_level_and_imu_reads_gravity():
    sim = M545Sim({"dof": 4})
    m = run(sim, np.zeros(4), 40)[-1]
    assert abs(m.chassis_pitch) < 1e-5 and abs(m.chassis_heave) < 1e-5
    assert m.chassis_linear_acceleration == pytest.approx([0.0, 9.81], abs=1e-3)


@pytest.mark.parametrize("joint", [0, 1])
def test_chassis_mode_in_1_to_2_hz_after_abrupt_stop(joint):
    sim = M545Sim({"dof": 2})
    cmd = np.zeros(4)
    cmd[joint] = 0.4
    run(sim, cmd, 40)
    after = run(sim, np.zeros(4), 200)[15:]  # abrupt stop (after dead time and lag)
    rate = np.array([m.chassis_pitch_rate for m in after])
    assert np.abs(rate).max() > 2e-3  # the stop visibly rocks the chassis
    spectrum = np.abs(np.fft.rfft(rate - rate.mean(), 512))
    freq = np.fft.rfftfreq(512, DT)
    assert 1.0 <= freq[np.argmax(spectrum)] <= 2.0
    assert np.abs(rate[-20:]).max() < 0.05 * np.abs(rate).max()  # damped


# --- noise, determinism, errors ---------------------------------------------------------------


def test_measurement_noise_follows_eq_5_9():
    eta = 0.02
    sim = M545Sim({"dof": 2, "noise_eta": eta}, seed=5)
    meas = run(sim, [0.1, 0.1, 0, 0], 50)
    y = np.array([np.r_[m.joint_positions, m.shovel_xz] for m in meas])
    true = np.array([np.r_[m.true_joint_positions, m.true_shovel_xz] for m in meas])
    assert np.abs(y - true) == pytest.approx(eta * np.abs(true))
    signs = np.sign(y - true)[np.abs(true) > 1e-3]
    assert 0.3 < np.mean(signs > 0) < 0.7  # white, both signs
    assert forward_kinematics(meas[-1].true_joint_positions) == pytest.approx(true[-1, 4:])


def test_same_seed_gives_bit_identical_trajectories():
    cmds = np.random.default_rng(0).uniform(-0.4, 0.4, size=(80, 4))

    def trajectory(seed):
        sim = M545Sim({"dof": 4, "noise_eta": 0.01}, seed=seed)
        return np.array(
            [np.r_[m.joint_positions, m.shovel_xz, m.chassis_pitch] for m in map(sim.step, cmds)]
        )

    a, b = trajectory(7), trajectory(7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, trajectory(8))
    # reset replays the same episode
    sim = M545Sim({"dof": 4, "noise_eta": 0.01}, seed=7)
    run(sim, [0.2, 0.2, 0.2, 0.2], 10)
    sim.reset()
    again = np.array(
        [np.r_[m.joint_positions, m.shovel_xz, m.chassis_pitch] for m in map(sim.step, cmds)]
    )
    assert np.array_equal(a, again)


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown M545 parameter 'dofs'"):
        M545Sim({"dofs": 2})
    with pytest.raises(ValueError, match="'dof'"):
        M545Sim({"dof": 3})
    with pytest.raises(ValueError, match="telescope_stroke"):
        M545Sim({"telescope_stroke": 2.5})
    sim = M545Sim()
    with pytest.raises(ValueError, match="shape"):
        sim.step([0.1, 0.2])
    with pytest.raises(ValueError, match="non-finite"):
        sim.step([math.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="outside the joint ranges"):
        sim.reset([2.0, 0.0, 0.8, 0.0])
    assert sim.dt == DT and sim.t == 0.0


def test_encoder_model_quantizes_the_joints_and_derives_the_shovel_point_from_them():
    """encoder_noise/encoder_step: measured joints lie on the quantization grid near the true
    ones, the measured shovel point is the forward kinematics of the measured joints."""
    from deepc_ros.core.kinematics import forward_kinematics
    from deepc_ros.sim.m545 import ENCODER_NOISE, ENCODER_STEP, M545Sim

    sim = M545Sim({"dof": 2, "encoder_noise": ENCODER_NOISE, "encoder_step": ENCODER_STEP})
    sim.reset()
    errors = []
    for _ in range(100):
        m = sim.step(np.array([0.05, -0.05, 0.0, 0.0]))
        steps = m.joint_positions / np.asarray(ENCODER_STEP)
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
        np.testing.assert_allclose(m.shovel_xz, forward_kinematics(m.joint_positions))
        errors.append(m.joint_positions - m.true_joint_positions)
    e = np.array(errors)[:, :2]
    assert 2e-4 < e.std() < 1e-3 and np.abs(e).max() < 5 * ENCODER_NOISE[0] + ENCODER_STEP[0]
    with pytest.raises(ValueError, match="encoder_noise"):
        M545Sim({"encoder_noise": (-1.0, 0.0, 0.0, 0.0)})

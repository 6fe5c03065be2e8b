"""pymunk model of the Menzi Muck M545 arm on its sprung chassis, with its valve hydraulics.

A 2-D side view. World frame: x forward, z up (pymunk's y), gravity -z. The **cabin frame** is
fixed to the chassis body: origin at the chassis reference point (the pitch axis, about 1 m above
the ground), x forward, z up. Everything this module reports about the arm is in the cabin frame,
as on the machine, where the shovel point comes from the joint encoders by forward kinematics.

Joints, geometry and kinematics (forward and 2-DOF inverse kinematics, the nominal pose and
the recommended circle) live in `deepc_ros.core.kinematics`, which the rest of the package
uses without the physics. Link masses: chassis 9.3 t, boom 1.2 t, dipper 0.7 t, telescope and
shovel 0.4 t each, plus `load_mass` in the shovel. The shovel reaches up to 8.1 m ahead of the
cabin origin (about 10 m from the rear legs).

Hydraulics per joint, in this order (each period of ``dt`` = 0.05 s, physics in ``substeps``):
the command is saturated to the velocity limit, delayed by a dead time (positive and negative
commands have their own dead time, both growing with the load, capped at ``dead_time_max``;
rounded to whole periods), passed through a first-order lag of bandwidth ``lag_bandwidth`` and
then drives a pymunk motor whose torque (force for the telescope) is limited: a joint follows its
velocity target unless gravity, load or inertia need more than the limit, in which case it sags.
Joint ranges are hard stops. A watchdog closes the valves when no command arrives for
``watchdog_timeout``.

Default hydraulics: dead time boom +0.20/-0.15 s, dipper +0.15/-0.20 s, telescope 0.15 s,
shovel 0.10 s, +0.05 s per tonne of load, at most 0.7 s; lag 0.5 Hz (time constant 0.32 s);
velocity limits 0.6, 0.8 rad/s, 0.5 m/s, 1.0 rad/s; force limits 250, 150 kN m, 60 kN, 40 kN m
(at the nominal pose the boom holds 60 kN m unloaded, 190 kN m with 3 t).

The chassis rests on two damped springs (legs at +-2.2 m) and may heave and pitch about its
reference point; arm motion excites its pitch/heave modes: about 1.5-1.7 Hz unloaded and 1 Hz
with 3 t in the shovel, damping ratio about 0.1. The legs are levelled at every reset, so a
reset starts at rest with the chassis horizontal. The IMU quantities follow REP-103 (pitch
positive nose down). Physics accuracy: 10 substeps stay within 5 mm of 40 substeps over 20 s.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pymunk

from deepc_ros.core.kinematics import (
    BOOM_LENGTH,
    BOOM_PIVOT,
    DIPPER_LENGTH,
    DIPPER_OFFSET,
    JOINT_LIMITS,
    NOMINAL_SHOVEL,
    NOMINAL_TELESCOPE,
    SHOVEL_LENGTH,
    TELESCOPE_TO_SHOVEL,
    forward_kinematics,
    nominal_pose,
    reachable_2dof,
)

GRAVITY = 9.81
_LOWER = np.array([lo for lo, _ in JOINT_LIMITS])
_UPPER = np.array([hi for _, hi in JOINT_LIMITS])
_LOWER_L = _LOWER.tolist()
_UPPER_L = _UPPER.tolist()


def _vec4(value, name: str) -> tuple[float, ...]:
    """A scalar or 4-sequence as a tuple of 4 floats (ValueError naming `name` otherwise)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"M545 parameter '{name}' must be numbers, got {value!r}") from None
    if arr.ndim == 0:
        arr = np.full(4, float(arr))
    if arr.shape != (4,):
        raise ValueError(f"M545 parameter '{name}' needs 4 values (one per joint)")
    return tuple(float(v) for v in arr)


def _whole(value, name: str) -> int:
    """`value` as an int if it is a whole number (ValueError naming `name` otherwise)."""
    if isinstance(value, bool) or not float(value).is_integer():
        raise ValueError(f"M545 parameter '{name}' must be a whole number, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class M545Params:
    """Simulator parameters (units in brackets). Override by keyword or `from_overrides`."""

    dof: int = 2  #: 2 (boom, dipper; telescope and shovel frozen) or 4
    dt: float = 0.05  #: control period [s]
    substeps: int = 10  #: physics steps per period
    solver_iterations: int = 10  #: pymunk constraint iterations per physics step
    telescope_stroke: float = NOMINAL_TELESCOPE  #: frozen telescope stroke in 2-DOF [m]
    shovel_angle: float = NOMINAL_SHOVEL  #: frozen shovel angle in 2-DOF [rad]
    initial_pose: tuple | None = None  #: joint positions at reset; None: nominal_pose()
    #: dead time of positive / negative commands per joint [s]
    dead_time_pos: tuple = (0.20, 0.15, 0.15, 0.10)
    dead_time_neg: tuple = (0.15, 0.20, 0.15, 0.10)
    dead_time_per_tonne: float = 0.05  #: extra dead time per 1000 kg of load_mass [s]
    dead_time_max: float = 0.7  #: cap on any dead time [s]
    lag_bandwidth: tuple = (0.5, 0.5, 0.5, 0.5)  #: first-order lag corner frequency [Hz]
    velocity_limits: tuple = (0.6, 0.8, 0.5, 1.0)  #: [rad/s, rad/s, m/s, rad/s]
    force_limits: tuple = (2.5e5, 1.5e5, 6.0e4, 4.0e4)  #: [N m, N m, N, N m]
    load_mass: float = 0.0  #: payload in the shovel [kg] (machine rating 3000)
    noise_eta: float = 0.0  #: measurement noise level eta of thesis eq. (5.9)
    #: joint encoder model instead: white noise std and quantization step per joint
    #: [rad, rad, m, rad] (0: none); the shovel point is then the forward kinematics of the
    #: measured joints, as on the machine (see ENCODER_NOISE / ENCODER_STEP)
    encoder_noise: tuple = (0.0, 0.0, 0.0, 0.0)
    encoder_step: tuple = (0.0, 0.0, 0.0, 0.0)
    watchdog_timeout: float = 0.25  #: valves close this long after the last command [s]
    link_masses: tuple = (1200.0, 700.0, 400.0, 400.0)  #: boom, dipper, telescope, shovel [kg]
    chassis_mass: float = 9300.0  #: [kg] (machine about 12 t with the arm)
    chassis_inertia: float = 1.4e4  #: pitch inertia about the chassis centre of mass [kg m^2]
    chassis_cog: tuple = (-0.6, 0.0)  #: chassis centre of mass in the cabin frame [m]
    leg_x: tuple = (2.2, -2.2)  #: front and rear leg positions in the cabin frame [m]
    leg_stiffness: float = 8.0e5  #: per leg [N/m]
    leg_damping: float = 2.0e4  #: per leg [N s/m]

    _VECTORS = (
        "dead_time_pos",
        "dead_time_neg",
        "lag_bandwidth",
        "velocity_limits",
        "force_limits",
        "link_masses",
        "encoder_noise",
        "encoder_step",
    )

    def __post_init__(self):
        for name in ("dof", "substeps", "solver_iterations"):
            object.__setattr__(self, name, _whole(getattr(self, name), name))
        for name in ("chassis_cog", "leg_x"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2:
                raise ValueError(f"M545 parameter '{name}' needs 2 values")
            object.__setattr__(self, name, value)
        for name in self._VECTORS:
            object.__setattr__(self, name, _vec4(getattr(self, name), name))
        if self.initial_pose is not None:
            object.__setattr__(self, "initial_pose", _vec4(self.initial_pose, "initial_pose"))
        self.validate()

    def validate(self) -> None:
        """ValueError naming the first out-of-range parameter."""
        if self.dof not in (2, 4):
            raise ValueError(f"M545 parameter 'dof' must be 2 or 4, got {self.dof}")
        if not self.dt > 0 or self.substeps < 1 or self.solver_iterations < 1:
            raise ValueError("M545 parameters 'dt', 'substeps', 'solver_iterations' must be > 0")
        lo, hi = JOINT_LIMITS[2]
        if not lo <= self.telescope_stroke <= hi:
            raise ValueError(f"M545 parameter 'telescope_stroke' must be in [{lo}, {hi}] m")
        lo, hi = JOINT_LIMITS[3]
        if not lo <= self.shovel_angle <= hi:
            raise ValueError(f"M545 parameter 'shovel_angle' must be in [{lo}, {hi}] rad")
        checks = {
            "dead_time_pos": min(self.dead_time_pos) >= 0,
            "dead_time_neg": min(self.dead_time_neg) >= 0,
            "dead_time_per_tonne": self.dead_time_per_tonne >= 0,
            "dead_time_max": self.dead_time_max >= 0,
            "lag_bandwidth": min(self.lag_bandwidth) > 0,
            "velocity_limits": min(self.velocity_limits) > 0,
            "force_limits": min(self.force_limits) > 0,
            "load_mass": self.load_mass >= 0,
            "noise_eta": self.noise_eta >= 0,
            "encoder_noise": min(self.encoder_noise) >= 0,
            "encoder_step": min(self.encoder_step) >= 0,
            "watchdog_timeout": self.watchdog_timeout > 0,
            "link_masses": min(self.link_masses) > 0,
            "chassis_mass": self.chassis_mass > 0,
            "chassis_inertia": self.chassis_inertia > 0,
            "leg_stiffness": self.leg_stiffness > 0,
            "leg_damping": self.leg_damping >= 0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or not np.all(np.isfinite(value)):
                raise ValueError(f"M545 parameter '{name}' out of range: {value}")
        if not self.leg_x[1] < self.chassis_cog[0] < self.leg_x[0]:
            raise ValueError("M545 parameter 'chassis_cog' must lie between the legs")

    @classmethod
    def from_overrides(cls, overrides=None) -> M545Params:
        """Params from None, an M545Params or a dict of field overrides (unknown key: error)."""
        if overrides is None:
            return cls()
        if isinstance(overrides, cls):
            return overrides
        known = {f.name for f in dataclasses.fields(cls)}
        for key in overrides:
            if key not in known:
                raise ValueError(
                    f"unknown M545 parameter '{key}' (known: {', '.join(sorted(known))})"
                )
        return cls(**dict(overrides))

    def dead_times(self) -> tuple[np.ndarray, np.ndarray]:
        """Effective (positive, negative) dead times [s] per joint, load included and capped."""
        extra = self.dead_time_per_tonne * self.load_mass / 1000.0
        pos = np.minimum(np.asarray(self.dead_time_pos) + extra, self.dead_time_max)
        neg = np.minimum(np.asarray(self.dead_time_neg) + extra, self.dead_time_max)
        return pos, neg


@dataclass
class M545Measurement:
    """What the machine reports after a period (cabin frame; REP-103 signs for the IMU).

    `joint_positions` and `shovel_xz` carry the measurement noise (5.9) when noise_eta > 0;
    `true_joint_positions` and `true_shovel_xz` are the noise-free values.
    """

    t: float  #: simulated time [s]
    joint_positions: np.ndarray  #: (4,) rad, rad, m, rad
    joint_velocities: np.ndarray  #: (4,) rad/s, rad/s, m/s, rad/s (noise free)
    shovel_xz: np.ndarray  #: (2,) shovel contact point [m]
    true_joint_positions: np.ndarray
    true_shovel_xz: np.ndarray
    #: chassis rotation about the cabin y axis (y to the left, so positive = nose down) [rad]
    chassis_pitch: float
    chassis_pitch_rate: float  #: [rad/s], same sign convention
    #: (2,) accelerometer at the cabin origin, x and z in the cabin frame, gravity included
    #: (about (0, +9.81) at rest) [m/s^2], average over the last period
    chassis_linear_acceleration: np.ndarray
    chassis_heave: float  #: vertical displacement of the cabin origin from its level pose [m]
    #: (4,) velocity targets the valves deliver now (after saturation, dead time and lag)
    actuator_targets: np.ndarray = field(default_factory=lambda: np.zeros(4))


# --- measurement noise -----------------------------------------------------------------------
#: A sensor set like the machine's, for `encoder_noise` / `encoder_step` (assumed, typical of
#: the class of sensors, not measured on an M545): absolute rotary encoders of 14 bit on boom,
#: dipper and shovel (step 2 pi / 2^14 = 0.38 mrad) with 0.5 mrad (0.03 deg) white noise, and
#: a linear position sensor on the telescope with 0.1 mm steps and 0.5 mm noise. Through the
#: kinematics that is 2-4 mm at the shovel point (5-6 m reach): far less than (5.9) at
#: eta = 0.02 (+-0.11 m at x = 5.5 m), which models a poor shovel position estimate.
ENCODER_NOISE = (5e-4, 5e-4, 5e-4, 5e-4)
ENCODER_STEP = (2 * math.pi / 2**14, 2 * math.pi / 2**14, 1e-4, 2 * math.pi / 2**14)


def encoder_reading(q, sigma, step, w) -> np.ndarray:
    """Joint positions as encoders read them: q + sigma * w, quantized to `step` (0: none)."""
    y = np.asarray(q, dtype=float) + np.asarray(sigma, dtype=float) * np.asarray(w)
    step = np.asarray(step, dtype=float)
    return np.where(step > 0, np.round(y / np.where(step > 0, step, 1.0)) * step, y)


def apply_noise(y, eta: float, w) -> np.ndarray:
    """Thesis eq. (5.9): y + eta * sign(w) * |y|, element-wise (w: standard normal draws)."""
    y = np.asarray(y, dtype=float)
    return y + eta * np.sign(w) * np.abs(y)


# --- simulator --------------------------------------------------------------------------------


def _rod_moment(mass: float, length: float) -> float:
    return mass * length * length / 12.0


class M545Sim:
    """The M545 arm and chassis; `step` advances one control period `dt` (0.05 s).

    `params`: None, an `M545Params` or a dict of its fields. `seed` feeds the noise generator;
    same seed, params and commands give bit-identical measurements.
    """

    def __init__(self, params=None, seed: int = 0):
        self.params = M545Params.from_overrides(params)
        self.seed = int(seed)
        self.dt = float(self.params.dt)
        p = self.params
        self._h = self.dt / p.substeps
        pos, neg = p.dead_times()
        self._delay_pos = [int(round(d / self.dt)) for d in pos]
        self._delay_neg = [int(round(d / self.dt)) for d in neg]
        self._hist_len = max(self._delay_pos + self._delay_neg) + 1
        self._lag_a = [1.0 - math.exp(-2 * math.pi * bw * self._h) for bw in p.lag_bandwidth]
        self._vmax = list(p.velocity_limits)
        self._active = [True, True, p.dof == 4, p.dof == 4]
        self._n_active = p.dof  # active joints are the first `dof` ones
        self.reset()

    # -- public API ----------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulated time [s] since the last reset."""
        return self._k * self.dt

    @property
    def command(self) -> np.ndarray:
        """The last command given to `step` (4,), before saturation and watchdog."""
        return np.array(self._last_cmd)

    @property
    def dead_times(self) -> tuple[np.ndarray, np.ndarray]:
        """Dead times in use (positive, negative commands) per joint [s], whole periods."""
        return (
            np.array(self._delay_pos, dtype=float) * self.dt,
            np.array(self._delay_neg, dtype=float) * self.dt,
        )

    def reachable(self, x, z, margin: float = 0.05):
        """`reachable_2dof` with this simulator's frozen telescope and shovel."""
        p = self.params
        return reachable_2dof(x, z, p.telescope_stroke, p.shovel_angle, margin)

    def holding_loads(self) -> np.ndarray:
        """Static torque/force (4,) each actuator needs against gravity now [N m, N m, N, N m].

        Positive is the joint's positive direction; compare with `params.force_limits` to see
        whether a joint can hold (or lift) its load. Frozen joints report 0.
        """
        links = [self._boom, self._dipper] + (
            [self._tele, self._shovel] if self._tele is not None else []
        )

        def moment(bodies, pivot):
            return sum(
                b.mass * GRAVITY * (b.local_to_world(b.center_of_gravity)[0] - pivot[0])
                for b in bodies
            )

        out = np.zeros(4)
        out[0] = moment(links, self._boom.position)
        out[1] = moment(links[1:], self._dipper.position)
        if self._tele is not None:
            mass = self._tele.mass + self._shovel.mass
            out[2] = mass * GRAVITY * math.sin(self._dipper.angle)
            out[3] = moment(links[3:], self._shovel.position)
        return out

    def reset(self, joint_positions=None, seed: int | None = None) -> M545Measurement:
        """Rebuild the machine at rest at `joint_positions` (default: params.initial_pose or the
        nominal pose); in 2-DOF the telescope and shovel entries are the frozen values.
        Restarts time and the noise generator (from `seed`, default the constructor's)."""
        p = self.params
        if joint_positions is None:
            joint_positions = p.initial_pose
        if joint_positions is None:
            q = nominal_pose(p.telescope_stroke, p.shovel_angle)
        else:
            q = np.array(_vec4(joint_positions, "joint_positions"))
        if p.dof == 2:
            q[2], q[3] = p.telescope_stroke, p.shovel_angle
        if not np.all(np.isfinite(q)) or np.any(q < _LOWER) or np.any(q > _UPPER):
            raise ValueError(f"initial joint positions {q.tolist()} outside the joint ranges")
        if seed is not None:
            self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._k = 0
        self._hist = [[0.0] * 4 for _ in range(self._hist_len)]
        self._last_cmd = [0.0] * 4
        self._cmd_age = math.inf
        self._target = [0.0] * 4
        self._build(q)
        self._acc = (0.0, 0.0)
        return self._measure()

    def step(self, joint_velocity_cmd=None) -> M545Measurement:
        """Advance one period with a (4,) velocity command (boom, dipper, telescope, shovel).

        None means no new command this period: the last one holds until the watchdog closes
        the valves. Commands to frozen joints are ignored. ValueError for a wrong shape or a
        non-finite value (a command to the machine is never NaN/inf).
        """
        p = self.params
        if joint_velocity_cmd is None:
            self._cmd_age += self.dt
        else:
            cmd = np.asarray(joint_velocity_cmd, dtype=float)
            if cmd.shape != (4,):
                raise ValueError(f"joint velocity command must have shape (4,), got {cmd.shape}")
            if not np.all(np.isfinite(cmd)):
                raise ValueError("non-finite joint velocity command")
            self._last_cmd = [float(v) for v in cmd]
            self._cmd_age = 0.0
        live = self._cmd_age < p.watchdog_timeout - 1e-9
        valve = [0.0] * 4
        for j in range(4):
            if live and self._active[j]:
                vmax = self._vmax[j]
                valve[j] = min(max(self._last_cmd[j], -vmax), vmax)
        # dead time: positive and negative parts of the command have their own delay line
        hist = self._hist
        n = self._hist_len
        hist[self._k % n] = valve
        delayed = [0.0] * 4
        for j in range(4):
            dp = self._delay_pos[j]
            dn = self._delay_neg[j]
            # slots not written since the reset hold zeros
            up = hist[(self._k - dp) % n][j]
            un = hist[(self._k - dn) % n][j]
            delayed[j] = max(up, 0.0) + min(un, 0.0)
        v0 = self._origin_velocity()
        for _ in range(p.substeps):
            self._substep(delayed)
        v1 = self._origin_velocity()
        self._acc = ((v1[0] - v0[0]) / self.dt, (v1[1] - v0[1]) / self.dt)
        self._k += 1
        return self._measure()

    # -- construction --------------------------------------------------------------------------

    def _build(self, q) -> None:
        """Create the pymunk space with the arm at `q` and the legs levelled."""
        p = self.params
        space = pymunk.Space()
        space.gravity = (0.0, -GRAVITY)
        space.iterations = p.solver_iterations
        static = space.static_body
        m_boom, m_dip = p.link_masses[:2]

        chassis = pymunk.Body(p.chassis_mass, p.chassis_inertia)
        chassis.center_of_gravity = p.chassis_cog
        chassis.position = (0.0, 0.0)
        space.add(chassis)

        t1 = q[0]
        t2 = q[0] + q[1] - DIPPER_OFFSET
        u2 = (math.cos(t2), math.sin(t2))
        boom = pymunk.Body(m_boom, _rod_moment(m_boom, BOOM_LENGTH))
        boom.center_of_gravity = (0.45 * BOOM_LENGTH, 0.0)
        boom.angle = t1  # angle before position: pymunk turns a body about its centre of mass
        boom.position = BOOM_PIVOT
        tip = (
            BOOM_PIVOT[0] + BOOM_LENGTH * math.cos(t1),
            BOOM_PIVOT[1] + BOOM_LENGTH * math.sin(t1),
        )
        # the link beyond the dipper pivot is one body in 2-DOF (telescope and shovel frozen)
        if p.dof == 2:
            parts = self._dipper_assembly_parts(q[2], q[3])
            m = sum(pm for pm, _, _ in parts)
            cx = sum(pm * c[0] for pm, c, _ in parts) / m
            cz = sum(pm * c[1] for pm, c, _ in parts) / m
            inertia = sum(i + pm * ((c[0] - cx) ** 2 + (c[1] - cz) ** 2) for pm, c, i in parts)
            dipper = pymunk.Body(m, inertia)
            dipper.center_of_gravity = (cx, cz)
        else:
            dipper = pymunk.Body(m_dip, _rod_moment(m_dip, DIPPER_LENGTH + 0.5))
            dipper.center_of_gravity = (0.5 * DIPPER_LENGTH, 0.0)
        dipper.angle = t2
        dipper.position = tip
        space.add(boom, dipper)

        # legs: vertical damped springs, rest lengths chosen to level the chassis at this pose
        self._bodies = [chassis, boom, dipper]
        self._leg_len = 1.0
        springs = []
        for lx in p.leg_x:
            anchor = (lx, -0.5)
            ground = (lx, -0.5 - self._leg_len)
            spring = pymunk.DampedSpring(
                static, chassis, ground, anchor, self._leg_len, p.leg_stiffness, p.leg_damping
            )
            springs.append(spring)
        # the chassis reference point may only move vertically (heave) and rotate (pitch)
        groove = pymunk.GrooveJoint(static, chassis, (0.0, -1.0), (0.0, 1.0), (0.0, 0.0))
        space.add(groove, *springs)

        motors = []
        m = pymunk.SimpleMotor(chassis, boom, 0.0)
        m.max_force = p.force_limits[0]
        motors.append(m)
        space.add(
            pymunk.PivotJoint(chassis, boom, BOOM_PIVOT),
            pymunk.RotaryLimitJoint(chassis, boom, *JOINT_LIMITS[0]),
            m,
        )
        m = pymunk.SimpleMotor(boom, dipper, 0.0)
        m.max_force = p.force_limits[1]
        motors.append(m)
        lo, hi = JOINT_LIMITS[1]
        space.add(
            pymunk.PivotJoint(boom, dipper, tip),
            pymunk.RotaryLimitJoint(boom, dipper, lo - DIPPER_OFFSET, hi - DIPPER_OFFSET),
            m,
        )
        self._tele = self._shovel = self._drive = None
        if p.dof == 4:
            self._build_wrist(space, dipper, q, u2)
        self._space = space
        self._chassis, self._boom, self._dipper = chassis, boom, dipper
        self._motors = motors
        self._level(springs)
        self._warm_start()

    def _dipper_assembly_parts(self, stroke, q4):
        """(mass, cog in dipper frame, own inertia) of dipper, telescope, shovel and load."""
        _, m_dip, m_tel, m_sho = self.params.link_masses
        base = DIPPER_LENGTH + stroke
        joint = base + TELESCOPE_TO_SHOVEL
        c4, s4 = math.cos(q4), math.sin(q4)
        parts = [
            (m_dip, (0.5 * DIPPER_LENGTH, 0.0), _rod_moment(m_dip, DIPPER_LENGTH + 0.5)),
            (m_tel, (base - 0.4, 0.0), _rod_moment(m_tel, 1.8)),
            (m_sho, (joint + 0.5 * SHOVEL_LENGTH * c4, 0.5 * SHOVEL_LENGTH * s4), 60.0),
        ]
        if self.params.load_mass > 0:
            parts.append(
                (
                    self.params.load_mass,
                    (joint + 0.6 * SHOVEL_LENGTH * c4, 0.6 * SHOVEL_LENGTH * s4),
                    0.0,
                )
            )
        return parts

    def _build_wrist(self, space, dipper, q, u2) -> None:
        """Telescope (prismatic, driven through a kinematic control body) and shovel."""
        p = self.params
        _, _, m_tel, m_sho = p.link_masses
        t2 = dipper.angle
        base = (
            dipper.position[0] + (DIPPER_LENGTH + q[2]) * u2[0],
            dipper.position[1] + (DIPPER_LENGTH + q[2]) * u2[1],
        )
        tele = pymunk.Body(m_tel, _rod_moment(m_tel, 1.8))
        tele.center_of_gravity = (-0.4, 0.0)
        tele.angle = t2
        tele.position = base
        joint = (base[0] + TELESCOPE_TO_SHOVEL * u2[0], base[1] + TELESCOPE_TO_SHOVEL * u2[1])
        load = p.load_mass
        m4 = m_sho + load
        cog = (0.5 * SHOVEL_LENGTH * m_sho + 0.6 * SHOVEL_LENGTH * load) / m4
        inertia = (
            60.0
            + m_sho * (0.5 * SHOVEL_LENGTH - cog) ** 2
            + load * (0.6 * SHOVEL_LENGTH - cog) ** 2
        )
        shovel = pymunk.Body(m4, inertia)
        shovel.center_of_gravity = (cog, 0.0)
        shovel.angle = t2 + q[3]
        shovel.position = joint
        space.add(tele, shovel)
        lo, hi = JOINT_LIMITS[2]
        # slides on the dipper line, within the stroke; turns with the dipper
        slide = pymunk.GrooveJoint(
            dipper, tele, (DIPPER_LENGTH + lo, 0.0), (DIPPER_LENGTH + hi, 0.0), (0.0, 0.0)
        )
        gear = pymunk.GearJoint(dipper, tele, 0.0, 1.0)
        # linear motor (pymunk has none): a pin between dipper pivot and telescope, both on the
        # dipper line, whose length is moved by v*h every physics step and fully corrected in
        # one step (error_bias 0), with at most the telescope force; reactions act on the dipper
        drive = pymunk.PinJoint(dipper, tele, (0.0, 0.0), (0.0, 0.0))
        drive.error_bias = 0.0
        drive.distance = DIPPER_LENGTH + q[2]
        drive.max_force = p.force_limits[2]
        motor = pymunk.SimpleMotor(tele, shovel, 0.0)
        motor.max_force = p.force_limits[3]
        self._shovel_motor = motor
        lo, hi = JOINT_LIMITS[3]
        space.add(
            slide,
            gear,
            drive,
            pymunk.PivotJoint(tele, shovel, joint),
            pymunk.RotaryLimitJoint(tele, shovel, lo, hi),
            motor,
        )
        self._tele, self._shovel, self._drive = tele, shovel, drive

    def _level(self, springs) -> None:
        """Set the leg rest lengths so that the machine is in equilibrium level at rest."""
        bodies = [b for b in self._space.bodies if b.body_type == pymunk.Body.DYNAMIC]
        weight = sum(b.mass for b in bodies) * GRAVITY
        x_cg = sum(b.mass * b.local_to_world(b.center_of_gravity)[0] for b in bodies) / sum(
            b.mass for b in bodies
        )
        xf, xr = self.params.leg_x
        f_front = weight * (x_cg - xr) / (xf - xr)
        f_rear = weight - f_front
        if f_front <= 0 or f_rear <= 0:
            raise ValueError(
                "the machine tips over at this pose (centre of mass outside the legs)"
            )
        for spring, force in zip(springs, (f_front, f_rear), strict=True):
            spring.rest_length = self._leg_len + force / self.params.leg_stiffness

    def _warm_start(self, steps: int = 20) -> None:
        """Let the solver find the holding impulses, then put every body back at rest.

        pymunk warm-starts each constraint from its last impulse; without this the first
        physics steps after a reset would let the arm sag slightly before the motors hold.
        """
        bodies = [b for b in self._space.bodies if b.body_type == pymunk.Body.DYNAMIC]
        poses = [(b.angle, b.position) for b in bodies]
        for _ in range(steps):
            self._substep([0.0] * 4)
        for b, (angle, position) in zip(bodies, poses, strict=True):
            b.angle = angle
            b.position = position
            b.velocity = (0.0, 0.0)
            b.angular_velocity = 0.0

    # -- stepping ------------------------------------------------------------------------------

    def _origin_velocity(self):
        v = self._chassis.velocity_at_world_point(self._chassis.position)
        return (v[0], v[1])

    def _substep(self, delayed) -> None:
        """Lag, end stops, motor rates and one physics step."""
        target = self._target
        lag = self._lag_a
        for j in range(self._n_active):
            target[j] += lag[j] * (delayed[j] - target[j])
        q = self._positions()
        rates = list(target)
        for j in range(self._n_active):
            # a cylinder at its end stop cannot move further out
            v = rates[j]
            if (v > 0.0 and q[j] >= _UPPER_L[j]) or (v < 0.0 and q[j] <= _LOWER_L[j]):
                rates[j] = 0.0
        self._motors[0].rate = -rates[0]
        self._motors[1].rate = -rates[1]
        if self._tele is not None:
            self._shovel_motor.rate = -rates[3]
            # pymunk moves positions by the current velocity before it solves this step's
            # constraints, so the pin length leads by that and by the wanted velocity
            self._drive.distance = (
                DIPPER_LENGTH + q[2] + (self._stroke_rate() + rates[2]) * self._h
            )
        self._space.step(self._h)

    def _positions(self) -> list:
        """True joint positions (cheap: no velocities)."""
        ch, boom, dip = self._chassis, self._boom, self._dipper
        q1 = boom.angle - ch.angle
        q2 = dip.angle - boom.angle + DIPPER_OFFSET
        if self._tele is None:
            return [q1, q2, self.params.telescope_stroke, self.params.shovel_angle]
        d = self._tele.position - dip.position
        return [
            q1,
            q2,
            math.hypot(d[0], d[1]) - DIPPER_LENGTH,
            self._shovel.angle - self._tele.angle,
        ]

    def _joint_state(self):
        """True joint positions and velocities as lists (from the bodies)."""
        ch, boom, dip = self._chassis, self._boom, self._dipper
        q = self._positions()
        w = [
            boom.angular_velocity - ch.angular_velocity,
            dip.angular_velocity - boom.angular_velocity,
        ]
        if self._tele is None:
            return q, w + [0.0, 0.0]
        w4 = self._shovel.angular_velocity - self._tele.angular_velocity
        return q, w + [self._stroke_rate(), w4]

    def _stroke_rate(self) -> float:
        """Telescope velocity along the dipper line relative to the dipper [m/s]."""
        dip, tele = self._dipper, self._tele
        base = tele.position
        vt = tele.velocity_at_world_point(base)
        vd = dip.velocity_at_world_point(base)
        a = dip.angle
        return (vt[0] - vd[0]) * math.cos(a) + (vt[1] - vd[1]) * math.sin(a)

    def _measure(self) -> M545Measurement:
        q, w = self._joint_state()
        q = np.array(q)
        xz = forward_kinematics(q)
        noise = self._rng.standard_normal(6)
        eta = self.params.noise_eta
        p = self.params
        if any(p.encoder_noise) or any(p.encoder_step):
            q_meas = encoder_reading(q, p.encoder_noise, p.encoder_step, noise[:4])
            xz_meas = forward_kinematics(q_meas)
        else:
            q_meas = apply_noise(q, eta, noise[:4]) if eta > 0 else q.copy()
            xz_meas = apply_noise(xz, eta, noise[4:]) if eta > 0 else xz.copy()
        ch = self._chassis
        ang = ch.angle
        c, s = math.cos(ang), math.sin(ang)
        # accelerometer: specific force (a - g) in the cabin frame
        fx, fz = self._acc[0], self._acc[1] + GRAVITY
        return M545Measurement(
            t=self.t,
            joint_positions=q_meas,
            joint_velocities=np.array(w),
            shovel_xz=xz_meas,
            true_joint_positions=q,
            true_shovel_xz=xz,
            chassis_pitch=-ang,
            chassis_pitch_rate=-ch.angular_velocity,
            chassis_linear_acceleration=np.array([c * fx + s * fz, -s * fx + c * fz]),
            chassis_heave=float(ch.position[1]),
            actuator_targets=np.array(self._target),
        )


__all__ = [
    "M545Measurement",
    "M545Params",
    "M545Sim",
    "apply_noise",
    "encoder_reading",
]

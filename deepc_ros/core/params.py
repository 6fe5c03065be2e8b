"""The controller's parameters: names, types, ranges, when a change takes effect, and how a
set of values becomes the solver, loop and reference configuration (no ROS, no defaults).

The values themselves come from a profile (config/*.yaml, read by ROS's own parser); the
recommended 2-DOF profile is the node's built-in defaults. This module is the one place
that says what a parameter means: the node declares its parameters from `PARAMETERS`, and
the node and the ROS-free closed loop both turn a flat ``{name: value}`` dict into
configurations with `ControllerSettings.from_values` and `ControllerSettings.resolve`.

Sentinels (every parameter has a readable value): ``t_ini``/``n`` 0, ``dt`` 0.0 and empty
``joints``/``outputs`` take the artifact's; empty ``y_min``/``y_max``/``hold.*`` arrays mean
none; ``max_tracking_error`` 0.0 is off.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from deepc_ros.core.channels import (
    JOINT_NAMES,
    JOINT_VELOCITY_LIMITS,
    POINT_NAMES,
    joint_indices,
)

#: When a change of a parameter takes effect: 'fixed' (read-only, set at start-up),
#: 'configure' (read at configure; refused while configured), 'runtime' (next tick).
WHEN = ("fixed", "configure", "runtime")
REFERENCE_TYPES = ("circle", "topic")
COMMAND_FORMATS = ("joint_state", "float64_multi_array")
PAIRINGS = ("same", "next")


@dataclass(frozen=True)
class Spec:
    """One parameter: its ROS type, meaning, allowed values and when it takes effect."""

    name: str
    kind: str  #: 'bool' | 'int' | 'double' | 'string' | 'double_array' | 'string_array'
    description: str
    when: str = "configure"
    low: float | None = None  #: inclusive range of a scalar number
    high: float | None = None
    choices: tuple[str, ...] = ()
    advanced: bool = False  #: solver internals: not among the parameters users touch

    def check(self, value) -> str | None:
        """What is wrong with `value` for this parameter (None if nothing)."""
        if self.kind in ("int", "double"):
            if not _is_number(value):
                return f"must be a number, got {value!r}"
            v = float(value)
            if self.kind == "int" and math.isfinite(v) and v != int(v):
                return f"must be an integer, got {value}"
            if math.isnan(v):
                return "is NaN"
            if self.low is not None and v < self.low:
                return f"must be >= {self.low:g}, got {value}"
            if self.high is not None and v > self.high:
                return f"must be <= {self.high:g}, got {value}"
        if self.choices and value not in self.choices:
            return f"must be one of {', '.join(self.choices)}, got '{value}'"
        if self.kind.endswith("_array") and not isinstance(value, (list, tuple, np.ndarray)):
            return f"must be a list, got {value!r}"
        if self.kind == "double_array":
            if not all(_is_number(v) for v in value):
                return f"must be a list of numbers, got {list(value)!r}"
            if any(math.isnan(float(v)) for v in value):
                return "contains NaN"
        return None


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


_S = Spec
#: Every parameter of deepc_controller (ROS names; DeePCConfig fields keep their names).
PARAMETERS: tuple[Spec, ...] = (
    _S("autostart", "bool", "configure and activate at start-up (unattended runs)", "fixed"),
    _S("hankel_file", "string", "Hankel artifact (.npz) written by build_hankel (required)"),
    _S("joints", "string_array", "active joints = DeePC inputs in command order; [] = the "
       "artifact's inputs", "fixed"),
    _S("outputs", "string_array", "DeePC outputs: x, z and optional joint angles; [] = the "
       "artifact's outputs", "fixed"),
    _S("t_ini", "int", "past horizon T_ini [periods]; 0 = the artifact's", "fixed", 0, 200),
    _S("n", "int", "prediction horizon N [periods]; 0 = the artifact's", "fixed", 0, 200),
    _S("dt", "double", "control period [s]; 0.0 = the artifact's", "fixed", 0.0, 1.0),
    _S("pairing", "string", "u/y row convention; '' = the artifact's (build_hankel: same)",
       "configure", choices=("", *PAIRINGS), advanced=True),
    _S("command_format", "string", "joint_state (names + velocities) or float64_multi_array "
       "(joints order, ros2_control forward_command_controller)", "fixed",
       choices=COMMAND_FORMATS),
    _S("problem", "string", "thesis: eq. (6.3), l1 on g and sigma, inf-norm rates; "
       "quadratic: every penalty squared (solved exactly in ~1 ms)", choices=("thesis",
                                                                            "quadratic")),
    _S("solver", "string", "QP back-end; auto = the exact one for the problem", advanced=True,
       choices=("auto", "dense", "osqp", "quadratic")),
    _S("blas_threads", "int", "BLAS threads of the solver (the library sets them itself)",
       low=1, high=64, advanced=True),
    _S("max_iter", "int", "iteration cap per solve (deterministic work budget); 0 = the "
       "back-end's own", low=0, high=10**7, advanced=True),
    _S("eps_abs", "double", "OSQP absolute tolerance", low=0.0, high=1.0, advanced=True),
    _S("eps_rel", "double", "OSQP relative tolerance", low=0.0, high=1.0, advanced=True),
    _S("refine_eps", "double", "OSQP second-stage tolerance in the time left (0 = off)",
       low=0.0, high=1.0, advanced=True),
    _S("Q", "double_array", "output weight: one value (times I) or one per output", "runtime"),
    _S("R", "double_array", "input weight: one value (times I) or one per joint", "runtime"),
    _S("lambda_g", "double", "regularization of g (thesis 5.2.2)", "runtime", 0.0, 1e9),
    _S("lambda_y", "double", "slack penalty on y_ini (.inf = hard constraint)", "runtime",
       0.0, math.inf),
    _S("lambda_u", "double", "input slew-rate penalty (6.1)", "runtime", 0.0, 1e9),
    _S("lambda_a", "double", "output acceleration penalty (6.2)", "runtime", 0.0, 1e9),
    _S("u_min", "double_array", "lower joint velocity limit [rad/s, m/s], one or one per "
       "joint; within the machine's limits", "runtime"),
    _S("u_max", "double_array", "upper joint velocity limit [rad/s, m/s], one or one per "
       "joint; within the machine's limits", "runtime"),
    _S("y_min", "double_array", "lower output bound, one or one per output; [] = none",
       "runtime"),
    _S("y_max", "double_array", "upper output bound, one or one per output; [] = none",
       "runtime"),
    _S("time_limit", "double", "most solver time per tick [s]; the node's budget is also "
       "capped by the period minus the measured per-tick overhead; 0.0 = that cap only",
       "runtime", 0.0, 1.0),
    _S("stale_timeout", "double", "inputs older than this [s] (ROS or wall clock) -> zero "
       "command", "runtime", 0.001, 10.0),
    _S("max_fallback_ticks", "int", "ticks that may reuse the last plan after a solver "
       "failure", "runtime", 0, 100),
    _S("max_tracking_error", "double", "shovel-reference distance [m] that stops the loop "
       "until re-activated; 0.0 = off", "runtime", 0.0, 10.0),
    _S("hold.joints", "string_array", "redundant joints pulled toward a pose through the "
       "input cost (4-DOF: telescope, shovel); [] = none"),
    _S("hold.gain", "double", "hold: velocity reference per unit of pose error [1/s]",
       "configure", 0.0, 100.0),
    _S("hold.max_rate", "double", "hold: largest velocity reference [rad/s, m/s]",
       "configure", 1e-6, 10.0),
    _S("hold.position", "double_array", "hold pose, one value per hold joint; [] = the pose "
       "at activation"),
    _S("online.select", "int", "columns of the artifact the problem uses, the ones nearest to "
       "the current past and reference trajectory, chosen anew at every rebuild (0 = all)",
       low=0, high=100000),
    _S("online.columns", "int", "online data update: Hankel columns of the latest closed loop "
       "that join the artifact's (0 = off)", low=0, high=100000),
    _S("online.every", "int", "online data update: rebuild every this many ticks", low=1,
       high=100000),
    _S("reference.type", "string", "circle (built in) or topic (stamped nav_msgs/Path)",
       "runtime", choices=REFERENCE_TYPES),
    _S("reference.center", "double_array", "circle centre [x, z] in the cabin frame [m]",
       "runtime"),
    _S("reference.radius", "double", "circle radius [m]", "runtime", 0.01, 5.0),
    _S("reference.period", "double", "seconds per lap", "runtime", 1.0, 3600.0),
    _S("reference.phase", "double", "angle [rad] where the lead-in joins the circle; 0 = +x",
       "runtime", -10.0, 10.0),
    _S("reference.direction", "int", "1 = counter-clockwise in x-z, -1 = clockwise",
       "runtime", -1, 1),
    _S("reference.lead_in", "double", "seconds to blend from the shovel onto the circle",
       "runtime", 0.0, 600.0),
    _S("frame_id", "string", "frame of reference_point", "fixed"),
    _S("hardware_id", "string", "hardware_id of the /diagnostics status", "fixed"),
    _S("topics.joint_states", "string", "joint angles in (sensor_msgs/JointState)", "fixed"),
    _S("topics.shovel_position", "string", "shovel point in (geometry_msgs/PointStamped)",
       "fixed"),
    _S("topics.commands", "string", "joint velocity commands out", "fixed"),
    _S("topics.reference", "string", "reference path in (nav_msgs/Path)", "fixed"),
    _S("topics.reference_point", "string", "r_0 of each tick out (PointStamped)", "fixed"),
    _S("topics.diagnostics", "string", "health out (diagnostic_msgs/DiagnosticArray)",
       "fixed"),
)  # fmt: skip
SPECS: dict[str, Spec] = {s.name: s for s in PARAMETERS}
#: Parameters that are DeePCConfig fields of the same name.
DEEPC_FIELDS = (
    "t_ini", "n", "dt", "Q", "R", "lambda_g", "lambda_y", "lambda_u", "lambda_a", "u_min",
    "u_max", "y_min", "y_max", "time_limit", "problem", "solver", "blas_threads", "max_iter",
    "eps_abs", "eps_rel", "refine_eps",
)  # fmt: skip


#: Parameters every ROS node has, which are not the controller's own.
IGNORED = frozenset({"use_sim_time", "start_type_description_service"})


class ParameterError(ValueError):
    """A bad parameter value; the message names the parameter."""


def check_value(name: str, value) -> None:
    """ParameterError naming `name` if `value` is outside its spec."""
    spec = SPECS.get(name)
    if spec is None:
        raise ParameterError(f"unknown parameter '{name}'")
    problem = spec.check(value)
    if problem:
        raise ParameterError(f"parameter '{name}' {problem}")


def _vector(name: str, values, size: int, *, empty_ok: bool = False) -> np.ndarray | None:
    """One value or `size` values as a (size,) array; None for an allowed empty array."""
    a = np.asarray([] if values is None else values, dtype=float).reshape(-1)
    if a.size == 0 and empty_ok:
        return None
    if a.size == 1:
        a = np.full(size, a[0])
    if a.size != size:
        raise ParameterError(f"parameter '{name}' needs 1 or {size} values, got {a.size}")
    if np.any(np.isnan(a)):
        raise ParameterError(f"parameter '{name}' contains NaN")
    return a


@dataclass(frozen=True)
class HoldSettings:
    """The hold of redundant joints (control_loop.JointHold), by joint name."""

    joints: tuple[str, ...]
    gain: float
    max_rate: float
    position: tuple[float, ...] | None


@dataclass(frozen=True)
class ControllerSettings:
    """Checked parameter values; `resolve` completes them from the artifact."""

    values: dict = field(repr=False)

    @classmethod
    def from_values(cls, values: dict) -> ControllerSettings:
        """Check every value against its spec (ParameterError naming the first bad one)."""
        values = dict(values)
        missing = [s.name for s in PARAMETERS if s.name not in values]
        if missing:
            raise ParameterError(f"parameters missing: {', '.join(missing)}")
        unknown = sorted(set(values) - set(SPECS) - IGNORED)
        if unknown:
            raise ParameterError(f"unknown parameter '{unknown[0]}'")
        for spec in PARAMETERS:
            if spec.kind.endswith("_array") and values[spec.name] is None:
                values[spec.name] = []  # an empty array in a params file (rcl: not set)
            check_value(spec.name, values[spec.name])
        return cls(values)

    def __getitem__(self, name):
        return self.values[name]

    def replace(self, **changes) -> ControllerSettings:
        """A copy with some values changed (checked)."""
        values = {**self.values, **{k.replace("__", "."): v for k, v in changes.items()}}
        return ControllerSettings.from_values(values)

    # --- completion from the artifact --------------------------------------------------------
    def resolve(self, meta: dict) -> Resolved:
        """The settings for an artifact with `meta` (input_names, output_names, t_ini, n,
        dt, pairing): unset sizes and channels taken from it, set ones checked against it
        (ParameterError naming the field); vectors sized to the channels."""
        v = self.values
        inputs = list(meta.get("input_names") or [])
        outputs = list(meta.get("output_names") or [])
        joints = list(v["joints"]) or inputs
        outs = list(v["outputs"]) or outputs
        t_ini = int(v["t_ini"]) or int(meta.get("t_ini") or 0)
        n = int(v["n"]) or int(meta.get("n") or 0)
        dt = float(v["dt"]) or float(meta.get("dt") or 0.0)
        for fname, want, have in (
            ("joints", joints, inputs),
            ("outputs", outs, outputs),
            ("t_ini", t_ini, meta.get("t_ini")),
            ("n", n, meta.get("n")),
        ):
            if want != have:
                raise ParameterError(
                    f"parameter '{fname}' is {want} but the artifact has {have} "
                    f"(leave it unset to take the artifact's)"
                )
        have_dt = meta.get("dt")
        if not isinstance(have_dt, (int, float)) or not math.isclose(dt, have_dt, rel_tol=1e-9):
            raise ParameterError(f"parameter 'dt' is {dt} but the artifact has {have_dt}")
        pairing = v["pairing"] or meta.get("pairing") or "same"
        if meta.get("pairing") and pairing != meta["pairing"]:
            raise ParameterError(
                f"parameter 'pairing' is {pairing} but the artifact has {meta['pairing']}"
            )
        return Resolved(self, tuple(joints), tuple(outs), t_ini, n, dt, pairing)


@dataclass(frozen=True)
class Resolved:
    """Settings completed for one artifact: what the controller is built from."""

    settings: ControllerSettings
    joints: tuple[str, ...]
    outputs: tuple[str, ...]
    t_ini: int
    n: int
    dt: float
    pairing: str

    def __post_init__(self):
        try:
            joint_indices(self.joints)
        except ValueError as exc:
            raise ParameterError(f"parameter 'joints': {exc}") from None
        if not self.joints or len(set(self.joints)) != len(self.joints):
            raise ParameterError(f"parameter 'joints' must list distinct joints: {self.joints}")
        for name in self.outputs:
            if name not in POINT_NAMES and name not in JOINT_NAMES:
                known = ", ".join(POINT_NAMES + JOINT_NAMES)
                raise ParameterError(f"parameter 'outputs': unknown channel '{name}' ({known})")
        if len(set(self.outputs)) != len(self.outputs) or not set(POINT_NAMES) <= set(
            self.outputs
        ):
            raise ParameterError(f"parameter 'outputs' must list x and z once: {self.outputs}")
        if self.settings["stale_timeout"] < self.dt:
            raise ParameterError(f"parameter 'stale_timeout' must be >= dt ({self.dt} s)")
        self.velocity_limits()  # checks them

    @property
    def online_window(self) -> int:
        """Samples of the online data update (t_ini + n - 1 + online.columns; 0 = off)."""
        cols = int(self.settings["online.columns"])
        return self.t_ini + self.n - 1 + cols if cols else 0

    @property
    def m(self) -> int:
        return len(self.joints)

    @property
    def p(self) -> int:
        return len(self.outputs)

    def velocity_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(u_min, u_max) per joint, checked against the machine's valve limits."""
        s = self.settings
        lo = _vector("u_min", s["u_min"], self.m)
        hi = _vector("u_max", s["u_max"], self.m)
        machine = np.array([JOINT_VELOCITY_LIMITS[j] for j in self.joints])
        for name, a in (("u_min", -lo), ("u_max", hi)):
            if np.any(~np.isfinite(a)) or np.any(a < 0.0):
                raise ParameterError(f"parameter '{name}' must be finite and contain zero")
            over = a > machine + 1e-12
            if np.any(over):
                j = int(np.argmax(over))
                raise ParameterError(
                    f"parameter '{name}' {a[j]:g} for {self.joints[j]} exceeds the machine's "
                    f"limit {machine[j]:g}"
                )
        return lo, hi

    def deepc_fields(self) -> dict:
        """Keyword arguments of DeePCConfig (the fields it knows; sizes from the artifact)."""
        s = self.settings
        lo, hi = self.velocity_limits()
        time_limit = float(s["time_limit"]) or None
        out = {
            "t_ini": self.t_ini,
            "n": self.n,
            "dt": self.dt,
            "Q": _vector("Q", s["Q"], self.p),
            "R": _vector("R", s["R"], self.m),
            "u_min": lo,
            "u_max": hi,
            "y_min": _vector("y_min", s["y_min"], self.p, empty_ok=True),
            "y_max": _vector("y_max", s["y_max"], self.p, empty_ok=True),
            "time_limit": time_limit,
        }
        for name in DEEPC_FIELDS:
            out.setdefault(name, s[name])
        return out

    def hold(self) -> HoldSettings | None:
        s = self.settings
        held = tuple(s["hold.joints"] or ())
        if not held:
            return None
        bad = [j for j in held if j not in self.joints]
        if bad:
            raise ParameterError(f"parameter 'hold.joints': {bad} not among joints {self.joints}")
        pos = tuple(float(v) for v in (s["hold.position"] or ()))
        if pos and len(pos) != len(held):
            raise ParameterError(
                f"parameter 'hold.position' needs one value per hold joint ({len(held)})"
            )
        return HoldSettings(held, float(s["hold.gain"]), float(s["hold.max_rate"]), pos or None)

    def circle(self) -> dict:
        """Keyword arguments of CircleReference from reference.*."""
        s = self.settings
        c = _vector("reference.center", s["reference.center"], 2)
        return dict(
            center=c,
            radius=float(s["reference.radius"]),
            period=float(s["reference.period"]),
            phase=float(s["reference.phase"]),
            direction=int(s["reference.direction"]),
            lead_in=float(s["reference.lead_in"]),
        )


def runtime_names() -> tuple[str, ...]:
    """Parameters a running controller applies at its next tick."""
    return tuple(s.name for s in PARAMETERS if s.when == "runtime")


def field_names(cls) -> tuple[str, ...]:
    """Field names of a dataclass (for tests that keep this module and DeePCConfig in step)."""
    return tuple(f.name for f in dataclasses.fields(cls))

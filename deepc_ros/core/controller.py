"""The controller's per-tick front end, shared by the deepc_controller node and the ROS-free
closed loop: inputs in as arrays, one command out per tick, and what /diagnostics says.

`Controller` is built from resolved parameters (core.params) and a Hankel artifact. The node
feeds it the messages it receives (`joint_state`, `shovel_point`, `reference_path`) with the
ROS time and the wall (steady) time of their arrival, and calls `tick` every period; the
ROS-free loop (deepc_ros.experiment) does the same with the simulator's measurements. So the
two run the same code: measurement checks, staleness on both clocks, the reference (a circle
anchored at the shovel's position when the loop starts, or a timed path), the horizon, the
ControlLoop decision and the diagnostics values.

Runtime parameter changes go through `Controller.prepare` (checks the new settings and
builds what they need, without touching the running loop) and `Controller.apply` (swaps it
in between two ticks, keeping the measurement history). `TickBudget` turns the period and
the measured per-tick overhead into the deadline of each tick's solve.
"""

from __future__ import annotations

import inspect
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from deepc_ros.core.artifact import coverage_for
from deepc_ros.core.channels import JOINT_NAMES, JOINT_UNITS, POINT_NAMES
from deepc_ros.core.control_loop import WARN, ControlLoop, JointHold, LoopConfig
from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.kinematics import workspace_problem
from deepc_ros.core.online import OnlineDeePC
from deepc_ros.core.params import SPECS, ParameterError, Resolved
from deepc_ros.core.reference import CircleReference, TimedPath, output_horizon

#: A measurement stamp further than this from the controller's clock [s] is taken to be on
#: another clock (e.g. a driver stamping wall time while the controller runs on sim time):
#: no measurement lag is reported then.
CLOCKS_AGREE = 10.0
#: Seconds without a first measurement after activation before the wait becomes a WARN.
FIRST_MEASUREMENT_WARN = 2.0
#: The least solver time a tick is given [s]: below it the solve returns 'time_limit' at
#: once and the loop falls back on its plan.
MIN_BUDGET = 5e-4


@dataclass
class _Input:
    """The latest value of one input topic and when it arrived (ROS and steady clock)."""

    value: np.ndarray
    ros: float | None = None
    steady: float | None = None
    stamp: float = math.nan

    def age(self, now: float, steady: float) -> float | None:
        if self.ros is None:
            return None
        return max(now - self.ros, steady - self.steady)


@dataclass
class Tick:
    """What one tick produced: the command, r_0 for reference_point, health and values."""

    u: np.ndarray
    level: int
    message: str
    mode: str
    r0: np.ndarray | None = None  #: (2,) shovel reference of horizon row 0, or None
    r_now: np.ndarray | None = None  #: (2,) shovel reference at the tick's time, or None
    values: dict = field(default_factory=dict)  #: /diagnostics key-values (strings)
    solution: object = None


def artifact_facts(data: HankelData) -> dict:
    """What `ControllerSettings.resolve` checks the settings against, from the artifact."""
    return {
        "input_names": list(data.input_names),
        "output_names": list(data.output_names),
        "t_ini": data.t_ini,
        "n": data.n,
        "dt": data.dt,
        "pairing": data.meta.get("pairing"),
    }


def build_solver(resolved: Resolved, data: HankelData):
    """The DeePC solver of these settings (OnlineDeePC with an online window)."""
    cfg = DeePCConfig(**resolved.deepc_fields())
    s = resolved.settings
    window, select = resolved.online_window, int(s["online.select"])
    if window or 0 < select < data.columns:
        return OnlineDeePC(data, cfg, window, int(s["online.every"]), select)
    return DeePC(data, cfg)


def check_reference(resolved: Resolved) -> None:
    """ParameterError when the built-in circle leaves the machine's workspace."""
    if resolved.settings["reference.type"] != "circle":
        return
    try:
        circle = CircleReference(**resolved.circle())
    except ValueError as exc:
        raise ParameterError(f"parameters 'reference.*': {exc}") from None
    angles = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    pts = circle.center + circle.radius * np.column_stack((np.cos(angles), np.sin(angles)))
    problem = workspace_problem(pts)
    if problem:
        raise ParameterError(f"parameters 'reference.*': the circle {problem}")


class TickBudget:
    """When a tick's solve must end: the tick's start plus the time to the next tick, minus
    what the tick still has to do after the solve and a margin.

    What comes before the solve (inputs, reference, history) is measured in the tick itself:
    the solver gets the time that is really left (``Controller.tick(deadline=...)``). What
    comes after it (the plan's bookkeeping, the messages) and how far the solver overran its
    deadline are measured every tick over the last `window` ticks: the reserve is a high
    quantile of the first plus the median of the second, at most a quarter period (a solver
    whose overrun does not shrink with its budget would otherwise starve itself: every budget
    smaller, every solve a time-out). `margin` covers the jitter of the timer's wake-up.
    """

    def __init__(self, period: float, *, margin: float | None = None, window: int = 100,
                 quantile: float = 0.95):  # fmt: skip
        self.period = float(period)
        self.margin = max(2e-3, 0.05 * self.period) if margin is None else float(margin)
        self.quantile = float(quantile)
        self._after: deque = deque(maxlen=int(window))
        self._overrun: deque = deque(maxlen=int(window))
        self._reserve = 0.0

    @property
    def reserve(self) -> float:
        """Seconds kept after the solve: the current estimate of post-solve work + overrun."""
        return self._reserve

    def deadline(self, start: float, available: float | None = None) -> float:
        """perf_counter time by which the solve of the tick that started at `start` must end;
        `available`: time until the next tick if known (a late tick has less), else one
        period."""
        avail = self.period if available is None else min(float(available), self.period)
        return start + avail - self._reserve - self.margin

    def record(self, solve_end: float, tick_end: float, deadline: float) -> None:
        """A tick with a solve: when the solve ended, when the tick ended, its deadline."""
        self._after.append(max(tick_end - solve_end, 0.0))
        self._overrun.append(max(solve_end - deadline, 0.0))
        overrun = min(float(np.median(self._overrun)), 0.25 * self.period)
        self._reserve = float(np.quantile(self._after, self.quantile)) + overrun


class _Budgeted:
    """The solver as the loop sees it: each solve gets the time left to the tick's deadline
    (at most time_limit, at least MIN_BUDGET) if the solver takes a time limit (baselines
    without the keyword run as they are); it notes what it gave and when the solve ended."""

    def __init__(self, solver):
        self.solver = solver
        self.time_limit: float | None = None  #: the settings' cap [s]
        self.deadline: float | None = None  #: perf_counter time the solve must end by
        self.given: float | None = None  #: the last solve's time limit [s]
        self.ended: float | None = None  #: perf_counter time the last solve returned
        try:
            params = inspect.signature(solver.solve).parameters
            self._takes_limit = "time_limit" in params
        except (TypeError, ValueError, AttributeError):
            self._takes_limit = False

    def solve(self, u_ini, y_ini, r, **kwargs):
        limit = self.time_limit
        if self.deadline is not None:
            left = max(self.deadline - time.perf_counter(), MIN_BUDGET)
            limit = left if limit is None else min(limit, left)
        self.given = limit
        if self._takes_limit and limit is not None:
            kwargs["time_limit"] = limit
        try:
            return self.solver.solve(u_ini, y_ini, r, **kwargs)
        finally:
            self.ended = time.perf_counter()

    def reset(self):
        reset = getattr(self.solver, "reset", None)
        if callable(reset):
            reset()


@dataclass(frozen=True)
class Change:
    """A checked runtime change, ready to be swapped in (`Controller.prepare`)."""

    resolved: Resolved
    loop_config: LoopConfig
    solver: object = None  #: a new solver, or None to keep the one in use
    reanchor: bool = False  #: the reference changed: lead-in anew from the shovel's point
    changed: tuple[str, ...] = ()  #: names of the parameters that changed


def loop_config_of(resolved: Resolved) -> LoopConfig:
    """The ControlLoop configuration of these settings."""
    s = resolved.settings
    hold = resolved.hold()
    lo, hi = resolved.velocity_limits()
    return LoopConfig(
        m=resolved.m,
        p=resolved.p,
        t_ini=resolved.t_ini,
        n=resolved.n,
        dt=resolved.dt,
        u_min=lo,
        u_max=hi,
        stale_timeout=float(s["stale_timeout"]),
        max_fallback_ticks=int(s["max_fallback_ticks"]),
        pairing=resolved.pairing,
        max_tracking_error=float(s["max_tracking_error"]) or math.inf,
        hold=None
        if hold is None
        else JointHold(
            inputs=tuple(resolved.joints.index(j) for j in hold.joints),
            gain=hold.gain,
            max_rate=hold.max_rate,
            position=hold.position,
        ),
    )


def _solver_fields(resolved: Resolved) -> dict:
    """The DeePCConfig fields that need a new solver when they change (not time_limit,
    which every call gets anew)."""
    fields = resolved.deepc_fields()
    fields.pop("time_limit", None)
    return fields


def _same(a, b) -> bool:
    """Equal values (numbers, strings, and sequences of them of any container type)."""
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


class Controller:
    """One controller instance: solver, loop, reference and input bookkeeping.

    `solver`: use this instead of building DeePC (a baseline with the same ``solve``/``reset``
    interface, or a test double). Raises ParameterError / ValueError naming a bad setting.
    """

    def __init__(self, resolved: Resolved, data: HankelData, solver=None):
        check_reference(resolved)
        self.resolved = resolved
        self.data = data
        self._injected = solver is not None
        self.solver = build_solver(resolved, data) if solver is None else solver
        self._budgeted = _Budgeted(self.solver)
        self.loop_config = loop_config_of(resolved)
        self._joint_index = [JOINT_NAMES.index(j) for j in resolved.joints]
        #: joints whose positions the loop needs: inputs (hold) and joint outputs
        self._needed = sorted(
            set(resolved.joints) | {o for o in resolved.outputs if o in JOINT_NAMES},
            key=JOINT_NAMES.index,
        )
        self.loop = ControlLoop(self._budgeted, self.loop_config)
        self._path: TimedPath | None = None
        #: how much of the built-in circle the artifact's data cover (None: no circle, or an
        #: artifact without recorded positions); the node warns when it is not ok
        self.coverage = None
        if resolved.settings["reference.type"] == "circle":
            self.coverage = coverage_for(data, CircleReference(**resolved.circle()))
        self.start(0.0, 0.0)

    # ------------------------------------------------------------------ lifecycle
    def start(self, now: float, steady: float) -> None:
        """A fresh run: empty history, the reference anchored anew, statistics cleared."""
        self.loop = ControlLoop(self._budgeted, self.loop_config)
        self.loop.reset()  # the solver must not warm-start from a previous run
        self._joints = _Input(np.full(len(JOINT_NAMES), np.nan))
        self._point = _Input(np.full(2, np.nan))
        self._fault = ""
        self._fault_topic = ""
        self._reference = None
        self._started = (now, steady)

    def metrics(self) -> dict:
        """The run's statistics (ControlLoop.metrics)."""
        return self.loop.metrics()

    @property
    def zero(self) -> np.ndarray:
        return self.loop.zero

    # ------------------------------------------------------------- runtime changes
    def prepare(self, resolved: Resolved) -> Change:
        """Check new settings for this running controller and build what they need (a new
        solver when weights, limits or solver settings change), without touching the loop;
        ParameterError naming the problem (a parameter that changes at configure only, a
        reference outside the workspace, a weight the solver refuses)."""
        old = self.resolved.settings
        changed = tuple(
            name for name, spec in SPECS.items()
            if not _same(old[name], resolved.settings[name])
        )  # fmt: skip
        for name in changed:
            if SPECS[name].when != "runtime":
                raise ParameterError(
                    f"parameter '{name}' is read at configure: deactivate and clean up the "
                    "controller to change it"
                )
        for name in ("joints", "outputs", "t_ini", "n", "dt", "pairing"):
            if getattr(resolved, name) != getattr(self.resolved, name):
                raise ParameterError(f"parameter '{name}' is read at configure")
        check_reference(resolved)
        loop_config = loop_config_of(resolved)
        solver = None
        old_fields, new_fields = _solver_fields(self.resolved), _solver_fields(resolved)
        if any(not _same(old_fields[k], new_fields[k]) for k in new_fields):
            if self._injected:
                raise ParameterError(
                    "this controller runs an injected solver: its weights and limits cannot "
                    "change at runtime"
                )
            try:
                solver = build_solver(resolved, self.data)
            except ValueError as exc:
                raise ParameterError(f"new settings refused by the solver: {exc}") from None
        s, t = resolved.settings, old
        reanchor = any(
            not _same(s[k], t[k]) for k in SPECS if k.startswith("reference.")
        )  # fmt: skip
        return Change(resolved, loop_config, solver, reanchor, changed)

    def apply(self, change: Change | Resolved) -> Change:
        """Swap a prepared change in (between two ticks): the measurement history and the
        last plan stay (commands are clipped to the new limits), a reference change starts
        a new lead-in from the shovel's current point. A Resolved is prepared first."""
        if isinstance(change, Resolved):
            change = self.prepare(change)
        if change.solver is not None:
            self.solver = change.solver
            self._budgeted.solver = change.solver
            self._budgeted.reset()
        self.resolved = change.resolved
        self.loop_config = change.loop_config
        self.loop.cfg = change.loop_config
        if change.reanchor:
            self._reference = None
        return change

    # ---------------------------------------------------------------------- inputs
    def joint_state(self, names, positions, *, now, steady, stamp=math.nan,
                    topic: str = "joint_states") -> str:  # fmt: skip
        """Take a joint_states message; returns '' or the problem, naming `topic` and the
        field (also reported at every tick until a good message arrives, as ERROR with a
        zero command): missing joints, lengths, non-finite values of the joints it needs."""
        names, positions = list(names), list(positions)
        problem = ""
        if len(positions) != len(names):
            problem = f"{len(positions)} values in position for {len(names)} names in name"
        else:
            index = {n: i for i, n in enumerate(names)}
            missing = [j for j in self._needed if j not in index]
            if missing:
                problem = f"name lacks {', '.join(missing)} (has: {', '.join(names) or 'none'})"
            else:
                values = np.array([positions[index[j]] for j in self._needed], dtype=float)
                bad = [j for j, v in zip(self._needed, values, strict=True) if not np.isfinite(v)]
                if bad:
                    problem = f"position of {', '.join(bad)} is not finite"
        if problem:
            self._fault = f"{topic}: {problem}"
            self._fault_topic = "joint_states"
            return self._fault
        q = np.full(len(JOINT_NAMES), np.nan)
        for name, value in zip(names, positions, strict=True):
            if name in JOINT_NAMES:
                q[JOINT_NAMES.index(name)] = float(value)
        self._joints = _Input(q, now, steady, stamp)
        self._clear_fault("joint_states")
        return ""

    def shovel_point(self, xz, *, now, steady, stamp=math.nan,
                     topic: str = "shovel_position") -> str:  # fmt: skip
        """Take a shovel_position (x, z); returns '' or the problem (non-finite)."""
        xz = np.asarray(xz, dtype=float).reshape(-1)
        if xz.shape != (2,) or not np.all(np.isfinite(xz)):
            self._fault = f"{topic}: point is not finite ({', '.join(map(str, xz))})"
            self._fault_topic = "shovel_position"
            return self._fault
        self._point = _Input(xz, now, steady, stamp)
        self._clear_fault("shovel_position")
        return ""

    def _clear_fault(self, kind: str) -> None:
        if self._fault_topic == kind:
            self._fault, self._fault_topic = "", ""

    def reference_path(self, times, points) -> str:
        """Take a timed reference path; returns '' or why it is ignored."""
        try:
            times = np.asarray(times, dtype=float)
            if times.size and not np.any(times):
                raise ValueError("poses carry no stamps")
            path = TimedPath(times, np.asarray(points, dtype=float).reshape(-1, 2))
        except ValueError as exc:
            return f"reference path ignored: {exc}"
        problem = workspace_problem(path.pts)
        if problem:
            return f"reference path ignored: it {problem}"
        self._path = path
        return ""

    # ------------------------------------------------------------------------ tick
    def _measurement(self, now, steady) -> tuple[np.ndarray, float | None]:
        y = np.empty(self.resolved.p)
        for j, name in enumerate(self.resolved.outputs):
            if name in POINT_NAMES:
                y[j] = self._point.value[POINT_NAMES.index(name)]
            else:
                y[j] = self._joints.value[JOINT_NAMES.index(name)]
        ages = [self._joints.age(now, steady), self._point.age(now, steady)]
        return y, None if None in ages else max(ages)

    def _current_reference(self, now):
        s = self.resolved.settings
        if s["reference.type"] == "topic":
            return self._path
        if self._reference is not None and now < self._reference.t0:
            self._reference = None  # the clock went back (simulation reset): start again
        if self._reference is None and np.all(np.isfinite(self._point.value)):
            self._reference = CircleReference(
                **self.resolved.circle(), start=self._point.value, t0=now
            )
        return self._reference

    def tick(self, now: float, steady: float, *, deadline: float | None = None,
             fault: str = "") -> Tick:  # fmt: skip
        """One control period at ROS time `now` (steady: wall clock): always a command.

        deadline: perf_counter time by which the solve must end (TickBudget.deadline; None:
        only the settings' time_limit). fault: a reason to command zero now (e.g. ROS time
        stopped) -> ERROR, the history restarts."""
        cfg = self.loop_config
        b = self._budgeted
        b.time_limit = float(self.resolved.settings["time_limit"]) or None
        b.deadline, b.given, b.ended = deadline, None, None
        y, age = self._measurement(now, steady)
        ref = self._current_reference(now)
        r = r_now = None
        if ref is not None and np.all(np.isfinite(y)):
            r = output_horizon(ref, now, cfg.n, cfg.dt, self.resolved.outputs, y,
                               cfg.horizon_offset)  # fmt: skip
            r_now = ref.points([now])[0]
        q = self._joints.value[self._joint_index]
        res = self.loop.tick(
            now, y, age, r, point=self._point.value, point_ref=r_now, joints=q,
            fault=fault or self._fault or None,
        )  # fmt: skip
        level, message = res.level, res.message
        waited = steady - self._started[1]
        if res.mode == "waiting" and age is None and waited > FIRST_MEASUREMENT_WARN:
            level, message = WARN, f"no measurement for {waited:.1f} s after activation"
        r0 = None
        if r is not None:
            outs = self.resolved.outputs
            r0 = np.array([r[0, outs.index("x")], r[0, outs.index("z")]])
        tick = Tick(res.u, level, message, res.mode, r0, r_now, solution=res.solution)
        tick.values = self._values(res, age, now, r_now)
        tick.values["budget_ms"] = "none" if b.given is None else f"{b.given * 1e3:.1f}"
        return tick

    @property
    def solve_ended(self) -> float | None:
        """perf_counter time this tick's solve returned (None: no solve)."""
        return self._budgeted.ended

    def _values(self, res, age, now, r_now) -> dict:
        """The /diagnostics key-values of a tick (strings)."""
        sol = res.solution
        status, cost, sigma_l1, g_l1 = "none", math.nan, math.nan, math.nan
        if sol is not None:
            status = str(sol.status)
            cost = float(getattr(sol, "cost", math.nan))
            sigma_l1 = float(np.sum(np.abs(getattr(sol, "sigma", math.nan))))
            g_l1 = float(np.sum(np.abs(getattr(sol, "g", math.nan))))
        error = math.nan
        if r_now is not None and np.all(np.isfinite(self._point.value)):
            error = float(np.linalg.norm(self._point.value - r_now))
        stamps = [self._joints.stamp, self._point.stamp]
        lag = now - min(stamps) if all(np.isfinite(stamps)) else math.nan
        lag_text = f"{lag:.3f}" if abs(lag) < CLOCKS_AGREE else "n/a (sensor clock differs)"
        values = {
            "mode": res.mode,
            "solver_status": status,
            "solve_time_ms": f"{res.solve_time * 1e3:.3f}",
            "cost": f"{cost:.6g}",
            "sigma_l1": f"{sigma_l1:.6g}",
            "g_l1": f"{g_l1:.6g}",
            "tracking_error_m": f"{error:.4f}",
            "fallback_count": str(res.fallback_count),
            "input_age_s": "none yet" if age is None else f"{age:.3f}",
            "measurement_lag_s": lag_text if np.isfinite(lag) else "none yet",
            "stale_inputs": str(age is not None and age > self.loop_config.stale_timeout).lower(),
            "command": " ".join(f"{v:.4f}" for v in res.u),
            "units": " ".join(f"{JOINT_UNITS[j]}/s" for j in self.resolved.joints),
        }
        info = getattr(sol, "info", None) or {}
        if "online_columns" in info:
            values["online_columns"] = str(info["online_columns"])
        if info.get("online_error"):
            values["online_error"] = str(info["online_error"])
        return values

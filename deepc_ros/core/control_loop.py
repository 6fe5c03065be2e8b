"""The per-tick decision logic of the DeePC controller, without ROS.

`ControlLoop.tick` is called once per control period with the latest measurement and the
reference horizon, and always returns a finite command inside the limits, plus a health
level and message for the diagnostics. It owns

- the T_ini histories: u_ini from the commands actually sent, y_ini from the measurements;
- the safety rules: stale or non-finite measurements -> zero command, ERROR, history
  cleared and refilled (automatic recovery); solver 'time_limit' or failure -> the next
  element of the last good plan for up to `max_fallback_ticks`, then zero and ERROR;
- the run statistics (c_prec, e_max, c_obj, t_solve avg/p99) as running sums, maxima and a
  histogram quantile: memory stays flat over a shift;
- optionally a hold (`JointHold`) of redundant joints: an input reference toward a hold pose
  for the solver's input cost (``DeePC.solve(..., u_ref=...)``).

Pairing of u and y rows: with ``pairing='next'`` row i of (u_ini, y_ini) holds the command
sent at tick i and the measurement taken one period later (the data convention of
``y_k = M545Sim.step(u_k)``); the horizon row 0 then predicts the measurement at the next
tick. With ``pairing='same'`` row i holds the command sent at tick i and the measurement
taken at tick i (before that command acted), as a bag resampled on the control grid gives
it; the newest measurement then cannot enter y_ini and horizon row 0 is the current tick.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from deepc_ros.core.deepc import GOOD_STATUSES
from deepc_ros.core.metrics import StreamingStats

#: Health levels, numerically equal to diagnostic_msgs/DiagnosticStatus OK, WARN, ERROR.
OK, WARN, ERROR = 0, 1, 2
#: Row conventions of (u_ini, y_ini) (module docstring).
PAIRINGS = ("same", "next")
#: Ticks over which solver trouble is counted, and how many troubled ticks (fallbacks, zero
#: commands) in that window raise the level to WARN: a single late solve is normal operation,
#: a run of them is something a person should look at.
TROUBLE_WINDOW = 20
TROUBLE_WARN = 3


@dataclass(frozen=True)
class LoopConfig:
    """Sizes, limits and safety settings of the loop (all in physical units, seconds)."""

    m: int
    p: int
    t_ini: int
    n: int
    dt: float
    u_min: np.ndarray
    u_max: np.ndarray
    stale_timeout: float
    max_fallback_ticks: int
    pairing: str = "next"
    #: shovel-point tracking error [m] that stops the loop for good (zero command, ERROR)
    #: until a new loop is started (the node: deactivate/activate); inf = no guard
    max_tracking_error: float = math.inf
    #: hold of redundant joints (None: the thesis's input cost ||u||_R^2)
    hold: JointHold | None = None

    def __post_init__(self):
        for name in ("m", "p", "t_ini", "n"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if not (math.isfinite(self.stale_timeout) and self.stale_timeout > 0.0):
            raise ValueError(f"stale timeout must be > 0 s, got {self.stale_timeout}")
        if int(self.max_fallback_ticks) < 0:
            raise ValueError(f"max_fallback_ticks must be >= 0, got {self.max_fallback_ticks}")
        if not (self.max_tracking_error > 0.0):
            raise ValueError(
                f"max_tracking_error must be > 0 m (inf: off), got {self.max_tracking_error}"
            )
        if self.pairing not in PAIRINGS:
            raise ValueError(f"pairing must be one of {', '.join(PAIRINGS)}, got {self.pairing}")
        lo = np.broadcast_to(np.asarray(self.u_min, dtype=float), (self.m,)).copy()
        hi = np.broadcast_to(np.asarray(self.u_max, dtype=float), (self.m,)).copy()
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("velocity limits u_min/u_max must be finite")
        if np.any(lo > 0.0) or np.any(hi < 0.0):
            raise ValueError("velocity limits must contain zero (u_min <= 0 <= u_max)")
        object.__setattr__(self, "u_min", lo)
        object.__setattr__(self, "u_max", hi)
        if self.hold is not None and max(self.hold.inputs) >= self.m:
            raise ValueError(f"hold inputs {list(self.hold.inputs)} exceed the {self.m} inputs")

    @property
    def horizon_offset(self) -> int:
        """Periods from the current tick to horizon row 0 (1 for 'next', 0 for 'same')."""
        return 1 if self.pairing == "next" else 0


@dataclass(frozen=True)
class JointHold:
    """Keep redundant joints near a pose: the input reference of their velocity commands.

    With 4 joints and the shovel point as the only outputs, telescope and shovel can move in
    the null space of the tracking cost; in closed loop they drift out of the data's range
    (the telescope to its end stop), where the data's predictor no longer holds. For the
    held inputs the solver's input cost becomes ||u - u_ref||_R^2 with
    u_ref = clip(gain * (position - q), -max_rate, max_rate): a slow pull toward the pose,
    as strong as R on those joints makes it (pipeline 4-DOF: R 100). Other inputs: u_ref 0.
    """

    #: indices of the held joints among the controller's inputs
    inputs: tuple[int, ...]
    gain: float = 0.3  #: 1/s
    max_rate: float = 0.1  #: rad/s or m/s
    #: hold pose of the held joints (same order); None: their position at the first tick
    position: tuple[float, ...] | None = None

    def __post_init__(self):
        idx = tuple(int(i) for i in self.inputs)
        object.__setattr__(self, "inputs", idx)
        if not idx or len(set(idx)) != len(idx) or min(idx) < 0:
            raise ValueError(f"hold inputs must be distinct input indices, got {idx}")
        if not (math.isfinite(self.gain) and self.gain >= 0.0):
            raise ValueError(f"hold gain must be >= 0 (1/s), got {self.gain}")
        if not (math.isfinite(self.max_rate) and self.max_rate > 0.0):
            raise ValueError(f"hold max_rate must be > 0, got {self.max_rate}")
        if self.position is not None:
            pos = tuple(float(v) for v in self.position)
            if len(pos) != len(idx) or not all(math.isfinite(v) for v in pos):
                raise ValueError(
                    f"hold position needs one finite value per hold joint ({len(idx)}), "
                    f"got {list(self.position)}"
                )
            object.__setattr__(self, "position", pos)

    def u_ref(self, q_held, position) -> np.ndarray:
        """Velocity reference (k,) of the held joints at positions q_held toward `position`."""
        e = np.asarray(position, dtype=float) - np.asarray(q_held, dtype=float)
        return np.clip(self.gain * e, -self.max_rate, self.max_rate)


@dataclass
class TickResult:
    """What one tick decided: the command and the health report that goes with it."""

    u: np.ndarray
    mode: str  # 'filling' | 'waiting' | 'deepc' | 'fallback' | 'stopped'
    level: int
    message: str
    solution: object = None  # the DeePCSolution of this tick's solve, if one ran
    solve_time: float = float("nan")
    fallback_count: int = 0


class ControlLoop:
    """History buffers, staleness checks and the fallback state machine of the controller.

    `solver.solve(u_ini, y_ini, r)` is the DeePC solve (``DeePC``; with a hold it gets the
    keyword ``u_ref``, the (m,) input reference of this tick); anything it raises or
    returns that is not a finite 'solved'/'solved_inaccurate' plan counts as a failure.
    ``solver.reset()``, when it exists, is called whenever the history restarts, so the
    next solve does not warm-start from a plan that no longer fits.
    """

    def __init__(self, solver, config: LoopConfig):
        self.solver = solver
        self.cfg = config
        self._y = deque(maxlen=config.t_ini + 1)
        self._u = deque(maxlen=config.t_ini)
        self._plan = None
        self._fallbacks = 0
        self._last_t = None
        self._faulted = False
        self._tracking = False
        self._tripped = ""  # message of the tracking-error guard once it has tripped
        hold = config.hold
        self._hold_position = None if hold is None or hold.position is None else hold.position
        self._u_ref = None  # the input reference of this tick's solve (hold)
        self.counts = {
            "ticks": 0,
            "solves": 0,
            "fallbacks": 0,
            "zero_after_fallback": 0,
            "stale": 0,
            "non_finite": 0,
            "tracking_error_stops": 0,
        }
        self.status_counts: dict[str, int] = {}
        self._errors = StreamingStats(low=1e-6, high=100.0)
        self._solve_times = StreamingStats(low=1e-6, high=100.0)
        self._cost_sum = 0.0
        self._trouble: deque = deque(maxlen=TROUBLE_WINDOW)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget history and plan (the next T_ini ticks refill with zero commands)."""
        self._y.clear()
        self._u.clear()
        self._plan = None
        self._fallbacks = 0
        reset = getattr(self.solver, "reset", None)
        if callable(reset):
            reset()

    @property
    def history_ready(self) -> bool:
        """True when u_ini and y_ini can be formed."""
        need_y = self.cfg.t_ini if self.cfg.pairing == "next" else self.cfg.t_ini + 1
        return len(self._u) >= self.cfg.t_ini and len(self._y) >= need_y

    @property
    def zero(self) -> np.ndarray:
        """The zero command (m,)."""
        return np.zeros(self.cfg.m)

    def initial_conditions(self) -> tuple[np.ndarray, np.ndarray]:
        """(u_ini, y_ini), oldest row first, from the buffers (history must be ready)."""
        t_ini = self.cfg.t_ini
        u = np.array(self._u)[-t_ini:]
        y = np.array(self._y)
        y = y[-t_ini:] if self.cfg.pairing == "next" else y[-t_ini - 1 : -1]
        return u, y

    # ------------------------------------------------------------------- tick
    def tick(
        self, t: float, y, age, r, *, point=None, point_ref=None, joints=None, fault=None
    ) -> TickResult:
        """Decide the command for the tick at time `t` (s).

        `y` (p,) is the latest measurement of the outputs, `age` how old it is in seconds
        (the oldest topic it is built from, on the worse of the ROS and the wall clock; None
        if one never arrived), `r` (n, p) the reference horizon or None if there is none yet.
        `point` and `point_ref` (shovel x, z and the reference for it now) go into the run
        statistics only. `joints` (m,): positions of the input joints, needed with a hold.
        `fault`: a message naming a bad input (e.g. a malformed joint_states) -> zero, ERROR.
        """
        self.counts["ticks"] += 1
        if self._last_t is not None and t < self._last_t:
            self.reset()  # the clock jumped back (simulation reset): old history is void
        self._last_t = t
        res = self._guard(point, point_ref)
        if res is None and fault:
            self.counts["non_finite"] += 1
            res = self._fault(fault)
        if res is None:
            res = self._decide(y, age, r, joints)
        u = np.clip(np.asarray(res.u, dtype=float), self.cfg.u_min, self.cfg.u_max)
        if not np.all(np.isfinite(u)):  # unreachable by construction; a last guard
            u = self.zero
            res.level, res.message = ERROR, "non-finite command replaced by zero"
        res.u = u
        if self._y:  # after a fault the history restarts with the next fresh measurement
            self._u.append(u.copy())
        self._log(res, point, point_ref)
        return res

    def _guard(self, point, point_ref) -> TickResult | None:
        """Zero command and ERROR, latched, once the shovel is too far from its reference.

        A plan that drives the arm away from the data's region (the prediction no longer
        holds) would otherwise keep commanding it; only a new loop clears the trip.
        """
        if not self._tripped and self._tracking and point is not None and point_ref is not None:
            e = float(np.linalg.norm(np.asarray(point, float) - np.asarray(point_ref, float)))
            if math.isfinite(e) and e > self.cfg.max_tracking_error:
                self._tripped = (
                    f"tracking error {e:.3f} m > max_tracking_error "
                    f"{self.cfg.max_tracking_error:g} m: stopped until re-activated"
                )
                self.counts["tracking_error_stops"] = 1
                self.reset()  # once: the history is void, nothing refills it while tripped
        if not self._tripped:
            return None
        return TickResult(self.zero, "stopped", ERROR, self._tripped + " -> zero command")

    def _decide(self, y, age, r, joints=None) -> TickResult:
        cfg = self.cfg
        if age is None and not self._tracking:  # the normal start: nothing arrived yet
            return TickResult(self.zero, "waiting", OK, "waiting for the first measurement")
        if age is None or age > cfg.stale_timeout + 1e-6 * cfg.dt:
            self.counts["stale"] += 1
            return self._fault(
                "measurements stopped" if age is None else f"stale inputs: {age:.3f} s old"
            )
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.shape != (cfg.p,) or not np.all(np.isfinite(y)):
            self.counts["non_finite"] += 1
            return self._fault("non-finite or incomplete measurement")
        hold = cfg.hold
        if hold is not None:
            idx = list(hold.inputs)
            q = None if joints is None else np.asarray(joints, dtype=float).reshape(-1)
            q_held = None if q is None or q.shape != (cfg.m,) else q[idx]
            if q_held is None or not np.all(np.isfinite(q_held)):
                self.counts["non_finite"] += 1
                return self._fault("joint positions of the held joints missing or non-finite")
            if self._hold_position is None:
                self._hold_position = tuple(float(v) for v in q_held)  # latched: first tick
            self._u_ref = np.zeros(cfg.m)
            self._u_ref[idx] = hold.u_ref(q_held, self._hold_position)
        self._y.append(y.copy())
        recovering = self._faulted
        if not self.history_ready:
            need = cfg.t_ini
            level = WARN if recovering else OK
            what = "recovering, filling" if recovering else "filling"
            msg = f"{what} history {min(len(self._u), need)}/{need}"
            return TickResult(self.zero, "filling", level, msg)
        if r is None:
            return TickResult(self.zero, "waiting", WARN, "no reference yet")
        self._faulted = False
        self._tracking = True
        return self._solve(r)

    def _fault(self, message: str) -> TickResult:
        """Zero command and ERROR; the history restarts from the next fresh measurement."""
        self.reset()
        self._faulted = True
        return TickResult(self.zero, "stopped", ERROR, message + " -> zero command")

    def _solve(self, r) -> TickResult:
        cfg = self.cfg
        u_ini, y_ini = self.initial_conditions()
        start = time.perf_counter()
        sol, status, error = None, "failed", ""
        try:
            r = np.asarray(r, dtype=float)
            if self._u_ref is None:
                sol = self.solver.solve(u_ini, y_ini, r)
            else:
                sol = self.solver.solve(u_ini, y_ini, r, u_ref=self._u_ref)
            status = str(sol.status)
        except Exception as exc:  # a solver crash must not stop the commands
            error = f": {type(exc).__name__}: {exc}"
        wall = time.perf_counter() - start
        solve_time = float(getattr(sol, "solve_time", wall))
        if not math.isfinite(solve_time):
            solve_time = wall
        self.counts["solves"] += 1
        self.status_counts[status] = self.status_counts.get(status, 0) + 1
        self._solve_times.add(solve_time)

        plan = None
        if sol is not None and status in GOOD_STATUSES:
            plan = np.asarray(sol.u, dtype=float)
            if plan.shape != (cfg.n, cfg.m) or not np.all(np.isfinite(plan)):
                plan, status = None, "non-finite plan"
        if plan is not None:
            self._plan = np.clip(plan, cfg.u_min, cfg.u_max)
            self._fallbacks = 0
            cost = float(getattr(sol, "cost", float("nan")))
            if math.isfinite(cost):
                self._cost_sum += cost
            # an inaccurate plan is still within the solver's certified bound: not trouble
            level = self._trouble_level(False)
            return TickResult(self._plan[0].copy(), "deepc", level, status, sol, solve_time)

        self._fallbacks += 1
        can_fall_back = (
            self._plan is not None
            and self._fallbacks <= cfg.max_fallback_ticks
            and self._fallbacks < cfg.n
        )
        if can_fall_back:
            self.counts["fallbacks"] += 1
            msg = f"solver {status}{error}: fallback to plan step {self._fallbacks}"
            u = self._plan[self._fallbacks].copy()
            level = self._trouble_level(True)
            return TickResult(u, "fallback", level, msg, sol, solve_time, self._fallbacks)
        self._plan = None
        self._trouble.append(True)
        self.counts["zero_after_fallback"] += 1
        msg = f"solver {status}{error}: no usable plan -> zero command"
        return TickResult(self.zero, "stopped", ERROR, msg, sol, solve_time, self._fallbacks)

    def _trouble_level(self, troubled: bool) -> int:
        """OK, or WARN when solver trouble has become frequent (TROUBLE_WARN in the window)."""
        self._trouble.append(troubled)
        return WARN if sum(self._trouble) >= TROUBLE_WARN else OK

    # ---------------------------------------------------------------- statistics
    def _log(self, res: TickResult, point, point_ref) -> None:
        if not self._tracking or point is None or point_ref is None:
            return
        p = np.asarray(point, dtype=float).reshape(-1)
        q = np.asarray(point_ref, dtype=float).reshape(-1)
        if p.shape == q.shape and np.all(np.isfinite(p)) and np.all(np.isfinite(q)):
            self._errors.add(float(np.linalg.norm(p - q)))

    @property
    def hold_position(self) -> tuple[float, ...] | None:
        """The pose the held joints are pulled to (None before it is latched or no hold)."""
        return self._hold_position

    def metrics(self) -> dict:
        """Run metrics: c_prec, e_max (on the points the loop was given), c_obj, t_solve_avg,
        t_solve_p99 and the counters; computed from running statistics."""
        return {
            "c_prec": self._errors.mean,
            "e_max": self._errors.max,
            "c_obj": self._cost_sum,
            "t_solve_avg": self._solve_times.mean,
            "t_solve_p99": self._solve_times.quantile(0.99),
            "t_solve_max": self._solve_times.max,
            "tracked_ticks": self._errors.count,
            "statuses": dict(self.status_counts),
            **self.counts,
        }

"""Online data update: DeePC on the artifact's columns plus those of the latest closed loop.

The thesis could not update its Hankel matrix online in real time. With the all-quadratic
problem (``DeePCConfig.problem = 'quadratic'``, ``qp_quadratic``) a new controller is built
in a few milliseconds, so ``OnlineDeePC`` appends the Hankel columns of the last `window`
samples of the loop itself (the rows the loop passes as u_ini, y_ini, strung together) to
the artifact's columns and rebuilds the problem every `every` solves. The recorded data stay
in the problem (they carry the excitation); the recent window adds the current operating
region, which the linear predictor of the nonlinear arm fits best near where it is. Measured
(README): 4-DOF c_prec 0.029 -> 0.011 m on the default circle, 0.26 -> 0.075-0.12 m on the
fast large circle (whose loop is sensitive to tiny changes); a longer window (80-100 samples)
destabilized the fast circles, so the window is short.

The rows are collected from the calls themselves: consecutive calls overlap by t_ini - 1
rows; when they do not (a history restart, ticks without a solve), collection starts again
from the new call's rows, so a window never joins two separate stretches of the loop.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from deepc_ros.core.deepc import DeePC, DeePCConfig, DeePCSolution
from deepc_ros.core.hankel import HankelData

#: Default of the controller parameter online.every (the pipeline's ONLINE_EVERY).
DEFAULT_EVERY = 5
#: The least time a solve is given when a rebuild used up a call's time limit [s].
MIN_TIME_LIMIT = 1e-4


def window_problem(window: int, t_ini: int, n: int) -> str | None:
    """What is wrong with an online window setting (0 = off), for the caller to prefix with
    its parameter's name; None when it is fine."""
    if window and window < t_ini + n:
        return f"must be 0 (off) or >= t_ini + n = {t_ini + n}, got {window}"
    return None


class OnlineDeePC:
    """`DeePC` (same solve/reset API) whose data grow by the loop's latest `window` samples.

    When `window` contiguous rows have been seen, and then every `every` solves, the
    controller is rebuilt on ``data.with_window(u, y)`` (the last window's columns stay in
    use across a history break until the next rebuild); the rebuild time is added to that call's
    ``solve_time`` and reported in ``info["rebuild_time"]`` (0 otherwise).
    ``info["online_columns"]`` is the number of appended columns in use. A rebuild that fails
    (bad data) keeps the controller in use and says why in ``info["online_error"]``.
    """

    def __init__(self, data: HankelData, config: DeePCConfig, window: int, every: int):
        L = data.t_ini + data.n
        if int(window) != window or window < L:
            raise ValueError(f"online window must be an integer >= t_ini + n = {L}, got {window}")
        if int(every) != every or every < 1:
            raise ValueError(f"online every must be an integer >= 1, got {every}")
        self.data, self.config = data, config
        self.window, self.every = int(window), int(every)
        self._base = DeePC(data, config)
        self._ctrl = self._base
        self._u: deque = deque(maxlen=self.window)
        self._y: deque = deque(maxlen=self.window)
        self._since = None  # calls since the last rebuild of this stretch (None: none yet)
        self.rebuilds = 0

    def __getattr__(self, name):  # Q, R, u_min, cost_of, ... of the controller in use
        return getattr(self._ctrl, name)

    @property
    def columns(self) -> int:
        """Columns of the controller in use (artifact + appended)."""
        return self._ctrl.data.columns

    def reset(self):
        """Forget the loop's rows and go back to the artifact's data (history restart)."""
        self._u.clear()
        self._y.clear()
        self._since = None
        self._ctrl = self._base
        self._base.reset()

    def _record(self, u_ini: np.ndarray, y_ini: np.ndarray) -> None:
        t, tail = u_ini.shape[0], len(self._u) - (u_ini.shape[0] - 1)
        if tail >= 1:  # the last t - 1 rows seen must be this call's first t - 1
            prev_u = np.array(list(self._u)[tail:]).reshape(t - 1, u_ini.shape[1])
            prev_y = np.array(list(self._y)[tail:]).reshape(t - 1, y_ini.shape[1])
            if np.array_equal(prev_u, u_ini[:-1]) and np.array_equal(prev_y, y_ini[:-1]):
                self._u.append(u_ini[-1].copy())
                self._y.append(y_ini[-1].copy())
                return
        self._u.clear()
        self._y.clear()
        self._since = None
        self._u.extend(np.array(u_ini, dtype=float))
        self._y.extend(np.array(y_ini, dtype=float))

    def solve(self, u_ini, y_ini, r, u_ref=None, *, time_limit=None) -> DeePCSolution:
        """Record this call's rows, rebuild when due, then solve (DeePC.solve).

        time_limit: seconds for the whole call (None: the config's per solve); a rebuild's
        time is taken from it, so the call stays within it."""
        u_ini = np.asarray(u_ini, dtype=float)
        y_ini = np.asarray(y_ini, dtype=float)
        rebuild, error = 0.0, ""
        finite = np.all(np.isfinite(u_ini)) and np.all(np.isfinite(y_ini))
        if u_ini.ndim == 2 and y_ini.ndim == 2 and finite:
            self._record(u_ini, y_ini)
            full = len(self._u) == self.window
            if full and (self._since is None or self._since >= self.every):
                t0 = time.perf_counter()
                try:
                    data = self.data.with_window(np.array(self._u), np.array(self._y))
                    self._ctrl = DeePC(data, self.config)
                    self.rebuilds += 1
                except (ValueError, np.linalg.LinAlgError) as exc:
                    error = f"online update failed, previous data kept: {exc}"
                self._since = 0
                rebuild = time.perf_counter() - t0
            if self._since is not None:
                self._since += 1
        if time_limit is not None:
            time_limit = max(float(time_limit) - rebuild, MIN_TIME_LIMIT)
        sol = self._ctrl.solve(u_ini, y_ini, r, u_ref=u_ref, time_limit=time_limit)
        sol.solve_time += rebuild
        sol.info["rebuild_time"] = rebuild
        sol.info["online_columns"] = self._ctrl.data.columns - self.data.columns
        if error:
            sol.info["online_error"] = error
        return sol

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

import copy
import time
from collections import deque
from dataclasses import replace

import numpy as np

from deepc_ros.core.deepc import DeePC, DeePCConfig, DeePCSolution, blas_limit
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


def nearest_columns(data: HankelData, y_ini, r, count: int) -> HankelData:
    """The `count` columns of `data` whose output trajectory [Yp; Yf] is nearest (Euclidean)
    to [y_ini; r], the past and the reference of this call, in their recorded order.

    The thesis's trajectory recognition (§5.2.1) used online: a linear predictor built from
    the recorded stretches near where the arm is and is going fits the nonlinear arm there far
    better than one built from the whole recording or from one fixed window.
    """
    if count >= data.columns:
        return data
    d = ((data.Yp - np.reshape(y_ini, (-1, 1))) ** 2).sum(axis=0)
    d += ((data.Yf - np.reshape(r, (-1, 1))) ** 2).sum(axis=0)
    keep = np.sort(np.argpartition(d, count - 1)[:count])
    return replace(
        data,
        Up=data.Up[:, keep], Yp=data.Yp[:, keep], Uf=data.Uf[:, keep], Yf=data.Yf[:, keep],
        window_lengths=(), meta=dict(data.meta), recorded=dict(data.recorded),
    )  # fmt: skip


class OnlineDeePC:
    """`DeePC` (same solve/reset API) on data that follow the loop: the artifact's columns
    nearest to the current trajectory (`select`) plus the loop's latest `window` samples.

    With `select` (0: all of the artifact) the controller is rebuilt at the first call and
    every `every` calls on the `select` columns nearest to [y_ini; r] (`nearest_columns`).
    When `window` contiguous rows have been seen (0: never), the rebuilds append their Hankel
    columns too (``with_window``; the last window's columns stay in use across a history break
    until the next rebuild). The rebuild time is added to that call's ``solve_time`` and
    reported in ``info["rebuild_time"]`` (0 otherwise); ``info["online_columns"]`` is the
    number of appended columns in use. A rebuild that fails (bad data) keeps the controller
    in use and says why in ``info["online_error"]``.
    """

    def __init__(
        self, data: HankelData, config: DeePCConfig, window: int, every: int, select: int = 0
    ):
        L = data.t_ini + data.n
        if int(window) != window or (window and window < L):
            raise ValueError(
                f"online window must be 0 or an integer >= t_ini + n = {L}, got {window}"
            )
        if int(every) != every or every < 1:
            raise ValueError(f"online every must be an integer >= 1, got {every}")
        if int(select) != select or select < 0 or (0 < select < 2):
            raise ValueError(f"online select must be 0 (all) or >= 2 columns, got {select}")
        self.data, self.config = data, config
        self.window, self.every, self.select = int(window), int(every), int(select)
        self._selecting = 0 < self.select < data.columns
        # selecting: a controller on the first `select` columns checks the settings now (the
        # whole artifact may be large); the first call rebuilds on the nearest ones
        first = replace(data, Up=data.Up[:, : self.select], Yp=data.Yp[:, : self.select],
                        Uf=data.Uf[:, : self.select], Yf=data.Yf[:, : self.select],
                        window_lengths=())  # fmt: skip
        self._base = DeePC(first if self._selecting else data, config)
        self._ctrl = self._base
        self._fresh = self._selecting  # no selection made yet
        self._appended = 0
        self._u: deque = deque(maxlen=self.window)
        self._y: deque = deque(maxlen=self.window)
        self._since = None  # calls since the last rebuild of this stretch (None: none yet)
        self._last = None  # the last recorded call's (u_ini, y_ini)
        self.rebuilds = 0

    def __getattr__(self, name):  # Q, R, u_min, cost_of, ... of the controller in use
        return getattr(self._ctrl, name)

    @property
    def columns(self) -> int:
        """Columns of the controller in use (selected or artifact, + appended)."""
        return self._ctrl.data.columns

    def reset(self):
        """Forget the loop's rows and go back to the artifact's data (history restart)."""
        self._u.clear()
        self._y.clear()
        self._since = None
        self._last = None
        self._ctrl = self._base
        self._fresh = self._selecting
        self._appended = 0
        self._base.reset()

    def _record(self, u_ini: np.ndarray, y_ini: np.ndarray) -> None:
        last = self._last  # the previous call's rows: the collection's last t rows
        if last is not None and u_ini.shape == last[0].shape and y_ini.shape == last[1].shape:
            # this call continues the stretch when its first t - 1 rows are the last t - 1
            if np.array_equal(last[0][1:], u_ini[:-1]) and np.array_equal(last[1][1:], y_ini[:-1]):
                self._u.append(u_ini[-1].copy())
                self._y.append(y_ini[-1].copy())
                self._last = (u_ini.copy(), y_ini.copy())
                return
        self._u.clear()
        self._y.clear()
        self._since = None
        self._u.extend(np.array(u_ini, dtype=float))
        self._y.extend(np.array(y_ini, dtype=float))
        self._last = (u_ini.copy(), y_ini.copy())

    def solve(self, u_ini, y_ini, r, u_ref=None, *, time_limit=None) -> DeePCSolution:
        """Record this call's rows, rebuild when due, then solve (DeePC.solve).

        time_limit: seconds for the whole call (None: the config's per solve); a rebuild's
        time is taken from it, so the call stays within it."""
        u_ini = np.asarray(u_ini, dtype=float)
        y_ini = np.asarray(y_ini, dtype=float)
        rebuild, error = 0.0, ""
        finite = np.isfinite(u_ini).all() and np.isfinite(y_ini).all()
        if u_ini.ndim == 2 and y_ini.ndim == 2 and finite:
            if self.window:
                self._record(u_ini, y_ini)
            full = self.window and len(self._u) == self.window
            due = self._since is None or self._since >= self.every
            if (full or self._selecting) and due or self._fresh:
                t0 = time.perf_counter()
                try:
                    self._ctrl, self._appended = self._rebuild(y_ini, r, full), 0
                    self._fresh = False
                    if full:
                        self._appended = self.window - self.data.t_ini - self.data.n + 1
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
        sol.info["online_columns"] = self._appended
        if error:
            sol.info["online_error"] = error
        return sol

    def _rebuild(self, y_ini, r, full: bool) -> DeePC:
        """The controller on this call's data (the artifact's columns, or the `select` nearest
        ones, plus the window's when `full`), continuing the active set of the one in use.

        The quadratic back-end does not start from scratch: on the artifact's columns plus the
        window's it extends the artifact controller's factorizations (``extended``), on a new
        selection it builds only what depends on the columns (``rebuilt``); other back-ends,
        or where those do not apply, a new DeePC.
        """
        data = self.data
        if self._selecting:
            data = nearest_columns(data, y_ini, r, self.select)
        if full:
            data = data.with_window(np.array(self._u), np.array(self._y))
        base, prev = self._base, self._ctrl
        be, backend = base.backend, None
        how = "rebuilt" if self._selecting else "extended" if full else None
        if how is not None and hasattr(be, how):
            with blas_limit(self.config.blas_threads):
                backend = getattr(be, how)(replace(be.prob, data=data), prev.backend)
        if backend is None:
            ctrl = DeePC(data, self.config)
            warm = getattr(ctrl.backend, "take_warm_start", None)
            if warm is not None:
                warm(prev.backend)
            return ctrl
        ctrl = copy.copy(base)  # the same configuration and weights, on the new data
        ctrl.data, ctrl.backend = data, backend
        return ctrl

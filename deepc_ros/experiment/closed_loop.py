"""The ROS-free closed loop: the controller's per-tick code (core.controller) on sim.m545.

Each period the simulator's measurement goes into `Controller` the way the node hands it the
joint_states and shovel_position messages, the tick's command goes back into the simulator
(the simulator in lockstep, as the node chain runs it in tests). The solver runs without a
wall-clock deadline (its iteration caps bound it), so a result depends on the inputs only,
never on how busy the machine is; the solve times are still measured and reported, with how
many would have overrun the real-time budget.

c_prec and e_max are computed against the simulator's noise-free shovel point: with the noise
model (5.9) the *measured* point jumps by +-0.11 m at x = 5.5 m (eta 0.02), which would swamp
any tracking error; the controller's own figures on the measured point are kept as
``c_prec_measured`` and ``e_max_measured``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepc_ros.core import metrics
from deepc_ros.core.channels import JOINT_NAMES
from deepc_ros.core.controller import Controller, artifact_facts
from deepc_ros.core.deepc import GOOD_STATUSES
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.params import ControllerSettings, ParameterError
from deepc_ros.experiment.record import SimRecording
from deepc_ros.experiment.scenario import Scenario, ScenarioError
from deepc_ros.sim.m545 import M545Sim

#: The real-time budget a solve is compared with for `budget_overruns` [s] (one period).
PERIOD_BUDGET = 0.05


@dataclass
class RunResult:
    """What a closed-loop run leaves behind (arrays on the tick grid)."""

    name: str
    metrics: dict
    t: np.ndarray  #: (k,) tick times [s]
    xz: np.ndarray  #: (k, 2) true shovel point at the tick
    ref: np.ndarray  #: (k, 2) reference point in use at the tick (NaN before it exists)
    u: np.ndarray  #: (k, m) joint velocity command sent at the tick
    acc: np.ndarray  #: (k, 2) chassis accelerometer x, z [m/s^2]
    solve_times: np.ndarray  #: (s,) solver seconds per solve
    joints: tuple = ()
    bag: Path | None = None
    wall_time: float = 0.0


def controller_for(values: dict, data: HankelData, solver_factory=None) -> Controller:
    """The Controller of parameter `values` on `data` (ScenarioError naming a bad value).

    `solver_factory(data, fields)` returns a solver to use instead of DeePC (a baseline);
    `fields` are the DeePCConfig keyword arguments plus ``joints`` and ``pairing``.
    """
    try:
        resolved = ControllerSettings.from_values(values).resolve(artifact_facts(data))
        solver = None
        if solver_factory is not None:
            fields = {**resolved.deepc_fields(), "joints": list(resolved.joints),
                      "pairing": resolved.pairing}  # fmt: skip
            solver = solver_factory(data, fields)
        return Controller(resolved, data, solver)
    except (ParameterError, ValueError) as exc:
        raise ScenarioError(f"controller: {exc}") from None


def run(
    sc: Scenario,
    data: HankelData,
    values: dict,
    *,
    name: str = "DeePC",
    solver_factory=None,
    bag_dir: str | Path | None = None,
    progress=None,
) -> RunResult:
    """Track the scenario's reference with the controller of parameter `values` on `data`.

    `values`: every controller parameter (deepc_ros.profiles.controller_values); time_limit
    is replaced by no deadline. `bag_dir`: record the run as the nodes would (None: no bag).
    `progress(t)` is called with the simulated time every simulated second.
    """
    values = {**values, "time_limit": 0.0}
    ctrl = controller_for(values, data, solver_factory)
    t_wall = time.perf_counter()
    sim = M545Sim(sc.sim_params(tracking=True), seed=sc.seed)
    dt = sim.dt
    idx = [JOINT_NAMES.index(j) for j in ctrl.resolved.joints]
    meas = sim.reset()
    if sc.path is not None:
        ref = sc.reference(t0=meas.t)
        problem = ctrl.reference_path(ref.times, ref.pts)
        if problem:
            raise ScenarioError(problem)
    ctrl.start(meas.t, meas.t)
    rec = SimRecording(ctrl.resolved.joints, bag_dir) if bag_dir is not None else None
    steps = int(round(sc.duration / dt))
    t, xz, refs, us, acc, solve_times = [], [], [], [], [], []
    sigma, g = [], []
    u4 = np.zeros(len(JOINT_NAMES))
    try:
        # as the node runs it: activated at t = 0, the first tick one period later
        for k in range(steps):
            meas = sim.step(u4)
            now = meas.t
            ctrl.joint_state(JOINT_NAMES, meas.joint_positions, now=now, steady=now, stamp=now)
            ctrl.shovel_point(meas.shovel_xz, now=now, steady=now, stamp=now)
            tick = ctrl.tick(now, now)
            t.append(now)
            xz.append(meas.true_shovel_xz.copy())
            acc.append(meas.chassis_linear_acceleration.copy())
            refs.append(tick.r_now if tick.r_now is not None else np.full(2, np.nan))
            us.append(tick.u.copy())
            sol = tick.solution
            if sol is not None:
                solve_times.append(float(sol.solve_time))
                if sol.status in GOOD_STATUSES:
                    sigma.append(float(np.sum(np.abs(sol.sigma))))
                    g.append(float(np.sum(np.abs(sol.g))))
            if rec is not None:
                rec.add(meas, tick.u, tick.r0)
            if progress is not None and (k + 1) % int(round(1.0 / dt)) == 0:
                progress(now)
            u4[idx] = tick.u
    finally:
        if rec is not None:
            rec.close()
    res = RunResult(
        name=name,
        metrics={},
        t=np.array(t),
        xz=np.array(xz).reshape(-1, 2),
        ref=np.array(refs).reshape(-1, 2),
        u=np.array(us).reshape(-1, len(idx)),
        acc=np.array(acc).reshape(-1, 2),
        solve_times=np.array(solve_times),
        joints=ctrl.resolved.joints,
        bag=None if rec is None else rec.path,
        wall_time=time.perf_counter() - t_wall,
    )
    own = ctrl.metrics()
    own["sigma_l1_avg"] = float(np.mean(sigma)) if sigma else math.nan
    own["g_l1_avg"] = float(np.mean(g)) if g else math.nan
    res.metrics = run_metrics(res, own, ctrl.resolved.t_ini)
    return res


def run_metrics(res: RunResult, own: dict, t_ini: int) -> dict:
    """metrics.json content: c_prec/e_max on the true point, solver and safety figures."""
    ok = np.all(np.isfinite(res.ref), axis=1)
    ok[:t_ini] = False  # the first T_ini ticks fill the history with zero commands by design
    y, r = res.xz[ok], res.ref[ok]
    out = metrics.summarize(y, r, [], res.solve_times)
    out["c_obj"] = float(own.get("c_obj", math.nan))
    out["c_prec_measured"] = float(own.get("c_prec", math.nan))
    out["e_max_measured"] = float(own.get("e_max", math.nan))
    for k in ("sigma_l1_avg", "g_l1_avg"):
        out[k] = float(own.get(k, math.nan))
    for k in ("ticks", "solves", "fallbacks", "zero_after_fallback", "stale", "statuses",
              "tracking_error_stops"):  # fmt: skip
        if k in own:
            out[k] = own[k]
    dt = float(np.median(np.diff(res.t))) if res.t.size > 1 else 0.05
    out["band_energy_1_2hz"] = metrics.band_energy(res.acc, dt) if res.acc.size else 0.0
    out["tracked_ticks"] = int(y.shape[0])
    out["wall_time_s"] = float(res.wall_time)
    out["budget_overruns"] = int(np.sum(res.solve_times > PERIOD_BUDGET))
    return out

"""The thesis's simulation figures rerun on our simulators: Figs. 4.4, 5.1, 5.6 and 5.7.

    python benchmarks/thesis_figures.py [--quick] [--seeds K] [--jobs 2] [--only 5.1,5.6]
                                        [--plants two_link,m545] [--out DIR]

Fig. 4.4 (thesis §4.3): DeePC and MPC with the true model on the linearized 2-link (2.25),
noise-free random data, the step task of the thesis; both closed loops and their difference.

Figs. 5.1, 5.6, 5.7 (thesis §5.2): the sweeps, on both plants the thesis names for chapter 5
(the nonlinear 2-link of §2.1 and the M545 simulation), every point a closed loop of n = 350
steps (17.5 s, the thesis's Fig. 5.7 run length) for several collection seeds (mean and
spread). The problem is the thesis's (5.1): l1 on g and sigma, no rate or acceleration terms
(lambda_u = lambda_a = 0), solved exactly (solver 'dense', no iteration cap, no deadline);
the M545 runs without the product's local data selection (online.select 0, online.columns 0)
and without output smoothing, i.e. one fixed Hankel matrix as in the thesis.

- Fig. 5.1: c_prec and t_solve,avg over hr_y (the data length T follows from hr_y, eq. 5.7);
- Fig. 5.6: c_prec over lambda_g, measurement noise (5.9) eta = 0.02 in data and tracking;
- Fig. 5.7: ||sigma||_1 at time step k = 75 (3.75 s) and c_prec over lambda_y.

c_prec (5.3) is the mean Cartesian distance of the true (noise-free) end point -- the 2-link's
tip (2.1-2.4), the M545's shovel contact point -- to the reference point. Writes DIR/*.png
and DIR/thesis_figures.json (every run's numbers, the commit and the command); prints the
tables of the results page. Not part of the test suite.
"""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from multiprocessing import get_context  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "docs" / "results" / "thesis_figures"
#: closed-loop steps per run: the thesis's n = 350 (17.5 s, Fig. 5.7) on the M545, one period
#: of the reference (10 s) on the 2-link
STEPS = {"m545": 350, "two_link": 200}
SIGMA_STEP = 75  #: the time step whose ||sigma||_1 Fig. 5.7 shows
NOISE_5_6 = 0.02  #: eta of (5.9) in Fig. 5.6
SIGMA_FLOOR = 1e-10  #: where Fig. 5.7's log axis shows an exact ||sigma||_1 = 0

#: The thesis's statements the plots are put beside (quoted in the results page).
THESIS = {
    "4.4": "DeePC and MPC give identical closed loops on the linearized 2-link",
    "5.1": "c_prec poor for hr_y <= 1, sweet spot 2-2.5, worse again near 3.5",
    "5.6": "eta 0.02: under-regularized for lambda_g <= 100, sweet spot ~1e3, "
    "over-regularized from ~5000",
    "5.7": "||sigma||_1 falls with lambda_y; c_prec falls, then rises for lambda_y >= 1e7",
}

#: Sweep points per figure and plant (full run; --quick takes every other one).
POINTS = {
    "5.1": {
        "two_link": [0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.5],
        "m545": [1.0, 1.5, 2.5, 3.5],
    },
    "5.6": {
        "two_link": [0.0, 0.1, 1.0, 10.0, 30.0, 100.0, 1e3, 5e3, 3e4],
        "m545": [0.0, 1.0, 10.0, 100.0, 1e3, 1e4],
    },
    "5.7": {
        "two_link": [1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e9],
        "m545": [1e1, 1e3, 1e5, 1e7, 1e9],
    },
}
SWEPT = {"5.1": "hr_y", "5.6": "lambda_g", "5.7": "lambda_y"}


# --- the 2-link arm ---------------------------------------------------------------------------
#: The nonlinear 2-link experiment: sizes, weights and the base values the sweeps start from.
TWO_LINK = dict(
    dt=0.05, t_ini=6, n=12, Q=[100.0, 100.0], R=[0.01, 0.01], u_bound=30.0,
    lambda_g=1.0, lambda_y=1e3, hr_y=2.5, damping=3.0,
)  # fmt: skip


def two_link_excitation(seed: int, samples: int, dt: float) -> np.ndarray:
    """Smooth persistently exciting torques (thesis guideline 'input smoothness'): sums of
    sinusoids of random phase, slowly varying offsets and a little white noise."""
    rng = np.random.default_rng([7, seed])
    t = np.arange(samples) * dt
    u = np.zeros((samples, 2))
    amps = ((6.0, 4.0, 2.0), (3.0, 2.0, 1.5))
    freqs = ((0.3, 0.9, 2.1), (0.45, 1.3, 2.9))
    for j in range(2):
        for a, f in zip(amps[j], freqs[j], strict=True):
            u[:, j] += a * np.sin(f * rng.uniform(0.8, 1.2) * t + rng.uniform(0, 2 * np.pi))
    return u + rng.normal(0.0, 0.5, u.shape)


def two_link_reference(steps: int, dt: float) -> np.ndarray:
    """Joint-angle reference (steps, 2): a slow closed path of the arm around (0.3, 0.4) rad,
    blended in from the resting arm over the first 2 s (so c_prec measures tracking, not a
    step response)."""
    t = np.arange(steps) * dt
    w = 2 * np.pi / 10.0
    path = np.column_stack((0.3 + 0.15 * np.sin(w * t), 0.4 + 0.2 * np.sin(w * t + 1.0)))
    s = np.clip(t / 2.0, 0.0, 1.0)
    return path * (s * s * (3 - 2 * s))[:, None]


def tip(angles: np.ndarray, l1: float = 1.0, l2: float = 1.0) -> np.ndarray:
    """Cartesian tip of the 2-link (2.1-2.4) for angle rows (theta, phi)."""
    th, ph = angles[..., 0], angles[..., 1]
    return np.stack(
        (l1 * np.sin(th) + l2 * np.sin(ph), -l1 * np.cos(th) - l2 * np.cos(ph)), axis=-1
    )


def two_link_collect(seed: int, noise: float, samples: int):
    """(u, y) of a collection on the nonlinear 2-link, measured with noise (5.9)."""
    from deepc_ros.sim.two_link import NonlinearTwoLink, TwoLinkParams

    c = TWO_LINK
    params = TwoLinkParams(d1=c["damping"], d2=c["damping"])
    u = two_link_excitation(seed, samples, c["dt"])
    plant = NonlinearTwoLink(c["dt"], params, noise_eta=noise, seed=10_000 + seed)
    plant.reset()
    y = np.zeros((samples, 2))
    for k in range(samples):
        y[k] = plant.output()
        plant.step(u[k])
    return u, y


def two_link_run(u_d, y_d, seed: int, noise: float, **over) -> dict:
    """One closed loop of the thesis's problem (5.1) on the nonlinear 2-link; its metrics."""
    from deepc_ros.core.deepc import GOOD_STATUSES, DeePC, DeePCConfig
    from deepc_ros.core.hankel import HankelData
    from deepc_ros.sim.two_link import NonlinearTwoLink, TwoLinkParams

    c = {**TWO_LINK, **over}
    t_ini, n, dt = c["t_ini"], c["n"], c["dt"]
    data = HankelData.from_trajectories(u_d, y_d, t_ini, n, dt=dt)
    cfg = DeePCConfig(
        t_ini=t_ini, n=n, dt=dt, Q=c["Q"], R=c["R"], lambda_g=c["lambda_g"],
        lambda_y=c["lambda_y"], lambda_u=0.0, lambda_a=0.0, u_min=-c["u_bound"],
        u_max=c["u_bound"], problem="thesis", solver="dense",
    )  # fmt: skip
    ctrl = DeePC(data, cfg)
    steps = STEPS["two_link"]
    ref = two_link_reference(steps + n, dt)
    plant = NonlinearTwoLink(
        dt, TwoLinkParams(d1=c["damping"], d2=c["damping"]), noise_eta=noise, seed=20_000 + seed
    )
    plant.reset()
    hu, hy = [], []
    for _ in range(t_ini):  # a true past trajectory: at rest, zero torque
        hy.append(plant.output())
        hu.append(np.zeros(2))
        plant.step(np.zeros(2))
    err, times, sigma, g_l1, u_abs, bad = [], [], [], [], [], 0
    for k in range(steps):
        y_now = plant.output()
        err.append(float(np.linalg.norm(tip(plant.true_output()) - tip(ref[k]))))
        sol = ctrl.solve(np.array(hu[-t_ini:]), np.array(hy[-t_ini:]), ref[k : k + n])
        times.append(sol.solve_time)
        ok = sol.status in GOOD_STATUSES
        bad += sol.status != "solved"
        sigma.append(float(np.abs(sol.sigma).sum()) if ok else math.nan)
        g_l1.append(float(np.abs(sol.g).sum()) if ok else math.nan)
        u = sol.u[0] if ok else np.zeros(2)
        u_abs.append(float(np.abs(u).mean()))
        hu.append(u)
        hy.append(y_now)
        plant.step(u)
    return {
        "c_prec": float(np.mean(err)),
        "e_max": float(np.max(err)),
        "t_solve_avg": float(np.mean(times)),
        "sigma_l1_k75": sigma[SIGMA_STEP],
        "sigma_l1_avg": float(np.nanmean(sigma)),
        "g_l1_avg": float(np.nanmean(g_l1)),
        "u_abs_avg": float(np.mean(u_abs)),
        "not_solved": int(bad),
        "columns": int(data.columns),
        "hr_y": float(data.hr_y),
        "T": int(u_d.shape[0]),
    }


def two_link_job(fig: str, seed: int, points) -> list[dict]:
    """Every point of one figure's sweep on one 2-link collection seed."""
    c = TWO_LINK
    noise = NOISE_5_6 if fig == "5.6" else 0.0
    L = c["t_ini"] + c["n"]
    longest = max(points) if fig == "5.1" else c["hr_y"]
    u_all, y_all = two_link_collect(seed, noise, int(math.ceil(longest * 2 * L + L - 1)))
    out = []
    for x in points:
        hr = x if fig == "5.1" else c["hr_y"]
        T = int(math.ceil(hr * 2 * L + L - 1))  # eq. (5.7) solved for T
        over = {} if fig == "5.1" else {SWEPT[fig]: float(x)}
        # the first T samples of one collection (thesis §4.3: the first 10 s of 25 s)
        m = two_link_run(u_all[:T], y_all[:T], seed, noise, **over)
        out.append({"plant": "two_link", "fig": fig, "seed": seed, "x": float(x), **m})
    return out


# --- the M545 ---------------------------------------------------------------------------------
#: The M545 experiment: the thesis profile's weights with the problem (5.1) (no rate terms).
M545_BASE = {"lambda_g": 1.0, "lambda_y": 1e5, "lambda_u": 0.0, "lambda_a": 0.0}
M545_HR_Y = 2.5


class _SigmaRecorder:
    """DeePC that keeps ||sigma||_1 of every solve (the closed loop reports only its mean)."""

    def __init__(self, data, fields):
        from deepc_ros.core.deepc import DeePC, DeePCConfig

        cfg = DeePCConfig(**{k: v for k, v in fields.items() if k not in ("joints", "pairing")})
        self.inner = DeePC(data, cfg)
        self.sigma: list[float] = []

    def solve(self, *args, **kwargs):
        from deepc_ros.core.deepc import GOOD_STATUSES

        sol = self.inner.solve(*args, **kwargs)
        ok = sol.status in GOOD_STATUSES
        self.sigma.append(float(np.abs(sol.sigma).sum()) if ok else math.nan)
        return sol

    def reset(self):
        self.inner.reset()


def m545_job(fig: str, seed: int, points) -> list[dict]:
    """Every point of one figure's sweep on one M545 collection (seed), 2-DOF circle."""
    from dataclasses import replace

    from deepc_ros.experiment import closed_loop
    from deepc_ros.experiment.chain import build
    from deepc_ros.experiment.collect import collect
    from deepc_ros.experiment.scenario import Scenario, ScenarioError
    from deepc_ros.profiles import controller_values

    noise = NOISE_5_6 if fig == "5.6" else 0.0
    base = Scenario(duration=STEPS["m545"] * 0.05, seed=seed, noise=noise,
                    build={"hr_y": M545_HR_Y, "smooth_outputs_hz": None})  # fmt: skip
    series, _ = collect(base)
    values = controller_values("m545_2dof_thesis", **base.controller_overrides())
    values.update({"solver": "dense", "online.select": 0, "online.columns": 0, "max_iter": 0,
                   **M545_BASE})  # fmt: skip
    out = []
    for x in points:
        sc, vals = base, dict(values)
        if fig == "5.1":
            sc = replace(base, build={**base.build, "hr_y": float(x)})
        else:
            vals[SWEPT[fig]] = float(x)
        rec = {"plant": "m545", "fig": fig, "seed": seed, "x": float(x)}
        try:
            data = build(sc, [series], ["simulation"], vals)
            holder = {}

            def factory(d, fields, holder=holder):
                holder["s"] = _SigmaRecorder(d, fields)
                return holder["s"]

            res = closed_loop.run(sc, data, vals, solver_factory=factory)
        except ScenarioError as exc:
            out.append({**rec, "error": str(exc)})
            continue
        m = res.metrics
        sig = holder["s"].sigma
        # solves start once the history is full; tick k of the run is solve k - (ticks - solves)
        first = int(m.get("ticks", len(res.t))) - len(sig)
        k = SIGMA_STEP - first
        st = m.get("statuses", {})
        rec.update(
            c_prec=float(m["c_prec"]), e_max=float(m["e_max"]),
            t_solve_avg=float(m["t_solve_avg"]),
            sigma_l1_k75=sig[k] if 0 <= k < len(sig) else math.nan,
            sigma_l1_avg=float(np.nanmean(sig)) if sig else math.nan,
            g_l1_avg=float(m.get("g_l1_avg", math.nan)),
            not_solved=int(sum(v for s, v in st.items() if s != "solved")),
            tripped=int(m.get("tracking_error_stops", 0)),
            columns=int(data.columns), hr_y=float(data.hr_y),
        )  # fmt: skip
        out.append(rec)
    return out


# --- Fig. 4.4 ---------------------------------------------------------------------------------
def fig_4_4(out: Path) -> dict:
    """DeePC and MPC (4.2) with the true model on the linearized 2-link; plot and numbers."""
    import matplotlib.pyplot as plt

    from deepc_ros.core.deepc import DeePC, DeePCConfig
    from deepc_ros.core.hankel import HankelData
    from deepc_ros.core.mpc import LinearMPC
    from deepc_ros.sim.two_link import LinearTwoLink

    dt, t_ini, n, T, steps = 0.05, 6, 15, 200, 80  # 10 s of random data, as in §4.3
    rng = np.random.default_rng(1)
    plant = LinearTwoLink(dt)
    u_d, y_d = rng.uniform(-5, 5, size=(T, 2)), np.zeros((T, 2))
    plant.reset()
    for k in range(T):
        y_d[k] = plant.output()
        plant.step(u_d[k])
    data = HankelData.from_trajectories(u_d, y_d, t_ini, n, dt=dt)
    Q, R, ub = np.diag([100.0, 100.0]), np.diag([0.01, 0.01]), 8.0
    cfg = DeePCConfig(t_ini=t_ini, n=n, dt=dt, Q=Q, R=R, u_min=-ub, u_max=ub,
                      problem="thesis", solver="dense")  # fmt: skip
    deepc = DeePC(data, cfg)
    mpc = LinearMPC(plant.Ad, plant.Bd, plant.C, plant.D, n, Q, R, -ub, ub, eps=1e-6)
    pd, pm = LinearTwoLink(dt), LinearTwoLink(dt)
    pd.reset()
    pm.reset()
    hu, hy = [np.zeros(2)] * t_ini, [np.zeros(2)] * t_ini  # at rest: a true trajectory
    target = np.array([0.3, 0.5])
    Ud, Um, Yd, Ym, statuses = [], [], [], [], []
    for _ in range(steps):
        y_now = pd.output()
        Yd.append(y_now)
        Ym.append(pm.output())
        sol = deepc.solve(np.array(hu[-t_ini:]), np.array(hy[-t_ini:]), np.tile(target, (n, 1)))
        statuses.append(sol.status)
        hu.append(sol.u[0])
        hy.append(y_now)
        pd.step(sol.u[0])
        u_m = mpc.solve(pm.x, np.tile(target, (n, 1)))[0]
        pm.step(u_m)
        Ud.append(sol.u[0])
        Um.append(u_m)
    Ud, Um, Yd, Ym = map(np.array, (Ud, Um, Yd, Ym))
    t = np.arange(steps) * dt
    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for j, name in enumerate(("θ", "φ")):
        ax[0].plot(t, Ym[:, j], "-", color=f"C{j}", lw=2.5, alpha=0.5, label=f"{name} MPC")
        ax[0].plot(t, Yd[:, j], "--", color=f"C{j}", label=f"{name} DeePC")
        ax[0].axhline(target[j], color=f"C{j}", ls=":", lw=0.8)
        ax[1].plot(t, Um[:, j], "-", color=f"C{j}", lw=2.5, alpha=0.5, label=f"F_{name} MPC")
        ax[1].plot(t, Ud[:, j], "--", color=f"C{j}", label=f"F_{name} DeePC")
    ax[2].semilogy(t, np.abs(Ud - Um).max(axis=1) + 1e-16, label="max |u_DeePC − u_MPC|")
    ax[2].semilogy(t, np.abs(Yd - Ym).max(axis=1) + 1e-16, label="max |y_DeePC − y_MPC|")
    ax[0].set_ylabel("angle [rad]")
    ax[1].set_ylabel("torque [N m]")
    ax[2].set(ylabel="difference", xlabel="t [s]")
    for a in ax:
        a.legend(fontsize=7, ncol=2)
    ax[0].set_title("Fig. 4.4 rerun: DeePC = MPC (true model), linearized 2-link")
    fig.tight_layout()
    fig.savefig(out / "fig_4_4.png", dpi=100)
    plt.close(fig)
    return {
        "u_diff_max": float(np.abs(Ud - Um).max()),
        "u_max": float(np.abs(Um).max()),
        "y_diff_max": float(np.abs(Yd - Ym).max()),
        "y_final": Yd[-1].tolist(),
        "bound_active_steps": int(np.sum(np.isclose(np.abs(Um), ub).any(axis=1))),
        "statuses": {s: statuses.count(s) for s in set(statuses)},
    }


# --- sweeps: jobs, aggregation, plots ---------------------------------------------------------
def _job(args):
    plant, fig, seed, points = args
    fn = two_link_job if plant == "two_link" else m545_job
    t0, c0 = time.perf_counter(), time.process_time()
    recs = fn(fig, seed, points)
    return recs, time.perf_counter() - t0, time.process_time() - c0


def aggregate(recs: list[dict], key: str) -> dict:
    """{x: (mean, min, max, count)} of `key` over the seeds (points with an error: skipped)."""
    by: dict = {}
    for r in recs:
        v = r.get(key)
        if v is not None and isinstance(v, float) and math.isfinite(v):
            by.setdefault(r["x"], []).append(v)
    return {x: (float(np.mean(v)), float(np.min(v)), float(np.max(v)), len(v))
            for x, v in sorted(by.items())}  # fmt: skip


def _band(ax, agg, fmt, color, label, scale=1.0):
    xs = list(agg)
    m = np.array([agg[x][0] for x in xs]) * scale
    lo = np.array([agg[x][1] for x in xs]) * scale
    hi = np.array([agg[x][2] for x in xs]) * scale
    ax.plot(xs, m, fmt, color=color, label=label)
    ax.fill_between(xs, lo, hi, color=color, alpha=0.2)


def plot_sweep(fig: str, recs: list[dict], out: Path) -> None:
    import matplotlib.pyplot as plt

    plants = [p for p in ("two_link", "m545") if any(r["plant"] == p for r in recs)]
    title = {"two_link": "nonlinear 2-link", "m545": "M545 simulation (2-DOF)"}
    f, axes = plt.subplots(len(plants), 1, figsize=(7, 3.3 * len(plants)), squeeze=False)
    for ax, plant in zip(axes[:, 0], plants, strict=True):
        rs = [r for r in recs if r["plant"] == plant]
        pos = sorted({r["x"] for r in rs if r["x"] > 0})
        zero_at = pos[0] / 10 if pos else 1.0
        rs = [{**r, "x": r["x"] if r["x"] > 0 or fig == "5.1" else zero_at} for r in rs]
        seeds = len({r["seed"] for r in rs})
        c = aggregate(rs, "c_prec")
        if fig == "5.1":
            _band(ax, c, "o-", "C0", "c_prec")
            ax.set(xlabel="hr_y", ylabel="c_prec [m]")
            ax2 = ax.twinx()
            _band(ax2, aggregate(rs, "t_solve_avg"), "s--", "C1", "t_solve,avg", 1e3)
            ax2.set_ylabel("t_solve,avg [ms]", color="C1")
            ax.axvspan(2.0, 2.5, color="g", alpha=0.1, label="thesis sweet spot")
        elif fig == "5.6":
            _band(ax, c, "o-", "C0", "c_prec")
            ax.set_xscale("log")
            ax.set(xlabel="λ_g (leftmost point: λ_g = 0)", ylabel="c_prec [m]")
            ax.axvline(1e3, color="g", ls=":", label="thesis sweet spot 1e3")
            ax.axvline(5e3, color="r", ls=":", label="thesis over-reg. 5e3")
        else:  # an exact zero (sigma unused) is drawn at SIGMA_FLOOR on the log axis
            sig = [{**r, "sigma_l1_k75": max(r.get("sigma_l1_k75", math.nan), SIGMA_FLOOR)}
                   for r in rs]  # fmt: skip
            _band(ax, aggregate(sig, "sigma_l1_k75"), "o-", "C0",
                  f"‖σ‖₁ at k = 75 (0 drawn at {SIGMA_FLOOR:g})")  # fmt: skip
            ax.set(xscale="log", yscale="log", xlabel="λ_y", ylabel="‖σ‖₁ at k = 75")
            ax2 = ax.twinx()
            _band(ax2, c, "s--", "C1", "c_prec")
            ax2.set_ylabel("c_prec [m]", color="C1")
            ax.axvline(1e7, color="r", ls=":", label="thesis: c_prec rises from 1e7")
        ax.set_title(f"Fig. {fig} rerun, {title[plant]} (mean, band: min-max of {seeds} seeds)",
                     fontsize=9)  # fmt: skip
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
    f.tight_layout()
    f.savefig(out / f"fig_{fig.replace('.', '_')}.png", dpi=100)
    plt.close(f)


def table(fig: str, recs: list[dict]) -> str:
    """Markdown table of one figure: per plant and point, the means (min-max) over seeds."""
    keys = {"5.1": ("c_prec", "t_solve_avg"), "5.6": ("c_prec", "e_max"),
            "5.7": ("sigma_l1_k75", "c_prec")}[fig]  # fmt: skip
    lines = [f"| plant | {SWEPT[fig]} | " + " | ".join(keys) + " | not certified | seeds |",
             "|---|---|" + "---|" * (len(keys) + 2)]  # fmt: skip
    for plant in ("two_link", "m545"):
        rs = [r for r in recs if r["plant"] == plant]
        if not rs:
            continue
        aggs = [aggregate(rs, k) for k in keys]
        for x in sorted({r["x"] for r in rs}):
            cells = []
            for k, a in zip(keys, aggs, strict=True):
                if x not in a:
                    cells.append("—")
                    continue
                s = 1e3 if k == "t_solve_avg" else 1.0
                m, lo, hi, _ = (v * s for v in a[x])
                cells.append(f"{m:.3g} ({lo:.3g}-{hi:.3g})")
            pts = [r for r in rs if r["x"] == x]
            bad = sum(r.get("not_solved", 0) for r in pts)
            errs = sum("error" in r for r in pts)
            extra = f" ({errs} failed)" if errs else ""
            lines.append(f"| {plant} | {x:g} | " + " | ".join(cells)
                         + f" | {bad} | {len(pts) - errs}{extra} |")  # fmt: skip
    return "\n".join(lines)


def _commit() -> str:
    try:

        def git(*a):
            return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True,
                                  check=True).stdout.strip()  # fmt: skip

        sha = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 1 seed, every other point, 2-link only")  # fmt: skip
    p.add_argument("--seeds", type=int, default=None, help="collection seeds per point "
                   "(default 3 on the 2-link, 2 on the M545)")  # fmt: skip
    p.add_argument("--jobs", type=int, default=2, help="worker processes")
    p.add_argument("--only", default="4.4,5.1,5.6,5.7", help="figures to run")
    p.add_argument("--plants", default=None, help="two_link,m545 (default both; --quick: "
                   "two_link)")  # fmt: skip
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--replot", action="store_true",
                   help="redraw plots and tables from DIR/thesis_figures.json")  # fmt: skip
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        recs = json.loads((out / "thesis_figures.json").read_text())["runs"]
        for fig in sorted({r["fig"] for r in recs}):
            rs = [r for r in recs if r["fig"] == fig]
            plot_sweep(fig, rs, out)
            print(f"\nFig. {fig} (thesis: {THESIS[fig]})\n{table(fig, rs)}")
        return 0
    figs = [f.strip() for f in args.only.split(",") if f.strip()]
    plants = (args.plants or ("two_link" if args.quick else "two_link,m545")).split(",")
    t0 = time.perf_counter()
    doc = {"commit": _commit(), "command": " ".join([Path(sys.argv[0]).name, *(argv or
           sys.argv[1:])]), "thesis": THESIS, "two_link": TWO_LINK, "m545_base": M545_BASE,
           "steps": STEPS}  # fmt: skip
    if "4.4" in figs:
        doc["fig_4_4"] = fig_4_4(out)
        print(f"Fig. 4.4: {doc['fig_4_4']}", flush=True)
    jobs = []
    for fig in (f for f in figs if f in POINTS):
        for plant in plants:
            pts = POINTS[fig][plant][:: 2 if args.quick else 1]
            n_seeds = args.seeds or (1 if args.quick else 3 if plant == "two_link" else 2)
            jobs += [(plant, fig, seed, pts) for seed in range(n_seeds)]
    # the slow M545 jobs first, so the two workers finish together
    jobs.sort(key=lambda j: j[0] != "m545")
    recs, cpu_s = [], 0.0
    if jobs:
        with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
            for (plant, fig, seed, _), (rs, wall, cpu) in zip(jobs, pool.map(_job, jobs),
                                                             strict=True):  # fmt: skip
                recs += rs
                cpu_s += cpu
                print(f"  {plant} Fig. {fig} seed {seed}: {len(rs)} runs, {wall:.0f} s "
                      f"({cpu:.0f} s CPU)", flush=True)  # fmt: skip
    doc["runs"] = recs
    for fig in (f for f in figs if f in POINTS):
        rs = [r for r in recs if r["fig"] == fig]
        plot_sweep(fig, rs, out)
        print(f"\nFig. {fig} (thesis: {THESIS[fig]})\n{table(fig, rs)}", flush=True)
    doc["wall_s"], doc["job_cpu_s"] = time.perf_counter() - t0, cpu_s
    (out / "thesis_figures.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    print(f"\n{len(recs)} runs in {doc['wall_s'] / 60:.1f} min ({cpu_s / 60:.1f} min CPU in "
          f"the workers) -> {out}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

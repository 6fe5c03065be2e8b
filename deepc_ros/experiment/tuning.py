"""DeePC tuning on the simulator: the thesis's procedure (§5.2.4, Fig. 5.9) and an Optuna search.

Every candidate is a run of the ROS-free closed loop (closed_loop.run) on the same recorded
data, artifacts cached per (T_ini, N, hr_y); the result is a profile delta (tuning_best.yaml)
that deepc_controller loads with --params-file. Deterministic per candidate: no wall-clock
deadline inside the loop; the solve times are measured and compared with the budget.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

from deepc_ros.experiment import closed_loop
from deepc_ros.experiment.chain import build, build_settings
from deepc_ros.experiment.scenario import Scenario, ScenarioError

#: Optuna trial constraint: solve time p99 minus the budget [s] (feasible when <= 0).
BUDGET_CONSTRAINT = "t_solve_p99_over_budget"
#: Parameters a tuning changes (written to the profile it produces).
TUNED = ("t_ini", "n", "Q", "R", "lambda_g", "lambda_y", "lambda_u", "lambda_a")


def delay_horizon(dt: float = 0.05) -> int:
    """T_ini = N from the valve delay (thesis §5.2.4): twice dead time + lag time constant,
    in whole periods rounded up to a multiple of 5 (10 ... 30)."""
    from deepc_ros.sim.m545 import M545Params

    p = M545Params()
    pos, neg = p.dead_times()
    tau = 1.0 / (2 * math.pi * min(p.lag_bandwidth))
    k = math.ceil(2.0 * (max(pos.max(), neg.max()) + tau) / dt)
    return int(min(30, max(10, 5 * math.ceil(k / 5))))


def c_prec_of(rec) -> float:
    """c_prec of a record, inf for a failed candidate."""
    v = rec["metrics"].get("c_prec", math.inf)
    return v if isinstance(v, float) and math.isfinite(v) else math.inf


class Interrupted(Exception):
    """A run stopped because Evaluator.stop said so (Ctrl-C in deepc_tune)."""


class Evaluator:
    """Closed-loop runs of candidate parameters on one recording; artifacts cached.

    `stop`: None or a callable checked every simulated second of a run; True raises
    Interrupted (a stop request is honoured within a second of simulation)."""

    def __init__(self, sc: Scenario, bags, values: dict, out: Path, budget: float, log=None):
        self.sc, self.bags, self.values = sc, bags, dict(values)
        self.out, self.budget, self.log = Path(out), float(budget), log
        self.records: list[dict] = []
        self._artifacts: dict = {}
        self.stop = None

    def _check_stop(self, t: float) -> None:
        if self.stop is not None and self.stop():
            raise Interrupted(f"stopped at t = {t:.0f} s")

    def artifact(self, t_ini: int, n: int, hr_y: float):
        key = (int(t_ini), int(n), float(hr_y))
        if key not in self._artifacts:
            path = self.out / f"hankel_t{key[0]}_n{key[1]}_hr{key[2]:g}.npz"
            sc = replace(self.sc, build={**self.sc.build, "hr_y": key[2]})
            values = {**self.values, "t_ini": key[0], "n": key[1]}
            self._artifacts[key] = (build(sc, *self.bags, values, path), path)
        return self._artifacts[key]

    def __call__(self, params: dict, hr_y: float = 2.5, stage: str = "") -> dict:
        """Run one candidate: {'stage', 'hr_y', 'params', 'metrics', 'artifact'}."""
        values = {**self.values, **params}
        t_ini, n = self.horizons(values)
        rec = {"stage": stage, "hr_y": hr_y, "params": {k: values[k] for k in TUNED}}
        rec["params"].update(t_ini=t_ini, n=n)
        try:
            data, path = self.artifact(t_ini, n, hr_y)
            res = closed_loop.run(self.sc, data, {**values, "t_ini": 0, "n": 0},
                                  progress=self._check_stop)  # fmt: skip
            rec["metrics"] = res.metrics
            rec["artifact"] = str(path)
        except ScenarioError as exc:
            rec["metrics"] = {"c_prec": math.inf, "error": str(exc)}
        self.records.append(rec)
        if self.log is not None:
            m = rec["metrics"]
            self.log(f"  {stage:<9} {_short(params)} hr_y {hr_y:g}: c_prec "
                     f"{m['c_prec']:.4f} m, t_solve {m.get('t_solve_avg', math.nan) * 1e3:.1f} "
                     f"ms, ||sigma||_1 {m.get('sigma_l1_avg', math.nan):.3g}")  # fmt: skip
        return rec

    def horizons(self, values: dict) -> tuple[int, int]:
        """(T_ini, N) a candidate's artifact is built with: its own, else the builder's."""
        b = build_settings(self.sc, values)
        return int(b["t_ini"]), int(b["n"])


def _short(params: dict) -> str:
    return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in params.items())  # fmt: skip


def procedure(ev: Evaluator, *, lambda_y, sigma_target, lambda_g, hr_y, r_values) -> dict:
    """Thesis §5.2.4 step by step; returns the best record (all are in ev.records)."""
    k = delay_horizon()
    default = ev.horizons({"t_ini": 0, "n": 0})
    cands = [{"t_ini": k, "n": k}, {"t_ini": default[0], "n": default[1]}]
    cands = [c for i, c in enumerate(cands) if c not in cands[:i]]
    h_recs = [ev(c, 2.5, "horizon") for c in cands]
    h_best = min(h_recs, key=c_prec_of)["params"]
    best = {"t_ini": h_best["t_ini"], "n": h_best["n"]}
    # lambda_y: the smallest value whose mean ||sigma||_1 meets the target
    ly_recs = [ev({**best, "lambda_y": ly}, 2.5, "lambda_y") for ly in sorted(lambda_y)]
    ok = [r for r in ly_recs if r["metrics"].get("sigma_l1_avg", math.inf) <= sigma_target]
    best["lambda_y"] = (ok[0] if ok else min(ly_recs, key=c_prec_of))["params"]["lambda_y"]
    # lambda_g: between under- and over-regularization (minimum c_prec)
    lg_recs = [ev({**best, "lambda_g": lg}, 2.5, "lambda_g") for lg in sorted(lambda_g)]
    best["lambda_g"] = min(lg_recs, key=c_prec_of)["params"]["lambda_g"]
    # more data while the solve time stays below 75 % of the budget
    hr_recs, hr_best = [], 2.5
    for hr in sorted(hr_y):
        rec = ev(best, hr, "hr_y")
        hr_recs.append(rec)
        if rec["metrics"].get("t_solve_avg", math.inf) > 0.75 * ev.budget:
            break
        if c_prec_of(rec) <= min(c_prec_of(r) for r in hr_recs):
            hr_best = hr
    # then R (Q fixed: only the ratio matters)
    r_recs = [ev({**best, "R": [float(rv)]}, hr_best, "R") for rv in sorted(r_values)]
    out = min(r_recs + lg_recs + hr_recs + h_recs, key=c_prec_of)
    out["sweeps"] = {"lambda_y": ly_recs, "lambda_g": lg_recs, "hr_y": hr_recs}
    return out


def optuna_objective(ev: Evaluator, t_ini_choices):
    """The Optuna objective: c_prec, with the solve-time budget as a trial constraint."""

    def objective(trial):
        k = int(trial.suggest_categorical("t_ini", [int(v) for v in t_ini_choices]))
        params = {
            "t_ini": k,
            "n": k,
            "lambda_g": trial.suggest_float("lambda_g", 0.1, 1000.0, log=True),
            "lambda_y": trial.suggest_float("lambda_y", 1e2, 1e8, log=True),
            "lambda_u": trial.suggest_float("lambda_u", 0.1, 1000.0, log=True),
            "lambda_a": trial.suggest_float("lambda_a", 0.01, 100.0, log=True),
        }
        hr_y = float(ev.sc.build.get("hr_y", 2.5))
        rec = ev(params, hr_y, f"trial {trial.number}")
        m = rec["metrics"]
        t99 = m.get("t_solve_p99", math.inf)
        trial.set_constraint(BUDGET_CONSTRAINT, float(min(t99 - ev.budget, 1e9)))
        trial.set_user_attr("pid", os.getpid())
        trial.set_user_attr("metrics", {k: v for k, v in m.items() if not isinstance(v, dict)})
        trial.set_user_attr("artifact", rec.get("artifact"))
        trial.set_user_attr("params", rec["params"])
        trial.set_user_attr("hr_y", hr_y)
        c = c_prec_of(rec)
        return c if math.isfinite(c) else 1e3

    return objective


def best_trial(trials):
    """The best feasible (budget) completed trial, else the best completed; None if none.

    `trials`: a list of trials (one read of a shared study, so that what is reported as best
    and what is listed beside it are the same snapshot) or a study."""
    import optuna

    trials = getattr(trials, "trials", trials)
    done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        return None
    feasible = [t for t in done if t.constraints.get(BUDGET_CONSTRAINT, 1.0) <= 0] or done
    return min(feasible, key=lambda t: t.value)

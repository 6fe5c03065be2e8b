"""`deepc_tune`: DeePC tuning on the simulator -- the thesis's procedure or an Optuna search.

    deepc_tune procedure [scenario options] [--bag BAG ...] [--out DIR] [grid options]
    deepc_tune optuna    [scenario options] [--bag BAG ...] [--out DIR] [--trials N]
                         [--workers K] [--storage URL] [--study NAME]

`procedure` automates thesis §5.2.4 / Fig. 5.9: T_ini and N from the valve delay, T from
hr_y = 2.5, lambda_y until the mean ||sigma||_1 meets its target, lambda_g between under- and
over-regularisation, more data (larger hr_y) while the solve time stays below 75 % of the
budget, then R (Q fixed: only the ratio matters). Every candidate is a closed-loop run of
the real nodes on the simulator (tools.pipeline). Sweep plots: c_prec over lambda_g (Fig.
5.6), ||sigma||_1 and c_prec over lambda_y (Fig. 5.7), c_prec and t_solve over hr_y (Fig. 5.1).

`optuna` searches (lambda_g, lambda_y, lambda_u, lambda_a, T_ini = N) minimising c_prec
subject to t_solve_p99 <= budget, with K local worker processes on one RDB storage (default
a SQLite file in DIR; for several machines give the same PostgreSQL URL and --study to each,
e.g. ``--storage postgresql://user:pass@host/deepc --study m545``; needs psycopg2).

Both write DIR/best.yaml, a deepc_controller parameter file (``--params-file``), and
DIR/tune.json with every evaluation. Without --bag, data are collected once into DIR/collect.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

PROG = "deepc_tune"
BUDGET = 0.05  # s, one control period
#: Parameters written to best.yaml (deepc_controller names), the QP method and tolerance
#: included: the controller on the machine then solves as the tuning measured.
CONTROLLER_KEYS = ("t_ini", "n", "Q", "R", "lambda_g", "lambda_y", "lambda_u", "lambda_a",
                   "u_min", "u_max", "solver", "eps_abs", "eps_rel", "refine_eps", "sigma_norm",
                   "g_norm", "rate_norm", "hold.joints", "hold.gain", "hold.max_rate",
                   "online.window", "online.every")  # fmt: skip


#: Optuna trial constraint: solve time p99 minus the budget [s] (feasible when <= 0).
BUDGET_CONSTRAINT = "t_solve_p99_over_budget"


def controller_keys(params: dict) -> dict:
    """The CONTROLLER_KEYS of `params` that it has (the hold.* keys only where it holds)."""
    return {k: params[k] for k in CONTROLLER_KEYS if k in params}


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"{PROG}: {message}", file=sys.stderr)
        sys.exit(2)


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of numbers: {text}") from None
    if not vals:
        raise argparse.ArgumentTypeError("empty list")
    return vals


def make_parser() -> argparse.ArgumentParser:
    from deepc_ros.tools.pipeline import PROBLEMS

    p = _Parser(prog=PROG, description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="mode", required=True, parser_class=_Parser)
    for name in ("procedure", "optuna"):
        s = sub.add_parser(name, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        s.add_argument("--dof", type=int, choices=(2, 4), default=2)
        s.add_argument("--center", nargs=2, type=float, metavar=("X", "Z"), default=[5.5, 0.5])
        s.add_argument("--radius", type=float, default=0.5)
        s.add_argument("--period", type=float, default=20.0)
        s.add_argument("--duration", type=float, default=15.0, help="s of tracking per run")
        s.add_argument("--noise", type=float, default=0.0)
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--bag", nargs="+", help="excitation bags (default: collect fresh)")
        s.add_argument("--collect-duration", type=float, default=60.0)
        s.add_argument("--budget", type=float, default=BUDGET, help="solve-time budget [s]")
        s.add_argument("--out", default="tune_out")
        s.add_argument("--quiet", action="store_true", help="no progress bars")
        s.add_argument(
            "--problem",
            choices=PROBLEMS,
            default="thesis",
            help="tune (6.3) or the all-quadratic variant with the online update (README)",
        )
    s = sub.choices["procedure"]
    s.add_argument("--lambda-y", type=_floats, default=[1e2, 1e3, 1e4, 1e5, 1e6])
    s.add_argument("--sigma-target", type=float, default=0.01,
                   help="mean ||sigma||_1 target [m] for choosing lambda_y")  # fmt: skip
    s.add_argument("--lambda-g", type=_floats, default=[0.1, 1.0, 10.0, 100.0])
    s.add_argument("--hr-y", type=_floats, default=[2.5, 3.5, 5.0])
    s.add_argument("--r-values", type=_floats, default=[0.3, 1.0, 3.0])
    s = sub.choices["optuna"]
    s.add_argument("--trials", type=int, default=8, help="trials per worker")
    s.add_argument("--workers", type=int, default=1, help="local worker processes")
    s.add_argument("--storage", default=None, help="RDB URL (default sqlite:///DIR/optuna.db)")
    s.add_argument("--study", default="deepc_tune", help="study name (shared across machines)")
    s.add_argument("--t-ini", type=_floats, default=[10, 15, 20, 25], help="T_ini = N choices")
    return p


# --- shared -----------------------------------------------------------------------------------
def scenario_from_args(args):
    from deepc_ros.tools.pipeline import Scenario

    return Scenario(
        dof=args.dof, center=tuple(args.center), radius=args.radius, period=args.period,
        duration=args.duration, noise=args.noise, seed=args.seed,
        collect_duration=args.collect_duration, problem=args.problem,
    )  # fmt: skip


def delay_horizon(dt: float = 0.05) -> int:
    """T_ini = N from the valve delay (thesis §5.2.4): twice dead time + lag time constant,
    in whole periods rounded up to a multiple of 5 (10 ... 30)."""
    from deepc_ros.sim.m545 import M545Params

    p = M545Params()
    pos, neg = p.dead_times()
    tau = 1.0 / (2 * math.pi * min(p.lag_bandwidth))
    k = math.ceil(2.0 * (max(pos.max(), neg.max()) + tau) / dt)
    return int(min(30, max(10, 5 * math.ceil(k / 5))))


class Evaluator:
    """Closed-loop runs of candidate settings, artifacts cached per (T_ini, N, hr_y)."""

    def __init__(self, sc, bags, out: Path, budget: float, quiet: bool = True):
        self.sc, self.bags, self.out, self.budget, self.quiet = sc, bags, out, budget, quiet
        self.records: list[dict] = []
        self._artifacts: dict = {}

    def artifact(self, t_ini: int, n: int, hr_y: float) -> Path:
        from deepc_ros.tools.pipeline import build

        key = (int(t_ini), int(n), float(hr_y))
        if key not in self._artifacts:
            path = self.out / f"hankel_t{key[0]}_n{key[1]}_hr{key[2]:g}.npz"
            sc = self._scenario({"t_ini": key[0], "n": key[1]}, hr_y)
            build(sc, self.bags, path)
            self._artifacts[key] = path
        return self._artifacts[key]

    def _scenario(self, params: dict, hr_y: float):
        return replace(self.sc, controller={**self.sc.controller, **params}, hr_y=hr_y)

    def __call__(self, params: dict, hr_y: float = 2.5, stage: str = "") -> dict:
        """Run one candidate; the record holds its parameters and run metrics."""
        from deepc_ros.tools.pipeline import PipelineError, closed_loop

        sc = self._scenario(params, hr_y)
        cp = sc.controller_params()
        rec = {"stage": stage, "hr_y": hr_y, "params": controller_keys(cp)}
        try:
            art = self.artifact(cp["t_ini"], cp["n"], hr_y)
            res = closed_loop(replace(sc, controller={**sc.controller, "time_limit": 0.9 *
                                                      self.budget}), art)  # fmt: skip
            rec["metrics"] = res.metrics
            rec["artifact"] = str(art)
        except PipelineError as exc:
            rec["metrics"] = {"c_prec": math.inf, "error": str(exc)}
        self.records.append(rec)
        if not self.quiet:
            m = rec["metrics"]
            print(f"  {stage:<9} {_short(params)} hr_y {hr_y:g}: c_prec {m['c_prec']:.4f} m, "
                  f"t_solve {m.get('t_solve_avg', math.nan) * 1e3:.1f} ms, "
                  f"||sigma||_1 {m.get('sigma_l1_avg', math.nan):.3g}", flush=True)  # fmt: skip
        return rec


def _short(params: dict) -> str:
    return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in params.items())  # fmt: skip


def _c(rec) -> float:
    v = rec["metrics"].get("c_prec", math.inf)
    return v if isinstance(v, float) and math.isfinite(v) else math.inf


def write_best(out: Path, params: dict, artifact: str | None, metrics: dict) -> Path:
    """best.yaml: a deepc_controller parameter file (doubles keep their decimal point)."""
    from deepc_ros.tools.pipeline import INT_PARAMS

    ros = {}
    for k, v in controller_keys(params).items():
        if k in INT_PARAMS:
            v = int(v)
        elif isinstance(v, (list, tuple, np.ndarray)):
            v = [x if isinstance(x, str) else float(x) for x in v]
        elif not isinstance(v, str):
            v = float(v)
        *groups, leaf = k.split(".")  # hold.joints -> hold: {joints: ...}, as rcl reads it
        node = ros
        for g in groups:
            node = node.setdefault(g, {})
        node[leaf] = v
    if artifact:
        ros["hankel_file"] = str(Path(artifact).resolve())
    path = out / "best.yaml"
    head = (f"# deepc_tune best: c_prec {metrics.get('c_prec', math.nan):.4f} m, "
            f"t_solve_avg {metrics.get('t_solve_avg', math.nan) * 1e3:.1f} ms\n")  # fmt: skip
    path.write_text(head + yaml.safe_dump({"deepc_controller": {"ros__parameters": ros}},
                                          sort_keys=False))  # fmt: skip
    return path


def load_params_file(path) -> dict:
    """The deepc_controller parameters of a best.yaml (nested keys joined: hold.joints)."""
    doc = yaml.safe_load(Path(path).read_text())

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    return dict(flat(doc["deepc_controller"]["ros__parameters"]))


def _prepare(args) -> tuple:
    from deepc_ros.tools.pipeline import collect, validate

    sc = scenario_from_args(args)
    validate(sc)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.bag:
        for b in args.bag:
            if not Path(b).exists():
                raise FileNotFoundError(f"bag {b} does not exist")
        bags = [str(b) for b in args.bag]
    else:
        bag = out / "collect"
        bags = [str(bag if bag.exists() else collect(sc, bag))]
    return sc, bags, out


# --- procedure --------------------------------------------------------------------------------
def run_procedure(args) -> dict:
    """Thesis §5.2.4 step by step; returns the best record."""
    sc, bags, out = _prepare(args)
    ev = Evaluator(sc, bags, out, args.budget, quiet=args.quiet)
    from deepc_ros.tools.pipeline import CONTROLLER_DEFAULTS

    # horizons: the thesis's rule (T_ini = N from the valve delay) against the pipeline's
    # defaults (T_ini = 10, N = 20: better on this simulator at hr_y = 2.5, see README)
    k = delay_horizon()
    dflt = CONTROLLER_DEFAULTS[sc.dof]
    cands = [{"t_ini": k, "n": k}, {"t_ini": int(dflt["t_ini"]), "n": int(dflt["n"])}]
    cands = [c for i, c in enumerate(cands) if c not in cands[:i]]
    if not args.quiet:
        print(f"{PROG}: T_ini = N = {k} from the valve delay, or the defaults; T from hr_y 2.5")
    h_recs = [ev(c, 2.5, "horizon") for c in cands]
    h_best = min(h_recs, key=_c)["params"]
    best = {"t_ini": h_best["t_ini"], "n": h_best["n"]}
    # lambda_y: smallest value whose mean ||sigma||_1 meets the target
    ly_recs = [ev({**best, "lambda_y": ly}, 2.5, "lambda_y") for ly in sorted(args.lambda_y)]
    ok = [r for r in ly_recs if r["metrics"].get("sigma_l1_avg", math.inf) <= args.sigma_target]
    pick = ok[0] if ok else min(ly_recs, key=_c)
    best["lambda_y"] = pick["params"]["lambda_y"]
    # lambda_g: between under- and over-regularisation (minimum c_prec)
    lg_recs = [ev({**best, "lambda_g": lg}, 2.5, "lambda_g") for lg in sorted(args.lambda_g)]
    best["lambda_g"] = min(lg_recs, key=_c)["params"]["lambda_g"]
    # more data while the solve time stays below 75 % of the budget
    hr_recs, hr_best = [], 2.5
    for hr in sorted(args.hr_y):
        rec = ev(best, hr, "hr_y")
        hr_recs.append(rec)
        if rec["metrics"].get("t_solve_avg", math.inf) > 0.75 * args.budget:
            break
        if _c(rec) <= min(_c(r) for r in hr_recs):
            hr_best = hr
    # then Q/R (Q fixed, R scaled)
    r_recs = [ev({**best, "R": [rv]}, hr_best, "R") for rv in sorted(args.r_values)]
    best_rec = min(r_recs + lg_recs + hr_recs + h_recs, key=_c)
    plot_sweeps(out, ly_recs, lg_recs, hr_recs, args.budget)
    _finish(out, ev, best_rec)
    return best_rec


def plot_sweeps(out: Path, ly, lg, hr, budget) -> None:
    """The three sweep figures (thesis Figs. 5.6, 5.7, 5.1 on our simulator)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def xs(recs, key):
        return [r["params"][key] for r in recs]

    def ys(recs, key, scale=1.0):
        return [r["metrics"].get(key, math.nan) * scale for r in recs]

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogx(xs(lg, "lambda_g"), ys(lg, "c_prec"), "o-")
    ax.set(xlabel="λ_g", ylabel="c_prec [m]", title="c_prec over λ_g (cf. thesis Fig. 5.6)")
    fig.tight_layout()
    fig.savefig(out / "sweep_lambda_g.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.loglog(xs(ly, "lambda_y"), ys(ly, "sigma_l1_avg"), "o-", color="C0")
    ax.set(xlabel="λ_y", ylabel="mean ‖σ‖₁ [m]", title="‖σ‖₁ and c_prec over λ_y (Fig. 5.7)")
    ax2 = ax.twinx()
    ax2.semilogx(xs(ly, "lambda_y"), ys(ly, "c_prec"), "s--", color="C1")
    ax2.set_ylabel("c_prec [m]", color="C1")
    fig.tight_layout()
    fig.savefig(out / "sweep_lambda_y.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([r["hr_y"] for r in hr], ys(hr, "c_prec"), "o-", color="C0")
    ax.set(xlabel="hr_y", ylabel="c_prec [m]", title="c_prec and t_solve over hr_y (Fig. 5.1)")
    ax2 = ax.twinx()
    ax2.plot([r["hr_y"] for r in hr], ys(hr, "t_solve_avg", 1e3), "s--", color="C1")
    ax2.axhline(0.75 * budget * 1e3, color="r", ls=":", label="75 % budget")
    ax2.set_ylabel("t_solve avg [ms]", color="C1")
    ax2.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "sweep_hr_y.png", dpi=110)
    plt.close(fig)


def _finish(out: Path, ev: Evaluator, best_rec: dict) -> None:
    write_best(out, best_rec["params"], best_rec.get("artifact"), best_rec["metrics"])
    (out / "tune.json").write_text(
        json.dumps({"best": best_rec, "evaluations": ev.records}, indent=2, default=str) + "\n"
    )


# --- optuna -----------------------------------------------------------------------------------
def _worker(config: dict, domain: int, n_trials: int) -> None:
    """One worker process: its own ROS domain, trials on the shared storage."""
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    args = argparse.Namespace(**config)
    sc = scenario_from_args(args)
    ev = Evaluator(sc, config["bags"], Path(config["out"]), args.budget, quiet=args.quiet)
    study = optuna.load_study(study_name=args.study, storage=args.storage)

    def objective(trial):
        k = int(trial.suggest_categorical("t_ini", [int(v) for v in args.t_ini]))
        params = {
            "t_ini": k,
            "n": k,
            "lambda_g": trial.suggest_float("lambda_g", 0.1, 1000.0, log=True),
            "lambda_y": trial.suggest_float("lambda_y", 1e2, 1e6, log=True),
            "lambda_u": trial.suggest_float("lambda_u", 0.1, 100.0, log=True),
            "lambda_a": trial.suggest_float("lambda_a", 0.1, 100.0, log=True),
        }
        rec = ev(params, sc.hr_y, f"trial {trial.number}")
        m = rec["metrics"]
        t99 = m.get("t_solve_p99", math.inf)
        # feasible when <= 0 (Optuna >= 5 trial constraints; the workers' TPE sampler uses them)
        trial.set_constraint(BUDGET_CONSTRAINT, float(min(t99 - args.budget, 1e9)))
        trial.set_user_attr("pid", os.getpid())
        trial.set_user_attr("metrics", {k: v for k, v in m.items() if not isinstance(v, dict)})
        trial.set_user_attr("artifact", rec.get("artifact"))
        c = _c(rec)
        return c if math.isfinite(c) else 1e3

    study.optimize(objective, n_trials=n_trials)


def run_optuna(args) -> dict:
    """K workers on one study; returns the best feasible trial as a record."""
    import multiprocessing as mp

    import optuna

    sc, bags, out = _prepare(args)
    storage = args.storage or f"sqlite:///{(out / 'optuna.db').resolve()}"
    sampler = optuna.samplers.TPESampler(seed=args.seed)
    optuna.create_study(study_name=args.study, storage=storage, sampler=sampler,
                        direction="minimize", load_if_exists=True)  # fmt: skip
    config = {**vars(args), "storage": storage, "bags": bags, "out": str(out)}
    base = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    if args.workers <= 1:
        _worker(config, base, args.trials)
    else:
        ctx = mp.get_context("spawn")
        procs = [ctx.Process(target=_worker, args=(config, 1 + (base + i) % 100, args.trials))
                 for i in range(1, args.workers + 1)]  # fmt: skip
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        bad = [p.exitcode for p in procs if p.exitcode != 0]
        if bad:
            raise RuntimeError(f"{len(bad)} optuna worker(s) failed (exit codes {bad})")
    study = optuna.load_study(study_name=args.study, storage=storage)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise RuntimeError("no optuna trial completed")
    feasible = [t for t in done if t.constraints.get(BUDGET_CONSTRAINT, 1.0) <= 0] or done
    t = min(feasible, key=lambda t: t.value)
    params = {**sc.controller_params(), **t.params, "n": t.params["t_ini"]}
    rec = {"params": controller_keys(params), "metrics": t.user_attrs["metrics"],
           "artifact": t.user_attrs.get("artifact"), "trial": t.number}  # fmt: skip
    write_best(out, rec["params"], rec["artifact"], rec["metrics"])
    trials = [{"number": x.number, "value": x.value, "params": x.params,
               "pid": x.user_attrs.get("pid")} for x in done]  # fmt: skip
    (out / "tune.json").write_text(json.dumps({"best": rec, "trials": trials}, indent=2,
                                              default=str) + "\n")  # fmt: skip
    return rec


def main(argv=None) -> int:
    """Entry point: exit 1 with one line on a bad setting or a failed run."""
    args = make_parser().parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from deepc_ros.tools.pipeline import PipelineError

    try:
        if args.mode == "optuna" and (args.trials < 1 or args.workers < 1):
            raise PipelineError("--trials and --workers must be >= 1")
        rec = run_procedure(args) if args.mode == "procedure" else run_optuna(args)
    except ImportError as exc:
        print(f"{PROG}: {exc} (pip install optuna==5.1.0)", file=sys.stderr)
        return 1
    except (PipelineError, RuntimeError, OSError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 1
    m = rec["metrics"]
    print(f"{PROG}: best {_short(rec['params'])}: c_prec {m.get('c_prec', math.nan):.4f} m, "
          f"t_solve_avg {m.get('t_solve_avg', math.nan) * 1e3:.1f} ms -> "
          f"{Path(args.out) / 'best.yaml'}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`deepc_tune`: DeePC tuning on the simulator -- the thesis's procedure or an Optuna search.

    deepc_tune procedure [scenario options] [--bag BAG ...] [--out DIR] [grid options]
    deepc_tune optuna    [scenario options] [--bag BAG ...] [--out DIR] [--trials N]
                         [--workers K] [--storage URL] [--study NAME]

`procedure` automates thesis §5.2.4 / Fig. 5.9: T_ini and N from the valve delay, T from
hr_y = 2.5, lambda_y until the mean ||sigma||_1 meets its target, lambda_g between under- and
over-regularization, more data (larger hr_y) while the solve time stays below 75 % of the
budget, then R (Q fixed: only the ratio matters). Sweep plots: c_prec over lambda_g (Fig.
5.6), ||sigma||_1 and c_prec over lambda_y (Fig. 5.7), c_prec and t_solve over hr_y (Fig. 5.1).

`optuna` searches (lambda_g, lambda_y, lambda_u, lambda_a, T_ini = N) minimizing c_prec
subject to t_solve_p99 <= budget, with K local worker processes on one RDB storage (default
a SQLite file in DIR). Several machines share one study through a PostgreSQL URL: run the
same command with ``--storage postgresql+psycopg2://user:pass@host/db --study NAME`` on each.

Every candidate is a run of the ROS-free closed loop on the same data (collected once into
DIR/collect unless --bag is given). Both write DIR/best.yaml, a deepc_controller params file
(the profile's values the tuning changed, and hankel_file), and DIR/tune.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from deepc_ros.tools.cli import OneLineParser

PROG = "deepc_tune"
BUDGET = 0.05  # s, one control period


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of numbers: {text}") from None
    if not vals:
        raise argparse.ArgumentTypeError("empty list")
    return vals


def make_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n")[0].split(": ", 1)[1])
    sub = p.add_subparsers(dest="mode", required=True, parser_class=OneLineParser)
    for name in ("procedure", "optuna"):
        s = sub.add_parser(name)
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
        s.add_argument("--quiet", action="store_true", help="no progress lines")
        s.add_argument("--profile", default=None, metavar="NAME|FILE",
                       help="profile to start from (default: per --dof and --noise)")  # fmt: skip
    s = sub.choices["procedure"]
    s.add_argument("--lambda-y", type=_floats, default=[1e2, 1e4, 1e6, 1e8])
    s.add_argument("--sigma-target", type=float, default=0.01,
                   help="mean ||sigma||_1 target [m] for choosing lambda_y")  # fmt: skip
    s.add_argument("--lambda-g", type=_floats, default=[0.3, 1.0, 3.0, 10.0, 30.0])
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
def _prepare(args):
    """(Evaluator, out dir, profile values) for the arguments; ScenarioError on bad input."""
    from deepc_ros.experiment.chain import read_bags
    from deepc_ros.experiment.collect import collect
    from deepc_ros.experiment.scenario import Scenario, ScenarioError, validate
    from deepc_ros.experiment.tuning import Evaluator
    from deepc_ros.profiles import controller_values, profile_for

    profile = args.profile or profile_for(args.dof, noise=args.noise)
    sc = Scenario(
        dof=args.dof, center=tuple(args.center), radius=args.radius, period=args.period,
        duration=args.duration, noise=args.noise, seed=args.seed,
        collect_duration=args.collect_duration, profile=profile,
    )  # fmt: skip
    validate(sc)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.bag:
        for b in args.bag:
            if not Path(b).exists():
                raise ScenarioError(f"bag {b} does not exist")
        bags = read_bags(args.bag)
    else:
        bag = out / "collect"
        if bag.exists():  # collected by an earlier run (or the first worker)
            bags = read_bags([bag])
        else:
            series, path = collect(sc, bag)
            bags = ([series], [str(path)])
    values = controller_values(profile, **sc.controller_overrides())
    log = None if args.quiet else (lambda line: print(line, flush=True))
    return Evaluator(sc, bags, values, out, args.budget, log), out


def write_best(out: Path, rec: dict) -> Path:
    """DIR/best.yaml: the tuned parameters and the artifact, as a deepc_controller params file."""
    from deepc_ros.profiles import write_profile

    m = rec["metrics"]
    values = dict(rec["params"])
    if rec.get("artifact"):
        values["hankel_file"] = str(Path(rec["artifact"]).resolve())
    head = (f"deepc_tune best: c_prec {m.get('c_prec', math.nan):.4f} m, "
            f"t_solve_avg {m.get('t_solve_avg', math.nan) * 1e3:.1f} ms\n"
            f"deepc_controller --ros-args --params-file {out / 'best.yaml'}")  # fmt: skip
    return write_profile(out / "best.yaml", values, head)


def plot_sweeps(out: Path, sweeps: dict, budget: float) -> None:
    """The three sweep figures (thesis Figs. 5.6, 5.7, 5.1 on our simulator)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def ys(recs, key, scale=1.0):
        return [r["metrics"].get(key, math.nan) * scale for r in recs]

    lg, ly, hr = sweeps["lambda_g"], sweeps["lambda_y"], sweeps["hr_y"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogx([r["params"]["lambda_g"] for r in lg], ys(lg, "c_prec"), "o-")
    ax.set(xlabel="λ_g", ylabel="c_prec [m]", title="c_prec over λ_g (cf. thesis Fig. 5.6)")
    fig.tight_layout()
    fig.savefig(out / "sweep_lambda_g.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = [r["params"]["lambda_y"] for r in ly]
    ax.loglog(x, ys(ly, "sigma_l1_avg"), "o-", color="C0")
    ax.set(xlabel="λ_y", ylabel="mean ‖σ‖₁ [m]", title="‖σ‖₁ and c_prec over λ_y (Fig. 5.7)")
    ax2 = ax.twinx()
    ax2.semilogx(x, ys(ly, "c_prec"), "s--", color="C1")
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


def run_procedure(args) -> dict:
    """Thesis §5.2.4 step by step; returns the best record."""
    from deepc_ros.experiment.tuning import procedure

    ev, out = _prepare(args)
    best = procedure(ev, lambda_y=args.lambda_y, sigma_target=args.sigma_target,
                     lambda_g=args.lambda_g, hr_y=args.hr_y, r_values=args.r_values)  # fmt: skip
    plot_sweeps(out, best.pop("sweeps"), ev.budget)
    write_best(out, best)
    (out / "tune.json").write_text(json.dumps(
        {"best": best, "evaluations": ev.records}, indent=2, default=str) + "\n")  # fmt: skip
    return best


def open_storage(url: str, attempts: int = 6):
    """The Optuna RDB storage at `url`.

    Machines (or workers) that start at once race to create the schema; on PostgreSQL the
    loser's CREATE TABLE fails with a unique violation in the catalog. It retries: by then
    the tables exist and only need checking.
    """
    import time

    import optuna
    import sqlalchemy.exc

    for attempt in range(attempts):
        try:
            return optuna.storages.RDBStorage(url)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def _worker(config: dict, n_trials: int) -> None:
    """Trials of the shared study on the common storage. Ctrl-C ends the running trial as
    pruned at its next simulated second (the study stays clean for the other machines),
    then raises KeyboardInterrupt."""
    import optuna

    from deepc_ros.entry import deferred_sigint
    from deepc_ros.experiment.tuning import Interrupted, optuna_objective

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    args = argparse.Namespace(**config)
    ev, _ = _prepare(args)
    study = optuna.load_study(study_name=args.study, storage=open_storage(args.storage))
    objective = optuna_objective(ev, args.t_ini)
    with deferred_sigint() as stop:
        ev.stop = stop.is_set

        def stoppable(trial):
            if not stop.is_set():
                try:
                    return objective(trial)
                except Interrupted:
                    pass
            trial.study.stop()
            raise optuna.TrialPruned("interrupted")

        study.optimize(stoppable, n_trials=n_trials)
    if stop.is_set():
        raise KeyboardInterrupt


def _worker_process(config: dict, n_trials: int) -> None:
    """A spawned worker: it inherits deepc_tune's blocked SIGINT (deepc_ros.entry); Ctrl-C
    reaches the whole process group, and deepc_tune says "interrupted" once."""
    from deepc_ros.entry import INTERRUPTED, forward_sigint

    forward_sigint()
    try:
        _worker(config, n_trials)
    except KeyboardInterrupt:
        sys.exit(INTERRUPTED)


def _stable_trials(optuna, study: str, storage, attempts: int = 5) -> list:
    """The study's trials, read afresh until two reads 0.5 s apart agree (at most `attempts`)."""
    import time

    def key(trials):
        return [(t.number, t.state, t.values, sorted(t.system_attrs.items())) for t in trials]

    last = optuna.load_study(study_name=study, storage=storage).trials
    for _ in range(attempts):
        time.sleep(0.5)
        now = optuna.load_study(study_name=study, storage=storage).trials
        if key(now) == key(last):
            return now
        last = now
    return last


def run_optuna(args) -> dict:
    """K workers on one study; returns the best feasible trial as a record."""
    import multiprocessing as mp

    import optuna

    from deepc_ros.experiment.tuning import BUDGET_CONSTRAINT, best_trial

    ev, out = _prepare(args)  # collects once, before the workers start
    storage = args.storage or f"sqlite:///{(out / 'optuna.db').resolve()}"
    sampler = optuna.samplers.TPESampler(seed=args.seed)
    rdb = open_storage(storage)
    optuna.create_study(study_name=args.study, storage=rdb, sampler=sampler,
                        direction="minimize", load_if_exists=True)  # fmt: skip
    config = {**vars(args), "storage": storage, "quiet": True}
    if args.workers <= 1:
        _worker(config, args.trials)
    else:
        ctx = mp.get_context("spawn")
        procs = [ctx.Process(target=_worker_process, args=(config, args.trials))
                 for _ in range(args.workers)]  # fmt: skip
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        bad = [p.exitcode for p in procs if p.exitcode != 0]
        if bad:
            raise RuntimeError(f"{len(bad)} optuna worker(s) failed (exit codes {bad})")
    # one snapshot of the study (other machines may add trials while this one reports), read
    # until two reads agree: a shared study's last trial can be seen finished before all of
    # its attributes are (a loaded CI run reported a best that the study did not confirm)
    snapshot = _stable_trials(optuna, args.study, rdb)
    t = best_trial(snapshot)
    if t is None:
        raise RuntimeError("no optuna trial completed")
    params = t.user_attrs["params"]
    # the best trial may have run on another machine: its artifact path is that machine's,
    # so best.yaml names this machine's build of the same artifact (same data, same sizes)
    artifact = t.user_attrs.get("artifact")
    if artifact:
        artifact = str(ev.artifact(params["t_ini"], params["n"],
                                   t.user_attrs.get("hr_y", 2.5))[1])  # fmt: skip
    rec = {"params": params, "metrics": t.user_attrs["metrics"], "artifact": artifact,
           "trial": t.number, "trial_artifact": t.user_attrs.get("artifact")}  # fmt: skip
    write_best(out, rec)
    trials = [{"number": x.number, "value": x.value, "params": x.params,
               "pid": x.user_attrs.get("pid"),
               "budget_margin_s": x.constraints.get(BUDGET_CONSTRAINT)}  # <= 0: within budget
              for x in snapshot]  # fmt: skip
    (out / "tune.json").write_text(json.dumps({"best": rec, "trials": trials}, indent=2,
                                              default=str) + "\n")  # fmt: skip
    return rec


def main(argv=None) -> int:
    """Entry point: exit 1 with one line on a bad setting or a failed run."""
    args = make_parser().parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from deepc_ros.experiment.scenario import ScenarioError
    from deepc_ros.profiles import ProfileError

    try:
        if args.mode == "optuna" and (args.trials < 1 or args.workers < 1):
            raise ScenarioError("--trials and --workers must be >= 1")
        rec = run_procedure(args) if args.mode == "procedure" else run_optuna(args)
    except ImportError as exc:
        print(f"{PROG}: {exc} (pip install optuna==5.1.0)", file=sys.stderr)
        return 1
    except (ScenarioError, ProfileError, RuntimeError, OSError) as exc:
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    m = rec["metrics"]
    print(
        f"{PROG}: best c_prec {m.get('c_prec', math.nan):.4f} m, t_solve_avg "
        f"{m.get('t_solve_avg', math.nan) * 1e3:.1f} ms -> {Path(args.out) / 'best.yaml'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

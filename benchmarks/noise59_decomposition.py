"""Where (5.9) noise breaks the loop: the data, or the measurement while tracking?

    python benchmarks/noise59_decomposition.py --tracking {noisy,true,kf} [suite.py options]

Runs benchmarks/suite.py unchanged except for what the controller measures while tracking:
- noisy: the suite itself (the (5.9) measurement in collection and tracking);
- true:  the noise-free shovel point and joint angles while tracking (collection stays noisy),
         so the result shows what the noisy *data* alone cost;
- kf:    the noisy measurement through a steady-state Kalman filter on an ARX(2, 3) model
         identified from the artifact's Hankel columns (core.baselines.ARXModel; no plant
         model), measurement noise from (5.9) at the data's mean output, process noise the
         ARX residual x --kf-q.
An experiment, not a product path: it swaps M545Sim.step and ControlLoop._decide in this
process only (the suite's workers are forked from it) and prints the filter's error beside
the table. Results: docs/results/2026-12-22-suite.md, "Noise (5.9)".
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import suite  # noqa: E402

NA, NB = 2, 3  # ARX orders: outputs, inputs (the actuators' lag)
STATE: dict = {}


class ArxKalman:
    """Steady-state Kalman filter of the outputs on core.baselines.ARXModel (the ARX-MPC
    baseline's model, pairing 'same': y_k from y_{k-1..k-NA}, u_{k-1..k-NB}); state = the last
    NA true outputs, the inputs known."""

    def __init__(self, data, eta: float, q_scale: float):
        import scipy.linalg

        from deepc_ros.core.baselines import ARXModel

        model = ARXModel.identify(data, na=NA, nb=NB)
        self.b, self.c = model.B, model.b
        p = self.p = len(data.output_names)
        f = np.zeros((NA * p, NA * p))
        f[:p] = np.hstack(list(model.A))
        f[p:, :-p] = np.eye((NA - 1) * p)
        h = np.eye(p, NA * p)
        mean_y = np.abs(data.Yp).reshape(data.t_ini, p, -1).mean(axis=(0, 2))
        r = np.diag((eta * mean_y) ** 2)  # (5.9): eta * |y|, a sign flip each sample
        q = np.zeros_like(f)
        q[:p, :p] = (q_scale * model.rmse**2 + 1e-12) * np.eye(p)
        pp = scipy.linalg.solve_discrete_are(f.T, h.T, q, r)
        self.f, self.h = f, h
        self.k = pp @ h.T @ np.linalg.inv(h @ pp @ h.T + r)
        self.x = None

    def step(self, y, us):
        """`y` the measurement now, `us` the commands sent so far (newest last: u_{k-1})."""
        if self.x is None or len(us) < NB:
            self.x = np.tile(y, NA)
            return y
        x = self.f @ self.x
        x[: self.p] += self.c + sum(self.b[i] @ us[-1 - i] for i in range(NB))
        self.x = x + self.k @ (y - self.h @ x)
        return self.x[: self.p].copy()


def install(tracking: str, q_scale: float) -> None:
    """Swap what the controller measures while tracking (module docstring)."""
    from deepc_ros.core import control_loop
    from deepc_ros.experiment import chain, closed_loop
    from deepc_ros.sim import m545

    step, decide, run = m545.M545Sim.step, control_loop.ControlLoop._decide, closed_loop.run

    def tracked_run(sc, data, values, **kw):
        STATE.update(tracking=True, errors=[])
        STATE["kf"] = ArxKalman(data, sc.noise, q_scale) if tracking == "kf" else None
        try:
            return run(sc, data, values, **kw)
        finally:
            STATE["tracking"] = False
            if STATE["errors"]:
                e = np.array(STATE["errors"])
                rms = np.sqrt((e**2).mean(axis=0)).round(4)
                print(f"seed {sc.seed}: rms error of the point x, z: measured {rms[0]}, "
                      f"filtered {rms[1]}", file=sys.stderr)  # fmt: skip

    def sim_step(self, u):
        meas = step(self, u)
        STATE["true"] = meas.true_shovel_xz.copy()
        if STATE.get("tracking") and tracking == "true":
            true_q = meas.true_joint_positions.copy()
            meas = dataclasses.replace(meas, shovel_xz=meas.true_shovel_xz.copy(),
                                       joint_positions=true_q)  # fmt: skip
        return meas

    def filtered_decide(self, y, age, r, joints=None):
        kf = STATE.get("kf") if STATE.get("tracking") else None
        if kf is not None and age is not None:
            y = np.asarray(y, dtype=float).reshape(-1)
            if y.shape == (self.cfg.p,) and np.all(np.isfinite(y)):
                if not self._y:
                    kf.x = None  # the loop restarted its history
                raw, y = y, kf.step(y, list(self._u))
                STATE["errors"].append((raw - STATE["true"], y - STATE["true"]))
        return decide(self, y, age, r, joints)

    m545.M545Sim.step = sim_step
    control_loop.ControlLoop._decide = filtered_decide
    chain.closed_loop.run = tracked_run


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], add_help=False)
    p.add_argument("--tracking", choices=("noisy", "true", "kf"), default="noisy")
    p.add_argument("--kf-q", type=float, default=1.0, help="process noise x ARX residuals")
    args, rest = p.parse_known_args()
    if "-h" in rest or "--help" in rest:
        p.print_help()
    multiprocessing.set_start_method("fork", force=True)  # the workers inherit the swap
    if args.tracking != "noisy":
        install(args.tracking, args.kf_q)
    return suite.main(rest)


if __name__ == "__main__":
    sys.exit(main())

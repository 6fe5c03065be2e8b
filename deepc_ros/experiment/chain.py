"""The whole chain of one scenario without ROS: collect -> build -> closed loop (+ baselines).

What `deepc_demo`, `deepc_tune` and the scenario suite run. The controller's parameter values
are passed in (deepc_ros.profiles.controller_values reads a profile with ROS's parser); the
artifact is built from the collected `Series` exactly as build_hankel builds it from a bag.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from deepc_ros.core import baselines
from deepc_ros.core.artifact import (
    COVERAGE_STOP,
    DEFAULT_AUTO_WINDOWS,
    BuildConfig,
    BuildError,
    build_result,
    coverage_for,
)
from deepc_ros.core.hankel import HankelData
from deepc_ros.experiment import closed_loop
from deepc_ros.experiment.collect import collect
from deepc_ros.experiment.scenario import (
    ENCODER_SMOOTH_OUTPUTS_HZ,
    NOISY_SMOOTH_OUTPUTS_HZ,
    Scenario,
    ScenarioError,
    validate,
)


def read_bags(paths) -> tuple[list, list]:
    """(series per bag, source names) of recorded bags, for `run_scenario(bags=...)`."""
    from deepc_ros.bagio import BagError
    from deepc_ros.bagio import read_bags as read

    try:
        return read(paths), [str(p) for p in paths]
    except BagError as exc:
        raise ScenarioError(str(exc)) from None


def build_settings(sc: Scenario, values: dict) -> dict:
    """Keyword arguments of the artifact build for this scenario and controller.

    T_ini and N are the controller's when its profile sets them, else the builder's defaults;
    the windows are chosen for the reference; noisy sensors get the output smoothing.
    """
    out = {
        "inputs": sc.joints,
        "outputs": ("x", "z"),
        "reference": sc.reference(),
        "auto_windows": DEFAULT_AUTO_WINDOWS,
        "smooth_outputs_hz": (
            NOISY_SMOOTH_OUTPUTS_HZ
            if sc.noise > 0
            else ENCODER_SMOOTH_OUTPUTS_HZ
            if sc.encoders
            else None
        ),
    }
    if int(values.get("online.select") or 0):  # the controller picks its columns itself
        out.update(windows=(":",), auto_windows=None)
    default = builder_horizons()
    for key, d in zip(("t_ini", "n"), default, strict=True):
        out[key] = int(values.get(key) or 0) or d
    out.update(sc.build)
    return out


def builder_horizons() -> tuple[int, int]:
    """(T_ini, N) the artifact builder uses by default."""
    return BuildConfig.t_ini, BuildConfig.n


def build(sc: Scenario, series_list, sources, values: dict, out=None) -> HankelData:
    """The Hankel artifact of the scenario from recorded series (written to `out` if given)."""
    try:
        res = build_result(series_list, sources, BuildConfig(**build_settings(sc, values)))
    except BuildError as exc:
        raise ScenarioError(f"build_hankel: {exc}") from None
    if out is not None:
        res.write(out)
    return res.data


def run_scenario(
    sc: Scenario, values: dict, out_dir=None, *, compare: bool = False, bags=None, progress=None
):
    """collect (unless `bags` = read_bags(...) is given) -> build -> closed loop (+ baselines).

    `values`: every controller parameter. With `out_dir` the collection bag, the artifact and
    the closed-loop bags are written there. `progress(label, total)` -> callback(t) or None.
    Returns (HankelData, [RunResult, ...]), the DeePC run first.
    """
    validate(sc)
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    if bags is None:
        series, bag = collect(sc, None if out is None else out / "collect")
        bags = ([series], [str(bag) if bag else "simulation"])
    data = build(sc, bags[0], bags[1], values, None if out is None else out / "hankel.npz")
    verdict = coverage_for(data, sc.reference(), frozen=sc.frozen(tracking=True))
    # shovel space decides: in 4-DOF joint space also asks for the held posture (strict)
    if verdict is not None and verdict.shovel < COVERAGE_STOP:
        raise ScenarioError(f"the data cannot serve this reference: {verdict.warning()}")

    def step(label):
        return progress(label, sc.duration) if progress else None

    runs = [
        closed_loop.run(
            sc,
            data,
            values,
            bag_dir=None if out is None else out / "closed_loop",
            progress=step("DeePC"),
        )  # fmt: skip
    ]
    if compare:
        # the baselines' cost is (6.3)'s without g and sigma, whatever DeePC's problem
        base = {**values, "problem": "thesis", "online.columns": 0}
        tel, sho = sc.frozen(tracking=True)
        for label, factory, sub in (
            ("ARX-MPC", baselines.arx_mpc_factory(), "closed_loop_arx"),
            ("PID", baselines.pid_factory(tel, sho), "closed_loop_pid"),
        ):
            runs.append(
                closed_loop.run(
                    replace(sc), data, base, name=label, solver_factory=factory,
                    bag_dir=None if out is None else out / sub, progress=step(label),
                )
            )  # fmt: skip
    return data, runs

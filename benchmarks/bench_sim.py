"""Speed of the pymunk M545 simulator against real time (one core, no ROS).

Prints, for 2-DOF and 4-DOF and a few physics substep counts, the CPU time per 0.05 s period
and the real-time factor on one core (simulated seconds per CPU second; target >= 100 for 4-DOF
at the default 10 substeps), and the wall-clock factor (lower when the machine is shared).
Usage: python benchmarks/bench_sim.py [--seconds S]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from deepc_ros.sim.m545 import M545Sim


def excitation(n: int, dt: float) -> np.ndarray:
    """Smooth commands within the consumers' range (+-0.3 rad/s, +-0.2 m/s)."""
    t = np.arange(n) * dt
    return np.stack(
        [
            0.3 * np.sin(2 * np.pi * t / 7.0),
            0.3 * np.sin(2 * np.pi * t / 5.0 + 1.0),
            0.2 * np.sin(2 * np.pi * t / 6.0 + 2.0),
            0.3 * np.sin(2 * np.pi * t / 4.0 + 3.0),
        ],
        axis=1,
    )


def measure(dof: int, substeps: int, seconds: float, repeats: int = 3) -> tuple[float, float]:
    """Best-of-`repeats` (CPU, wall) time per period [s]."""
    sim = M545Sim({"dof": dof, "substeps": substeps, "noise_eta": 0.01})
    cmds = excitation(int(round(seconds / sim.dt)), sim.dt)
    cpu = wall = float("inf")
    for _ in range(repeats):
        sim.reset()
        c0, w0 = time.process_time(), time.perf_counter()
        for cmd in cmds:
            sim.step(cmd)
        cpu = min(cpu, (time.process_time() - c0) / len(cmds))
        wall = min(wall, (time.perf_counter() - w0) / len(cmds))
    return cpu, wall


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated s per run")
    args = parser.parse_args(argv)
    print(f"M545Sim speed, {args.seconds:g} s simulated per run, best of 3")
    head = f"{'mode':>6} {'substeps':>9} {'CPU ms/period':>14} {'x real time (CPU)':>18}"
    print(head + f" {'x real time (wall)':>19}")
    for dof in (2, 4):
        for substeps in (5, 10, 20):
            cpu, wall = measure(dof, substeps, args.seconds)
            default = "  (default)" if substeps == 10 else ""
            print(
                f"{dof:>4}-D {substeps:>9d} {1e3 * cpu:>14.3f} {0.05 / cpu:>18.0f}"
                f" {0.05 / wall:>19.0f}{default}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The chain as `ros2 run` starts it, for bench_realtime.py and soak.py (no pass/fail).

m545_sim (free running at real_time_factor 1: wall time), deepc_controller (use_sim_time,
a params file) and optionally data_collector, each a process of its own in a ROS domain of
its own, with the environment ``ros2 run`` gives them (no OPENBLAS_NUM_THREADS); a monitor
node in this process records the controller's commands and its per-tick /diagnostics
(``steady_s``: when the command went out on the system-wide monotonic clock, so gaps are the
controller's own, not the monitor's); RSS and CPU time of each process from /proc.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: ROS domains of the benchmarks' process chains: apart from the test suite's (test/conftest.py),
#: so a benchmark and `make test` on one machine never see each other's topics.
BENCH_DOMAINS = range(201, 233)

#: The artifacts of the profiles (build_hankel on the sample bags): the whole recording, as the
#: README's deploy builds it (the profiles pick their columns at every rebuild).
ARTIFACTS = {
    2: ["bags/m545_2dof"],
    4: ["bags/m545_4dof", "--inputs", "boom,dipper,telescope,shovel"],
}
BUILD = ["--window", ":", "--t-ini", "10", "--n", "20", "--ref-center", "5.5", "0.5",
         "--ref-radius", "0.5", "--no-progress"]  # fmt: skip


def commit() -> str:
    """The checked-out commit (with '+' when the tree has changes)."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                             capture_output=True, check=True).stdout.strip()  # fmt: skip
        status = ["git", "status", "--porcelain", "--untracked-files=no"]
        dirty = subprocess.run(status, cwd=ROOT, text=True, capture_output=True).stdout.strip()
        return rev + ("+" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def build_artifact(dof: int, out: Path) -> Path:
    """The dof's artifact (built once)."""
    if not out.exists():
        cmd = [str(BIN / "build_hankel"), *ARTIFACTS[dof], *BUILD, "--out", str(out)]
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    return out


def ros2_run_env(domain: int) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}  # fmt: skip
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")  # fmt: skip
    return env


def rss_mb(pid: int) -> float:
    """Resident set size of a process [MB]."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process [s]."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Chain:
    """The processes of one run; `stop` sends SIGINT and collects their output."""

    def __init__(self, out: Path, domain: int, params_file: Path, artifact: Path, dof: int, *,
                 collector: bool = True, controller_args=()):  # fmt: skip
        out.mkdir(parents=True, exist_ok=True)
        self.out, self.env = out, ros2_run_env(domain)
        self.procs: dict[str, subprocess.Popen] = {}
        self._start("m545_sim", ["-p", f"dof:={dof}", "-p", "real_time_factor:=1.0"])
        self._start("deepc_controller", [
            "--params-file", str(params_file), "-p", f"hankel_file:={artifact}",
            "-p", "autostart:=true", "-p", "use_sim_time:=true", *controller_args])  # fmt: skip
        if collector:
            self._start("data_collector", ["-p", f"output:={out / 'bag'}",
                                           "-p", "use_sim_time:=true"])  # fmt: skip

    def _start(self, name: str, args) -> None:
        log = (self.out / f"{name}.log").open("w")
        self.procs[name] = subprocess.Popen(
            [str(BIN / name), "--ros-args", *args], stdout=log, stderr=subprocess.STDOUT,
            cwd=self.out, env=self.env,
        )  # fmt: skip

    def pids(self) -> dict[str, int]:
        return {name: p.pid for name, p in self.procs.items()}

    def alive(self) -> bool:
        return all(p.poll() is None for p in self.procs.values())

    def log(self, name: str) -> str:
        return (self.out / f"{name}.log").read_text()

    def stop(self) -> dict[str, int]:
        """SIGINT to the controller first (its zero command), then the others."""
        codes = {}
        for name in ("deepc_controller", "data_collector", "m545_sim"):
            p = self.procs.get(name)
            if p is None:
                continue
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            try:
                codes[name] = p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        return codes


def busy_loop() -> subprocess.Popen:
    """Another program that takes one core."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


@dataclass
class Ticks:
    """The controller's per-tick /diagnostics values, as arrays."""

    steady: list = field(default_factory=list)
    sim_t: list = field(default_factory=list)
    tick_ms: list = field(default_factory=list)
    solve_ms: list = field(default_factory=list)
    budget_ms: list = field(default_factory=list)
    mode: list = field(default_factory=list)
    status: list = field(default_factory=list)
    level: list = field(default_factory=list)
    error_m: list = field(default_factory=list)
    message: list = field(default_factory=list)

    def since(self, t0: float) -> Ticks:
        """The ticks from steady time t0 on."""
        k = int(np.searchsorted(np.asarray(self.steady), t0))
        return Ticks(**{name: getattr(self, name)[k:] for name in self.__dataclass_fields__})


def _float(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


class Monitor:
    """A node in the chain's domain that records the controller's ticks and commands."""

    def __init__(self, domain: int, status_name: str = "/deepc_controller: DeePC loop"):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("bench_monitor", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.ticks = Ticks()
        self.commands: list[float] = []  # arrival, monotonic
        self.status_name = status_name
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 100)
        self.node.create_subscription(
            JointState, "/joint_velocity_commands", self._on_command, 100
        )

    def _on_command(self, msg) -> None:
        self.commands.append(time.monotonic())

    def _on_diag(self, msg) -> None:
        for s in msg.status:
            if s.name != self.status_name:
                continue
            v = {kv.key: kv.value for kv in s.values}
            if "steady_s" not in v:
                continue  # a state report, not a tick
            t = self.ticks
            t.steady.append(_float(v["steady_s"]))
            t.sim_t.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
            t.tick_ms.append(_float(v.get("tick_ms")))
            t.solve_ms.append(_float(v.get("solve_time_ms")))
            t.budget_ms.append(_float(v.get("budget_ms")))
            t.mode.append(v.get("mode", ""))
            t.status.append(v.get("solver_status", ""))
            t.level.append(s.level[0] if isinstance(s.level, bytes) else int(s.level))
            t.error_m.append(_float(v.get("tracking_error_m")))
            t.message.append(s.message)

    def spin_for(self, seconds: float, every: float | None = None, callback=None) -> None:
        end = time.monotonic() + seconds
        next_call = time.monotonic() + (every or 0.0)
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)
            if callback is not None and time.monotonic() >= next_call:
                callback()
                next_call += every

    def wait_ticking(self, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while len(self.ticks.steady) < 20:
            if time.monotonic() > end:
                raise RuntimeError("the controller did not tick")
            self.ex.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        import rclpy

        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def tick_stats(t: Ticks, lead_in_sim: float = 5.0) -> dict:
    """Rate, gaps, plans, levels and tracking of a stretch of ticks."""
    steady = np.asarray(t.steady)
    gaps = np.diff(steady) * 1e3
    modes = np.asarray(t.mode)
    solving = modes != "filling"
    first = int(np.argmax(solving)) if solving.any() else len(modes)
    after = modes[first:]
    level = np.asarray(t.level)
    err = np.asarray(t.error_m)
    sim_t = np.asarray(t.sim_t)
    tracked = err[(sim_t >= sim_t[0] + lead_in_sim) & np.isfinite(err)] if len(sim_t) else err
    span = steady[-1] - steady[0] if len(steady) > 1 else float("nan")
    return {
        "ticks": len(steady),
        "rate_hz": (len(steady) - 1) / span if span > 0 else float("nan"),
        "gap_p50_ms": float(np.percentile(gaps, 50)) if gaps.size else float("nan"),
        "gap_p99_ms": float(np.percentile(gaps, 99)) if gaps.size else float("nan"),
        "gap_max_ms": float(gaps.max()) if gaps.size else float("nan"),
        "gaps_over_55ms": int(np.sum(gaps > 55.0)),
        "no_fresh_plan": int(np.sum(after != "deepc")),
        "time_limit": int(np.sum(np.asarray(t.status[first:]) == "time_limit")),
        "stopped": int(np.sum(after == "stopped")),
        "guard_trips": int(sum("max_tracking_error" in m for m in t.message)),
        "warn_share": float(np.mean(level[first:] == 1)) if len(after) else float("nan"),
        "errors": int(np.sum(level[first:] == 2)),
        "tick_p50_ms": _pct(t.tick_ms, 50),
        "tick_p99_ms": _pct(t.tick_ms, 99),
        "tick_max_ms": float(np.nanmax(t.tick_ms)) if len(t.tick_ms) else float("nan"),
        "solve_p50_ms": _pct(t.solve_ms, 50),
        "solve_p99_ms": _pct(t.solve_ms, 99),
        "budget_p50_ms": _pct(t.budget_ms, 50),
        "error_mean_m": float(np.mean(tracked)) if tracked.size else float("nan"),
        "error_max_m": float(np.max(tracked)) if tracked.size else float("nan"),
        "sim_rtf": float((sim_t[-1] - sim_t[0]) / span) if span > 0 else float("nan"),
    }


def _pct(values, q) -> float:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else float("nan")

"""A stop request reaches the process while a solver that takes SIGINT for itself solves.

OSQP installs its own SIGINT handler for the length of every solve and keeps a SIGINT that
arrives then. The executables therefore block their stop signals before any thread starts
(deepc_ros.entry) and take them with sigwait: deepc_controller through StopSignals (a final
zero command), the command-line tools as KeyboardInterrupt (one line, exit code 130). The
children below do what the entry points do, then solve OSQP problems back to back (~all of
their time inside a solve) until they are stopped.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import osqp
import pytest

from deepc_ros import entry
from deepc_ros.core.solvers.osqp_backend import osqp_solve

BIN = os.path.dirname(sys.executable)
BAG_2DOF = Path(__file__).resolve().parents[1] / "bags" / "m545_2dof"

#: An OSQP problem that takes ~10 ms per solve, then "ready": the children solve it back to back.
SOLVER = r"""
import time, numpy as np, osqp, scipy.sparse as sp
rng = np.random.default_rng(0)
n = 300
M = rng.standard_normal((n, n))
P, A = sp.csc_matrix(M @ M.T + np.eye(n)), sp.eye(n, format="csc")
solver = osqp.OSQP()
solver.setup(P, rng.standard_normal(n), A, -np.ones(n), np.ones(n), verbose=False,
             eps_abs=1e-12, eps_rel=1e-12, max_iter=100000, polishing=False)
print("ready", flush=True)
end = time.monotonic() + 30
"""

NODE_CHILD = (
    r"""
import signal, sys, time
from deepc_ros import entry
signal.pthread_sigmask(signal.SIG_BLOCK, entry.STOP_SIGNALS)  # as entry.deepc_controller
import numpy as np, osqp, scipy.sparse as sp
from deepc_ros.nodes.common import StopSignals
stop = StopSignals()
"""
    + SOLVER
    + r"""solves = 0
while not stop and time.monotonic() < end:
    solver.solve(raise_error=False)
    solves += 1
print(f"stopped by {stop.received} after {solves} solves" if stop else "not stopped", flush=True)
"""
)

#: A tool's main() run by the tools' entry wrapper (entry._run_tool), as the console scripts do.
TOOL_CHILD = (
    r"""
import sys
from deepc_ros import entry
sys.modules["solving_tool"] = type(sys)("solving_tool")
def main():
"""
    + "".join(f"    {line}\n" for line in SOLVER.strip().splitlines())
    + r"""
    while time.monotonic() < end:
        solver.solve(raise_error=False)
    print("not interrupted", flush=True)
    return 0
sys.modules["solving_tool"].main = main
sys.exit(entry._run_tool("solving_tool", "solving_tool"))
"""
)


def _sigint(disposition):
    """preexec_fn: the child starts with SIGINT `disposition` (inherited ones vary: a script's
    `cmd &` and some CI runners pass it ignored)."""
    return lambda: signal.signal(signal.SIGINT, disposition)


def signal_when_ready(
    cmd, sig, ready="ready", delay=1.0, inherited=signal.SIG_DFL
) -> subprocess.Popen:
    """Start `cmd` with SIGINT `inherited`, send `sig` `delay` s after it printed the line
    `ready` (None: after its start); the finished process (stdout, stderr, returncode set)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}  # BLAS threads exist, as under ros2 run
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, preexec_fn=_sigint(inherited))  # fmt: skip
    try:
        while ready and (line := proc.stdout.readline()) and ready not in line:
            pass
        assert not ready or line, proc.communicate(timeout=20)
        time.sleep(delay)
        proc.send_signal(sig)
        proc.out, proc.err = proc.communicate(timeout=20)
        return proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


INHERITED = pytest.mark.parametrize("inherited", [signal.SIG_DFL, signal.SIG_IGN],
                                    ids=["sigint-default", "sigint-ignored"])  # fmt: skip


@INHERITED
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_stop_signal_during_osqp_solves_is_not_lost(sig, inherited):
    proc = signal_when_ready([sys.executable, "-c", NODE_CHILD], sig, inherited=inherited)
    assert proc.out.startswith(f"stopped by {int(sig)}"), (proc.out, proc.err)


@INHERITED
def test_ctrl_c_during_osqp_solves_interrupts_a_tool(inherited):
    cmd = [sys.executable, "-c", TOOL_CHILD]
    proc = signal_when_ready(cmd, signal.SIGINT, inherited=inherited)
    assert proc.returncode == entry.INTERRUPTED, (proc.out, proc.err[-500:])
    assert proc.err == "solving_tool: interrupted\n" and "not interrupted" not in proc.out


@pytest.mark.parametrize("delay", [0.5, 2.0])  # in its data collection / in its closed loop
def test_ctrl_c_stops_deepc_demo_with_one_line(tmp_path, delay):
    """The real executable; its interrupted output directory is replaced by the next run."""
    out = tmp_path / "d"
    demo = [os.path.join(BIN, "deepc_demo"), "--out", str(out)]
    proc = signal_when_ready(demo, signal.SIGINT, ready=None, delay=delay)
    assert proc.returncode == entry.INTERRUPTED, proc.err[-800:]
    assert proc.err.replace("\r", "\n").strip().splitlines()[-1] == "deepc_demo: interrupted"
    assert "Traceback" not in proc.err and not (out / "metrics.json").exists()
    again = subprocess.run([*demo, "--duration", "1"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and (out / "metrics.json").exists(), again.stderr[-800:]


@pytest.mark.slow
def test_ctrl_c_stops_deepc_tune_and_its_workers_with_one_line(tmp_path):
    """Ctrl-C reaches deepc_tune's whole process group (its two spawned workers too): one
    line, exit 130, the running trials pruned, none failed or left running."""
    import optuna

    out = tmp_path / "o"
    cmd = [os.path.join(BIN, "deepc_tune"), "optuna", "--bag", str(BAG_2DOF), "--duration", "5",
           "--out", str(out), "--workers", "2", "--trials", "1000", "--t-ini", "10"]  # fmt: skip
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True,
                            preexec_fn=_sigint(signal.SIG_IGN))  # fmt: skip
    try:
        time.sleep(8.0)  # the workers are in their trials
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGABRT)  # every process's stacks (faulthandler)
        _, err = proc.communicate(timeout=30)
        pytest.fail(f"deepc_tune did not stop within 60 s of Ctrl-C:\n{err[-6000:]}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == entry.INTERRUPTED, err[-800:]
    assert err.strip().splitlines()[-1] == "deepc_tune: interrupted" and "Traceback" not in err
    study = optuna.load_study(study_name="deepc_tune", storage=f"sqlite:///{out / 'optuna.db'}")
    states = [t.state.name for t in study.trials]
    assert "FAIL" not in states and states.count("PRUNED") >= 1, states


def test_osqp_solve_hands_a_kept_sigint_to_the_process():
    """Library callers without the entry points: a SIGINT OSQP kept becomes theirs again."""
    kept = SimpleNamespace(info=SimpleNamespace(status_val=osqp.SolverStatus.OSQP_SIGINT))
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # may be inherited ignored
    try:
        with pytest.raises(KeyboardInterrupt):
            osqp_solve(SimpleNamespace(solve=lambda raise_error: kept))
    finally:
        signal.signal(signal.SIGINT, before)

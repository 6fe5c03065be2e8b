"""A stop request reaches the controller while a solver that takes SIGINT for itself solves.

OSQP installs its own SIGINT handler for the length of every solve and keeps a SIGINT that
arrives then; the deepc_controller executable therefore blocks SIGINT and SIGTERM before any
thread starts (nodes.entry) and StopSignals takes them with sigwait. The child below does what
the executable does, then solves OSQP problems back to back (~all of its time inside a solve)
until StopSignals says stop.
"""

import os
import signal
import subprocess
import sys
import time

import pytest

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

CHILD = (
    r"""
import signal, sys, time
from deepc_ros.nodes import entry
if sys.argv[1] == "blocked":
    signal.pthread_sigmask(signal.SIG_BLOCK, entry.STOP_SIGNALS)  # as nodes.entry, before numpy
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


def signal_while_solving(args, sig, env=None) -> tuple[str, str]:
    """Start `python -c *args`, send `sig` a second after it is ready; its (stdout, stderr)."""
    proc = subprocess.Popen([sys.executable, "-c", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        time.sleep(1.0)  # a few dozen solves in
        proc.send_signal(sig)
        return proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_stop_signal_during_osqp_solves_is_not_lost(sig):
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}  # BLAS threads exist, as under ros2 run
    out, err = signal_while_solving([CHILD, "blocked"], sig, env)
    assert out.startswith(f"stopped by {int(sig)}"), (out, err)


CLI_CHILD = (
    r"""
import time, numpy as np, osqp, scipy.sparse as sp
from deepc_ros.core.solvers.osqp_backend import osqp_solve
"""
    + SOLVER
    + r"""while time.monotonic() < end:
    osqp_solve(solver)
print("not interrupted", flush=True)
"""
)


def test_ctrl_c_during_an_osqp_solve_interrupts_a_cli():
    """deepc_demo / deepc_tune / the suite: Python's default SIGINT handling
    (KeyboardInterrupt), which OSQP's own handler would otherwise take for itself."""
    out, err = signal_while_solving([CLI_CHILD], signal.SIGINT)
    assert "KeyboardInterrupt" in err and "not interrupted" not in out, (out, err[-500:])

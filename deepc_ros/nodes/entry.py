"""Console entry point of deepc_controller: SIGINT and SIGTERM blocked before anything starts.

OSQP replaces the process's SIGINT handler during every solve and keeps a SIGINT that
arrives then for itself, so a stop request could be lost while the controller solves (the
thesis profile on a busy machine solves most of each period). Blocked in the main thread
before numpy, BLAS and DDS start their threads, the two signals are blocked in every thread
of the process; no handler (OSQP's or Python's) ever runs for them, and
nodes.common.StopSignals takes them with sigwait instead. Only the standard library is
imported here, so that nothing can start a thread first.
"""

import importlib
import signal

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _run_blocked(module: str) -> int:
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    return importlib.import_module(module).main()


def deepc_controller() -> int:
    """`deepc_controller` (setup.py console script)."""
    return _run_blocked("deepc_ros.nodes.deepc_controller")

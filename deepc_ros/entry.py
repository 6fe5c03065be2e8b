"""Console entry points that must own the process's signals before anything starts a thread.

OSQP replaces the process's SIGINT handler during every solve and keeps a SIGINT that arrives
then for itself; raising it again afterwards (core.solvers.osqp_backend.osqp_solve) misses a
signal that lands after OSQP's last check in a solve (a CI run lost one that way). Blocked in
the main thread before numpy, BLAS and DDS start their threads, a signal is blocked in every
thread of the process, so no handler (OSQP's or Python's) ever runs for it and a thread takes
it with sigwait instead:

- deepc_controller blocks SIGINT and SIGTERM; nodes.common.StopSignals takes them (a final zero
  command, then shutdown).
- the command-line tools block SIGINT; `forward_sigint` hands each one to the main thread as
  Python's own KeyboardInterrupt, which the tool reports as one line and exit code 130.

Only the standard library is imported at module level, so that nothing can start a thread first.
"""

import contextlib
import importlib
import signal
import sys
import threading

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

#: The exit code of a tool stopped by SIGINT (128 + 2, as a shell reports it).
INTERRUPTED = 128 + signal.SIGINT

#: While set (deferred_sigint), a forwarded SIGINT sets this event instead of interrupting.
_deferred: threading.Event | None = None


def forward_sigint() -> bool:
    """If SIGINT is blocked in this thread (a tool's entry point, or a worker process that
    inherited the mask), start the thread that turns each one into KeyboardInterrupt in the
    main thread; it arrives when the running solve returns. Idempotent; False if not blocked.

    Call it from the main thread: an inherited "ignore" (a script's `tool &`, CI runners) is
    replaced by Python's KeyboardInterrupt handler, as the nodes stop on SIGINT then too."""
    if signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, []):
        return False
    if signal.getsignal(signal.SIGINT) in (signal.SIG_IGN, signal.SIG_DFL, None):
        signal.signal(signal.SIGINT, signal.default_int_handler)
    take_blocked((signal.SIGINT,), _forward, "sigint-forward")
    return True


def take_blocked(signals, on_signal, name: str) -> None:
    """Start (once per `name`) the daemon thread that takes the blocked `signals` with
    sigwait and calls `on_signal(signum)` for each."""

    def loop():
        while True:
            on_signal(signal.sigwait(set(signals)))

    if not any(t.name == name for t in threading.enumerate()):
        threading.Thread(target=loop, name=name, daemon=True).start()


def _forward(signum: int) -> None:
    import _thread

    event = _deferred
    if event is not None:
        event.set()
    else:
        _thread.interrupt_main(signum)


@contextlib.contextmanager
def deferred_sigint():
    """Within: SIGINT sets the yielded threading.Event instead of raising KeyboardInterrupt,
    for code that must stop where it chooses (Optuna's bookkeeping breaks when a
    KeyboardInterrupt lands inside it). Main thread only."""
    global _deferred
    event = threading.Event()
    if forward_sigint():
        previous, _deferred = _deferred, event
        try:
            yield event
        finally:
            _deferred = previous
    else:  # SIGINT not blocked (a library caller): a Python handler that only records it
        previous = signal.signal(signal.SIGINT, lambda signum, frame: event.set())
        try:
            yield event
        finally:
            signal.signal(signal.SIGINT, previous)


def _run_blocked(module: str) -> int:
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    return importlib.import_module(module).main()


def _run_tool(module: str, prog: str) -> int:
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    forward_sigint()
    try:
        return importlib.import_module(module).main()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return INTERRUPTED


def deepc_controller() -> int:
    """`deepc_controller` (setup.py console script)."""
    return _run_blocked("deepc_ros.nodes.deepc_controller")


def deepc_demo() -> int:
    """`deepc_demo` (setup.py console script)."""
    return _run_tool("deepc_ros.tools.demo", "deepc_demo")


def deepc_tune() -> int:
    """`deepc_tune` (setup.py console script)."""
    return _run_tool("deepc_ros.tools.tune", "deepc_tune")


def build_hankel() -> int:
    """`build_hankel` (setup.py console script)."""
    return _run_tool("deepc_ros.tools.build_hankel", "build_hankel")

"""Test-wide setup: keep DDS on this machine and give each test process its own domain."""

import itertools
import os

import pytest

# Must be set before any rclpy.init() (docs/design.md section 11).
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# A distinct domain per test process, so parallel runs (or a developer's running nodes)
# never see each other's topics. Domains 1..100 are valid for Fast DDS on Linux.
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
# Under pytest-xdist (make test) the workers inherit the controlling process's domain: each
# takes the next one of that range, so the workers of one run never share a domain.
if os.environ.get("PYTEST_XDIST_WORKER", "").startswith("gw"):
    _index = int(os.environ["PYTEST_XDIST_WORKER"][2:])
    os.environ["ROS_DOMAIN_ID"] = str(1 + (int(os.environ["ROS_DOMAIN_ID"]) - 1 + _index) % 100)
os.environ.setdefault("MPLBACKEND", "Agg")
# One BLAS thread: the problems are small, and a multi-threaded OpenBLAS on a shared 2-core
# machine is up to 20x slower (measured). Must happen before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


# Fast DDS's shared-memory transport (rmw_fastrtps always adds it under LOCALHOST) keeps an
# interprocess mutex per participant port in /dev/shm. A process killed with SIGKILL while it
# holds one leaves it locked, and the next participant that takes that port number in the same
# domain waits forever (a CI run hung this way for over an hour after the kill -9 tests). Tests
# that SIGKILL ROS processes therefore run in a domain of their own, used by nothing else.
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_PRIVATE = itertools.count()
# Domains: 1..100 test processes, 101..140 private, 141..200 test_executables, 201..232 the
# process benchmarks (benchmarks/process_chain.BENCH_DOMAINS), so a soak beside the suite
# never crosses a test.
PRIVATE_DOMAINS = range(101, 141)


@pytest.fixture
def private_domain() -> int:
    """A ROS domain that no other test of this run uses (never one of conftest's 1..100)."""
    k = _WORKER + _WORKERS * next(_PRIVATE)
    return PRIVATE_DOMAINS[k % len(PRIVATE_DOMAINS)]

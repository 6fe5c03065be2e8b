"""DeePC's solver back-ends, one class each behind one interface (``base.Backend``).

``deepc.DeePC`` chooses one from ``DeePCConfig.solver`` and ``problem``; the classes solve.
"""

from deepc_ros.core.solvers.base import (
    CERT_TOL,
    INACCURATE_TOL,
    PROBLEMS,
    Backend,
    Budget,
    Outcome,
    Problem,
)
from deepc_ros.core.solvers.dense import DenseBackend
from deepc_ros.core.solvers.osqp_backend import OSQPBackend
from deepc_ros.core.solvers.quadratic import QuadraticBackend

#: Back-ends by DeePCConfig.solver name.
BACKENDS = {b.name: b for b in (DenseBackend, QuadraticBackend, OSQPBackend)}
#: The exact back-end of each problem (DeePCConfig.solver = 'auto').
AUTO = {"thesis": "dense", "quadratic": "quadratic"}

__all__ = [
    "AUTO",
    "BACKENDS",
    "CERT_TOL",
    "INACCURATE_TOL",
    "PROBLEMS",
    "Backend",
    "Budget",
    "DenseBackend",
    "OSQPBackend",
    "Outcome",
    "Problem",
    "QuadraticBackend",
]

"""The quadratic problem's fast exact back-end: qp_quadratic's active-set method first.

With every penalty squared (``DeePCConfig.problem = 'quadratic'``) and lambda_g > 0 the
condensed problem is a strictly convex QP in g with only the input (and output) box, whose
active set changes by a few rows per step: ``qp_quadratic.QuadraticQP`` solves it on
precomputed factorizations, warm-started from the previous step's shifted active set, and
certifies its answer by a KKT check. When it does not end within its step cap, or the data
do not suit it (rank deficient), the interior point method of the dense back-end solves the
call (``info["quadratic"]``: the active-set method's status, or 'fell_back').

max_iter counts active-set steps plus, after a fallback, interior point iterations and face
solves of a call.
"""

from __future__ import annotations

import numpy as np

from deepc_ros.core.qp_quadratic import QuadraticQP
from deepc_ros.core.solvers.dense import DenseBackend


class QuadraticBackend(DenseBackend):
    """The dense back-end with qp_quadratic's active-set method in front (quadratic only)."""

    name = "quadratic"
    problems = ("quadratic",)
    fast_first = True

    def _fast(self, Z, re, P, lo, hi, qp, *blocks):
        if qp.na or not qp.rho_g > 0 or qp.use_g:
            return None  # not all-quadratic (lambda_g = 0): the interior point method only
        rf = P.shape[0]
        shift = np.arange(rf)  # receding horizon: row k inherits row k + 1's state
        for blk, width in blocks:
            shift[blk.start : blk.stop - width] += width
        try:
            return QuadraticQP(Z, re, P, lo, hi, qp.rho_g, w_shift=shift)
        except ValueError:
            return None  # data not fit for it (e.g. rank deficient): the IPM copes

"""The quadratic problem's fast exact back-end: qp_quadratic's active-set method first.

With every penalty squared (``DeePCConfig.problem = 'quadratic'``) and lambda_g > 0 the
condensed problem is a strictly convex QP in g with only the input (and output) box, whose
active set changes by a few rows per step: ``qp_quadratic.QuadraticQP`` solves it on
precomputed factorizations, warm-started from the previous step's shifted active set, and
certifies its answer by a KKT check. When it does not end within its step cap, or the data
or the call do not suit it, the interior point method of the dense back-end solves the call
(``info["quadratic"]``: the active-set method's status, or 'fell_back'); that method is built
on the first fallback, not with the back-end.

``extended`` gives the back-end of the same problem on data with appended columns (the
online data update) from this one's factorizations, ``rebuilt`` the one on other columns (the
online selection) without rebuilding what does not depend on them; both warm-started from a
given back-end.

max_iter counts active-set steps plus, after a fallback, interior point iterations and face
solves of a call.
"""

from __future__ import annotations

import copy

import numpy as np

from deepc_ros.core.qp_quadratic import QuadraticQP
from deepc_ros.core.solvers.base import Problem
from deepc_ros.core.solvers.dense import DenseBackend


class QuadraticBackend(DenseBackend):
    """The dense back-end with qp_quadratic's active-set method in front (quadratic only)."""

    name = "quadratic"
    problems = ("quadratic",)
    fast_first = True

    def _fast(self, var, refine_steps=None):
        a = var["qp_args"]
        if a["A"].shape[0] or not a["rho_g"] > 0 or a["lam_g"] > 0:
            return None  # not all-quadratic (lambda_g = 0): the interior point method only
        rf = a["P"].shape[0]
        shift = np.arange(rf)  # receding horizon: row k inherits row k + 1's state
        for blk, width in var["rows"]:
            shift[blk.start : blk.stop - width] += width
        try:
            return QuadraticQP(
                a["Z"], a["re"], a["P"], a["lo"], a["hi"], a["rho_g"], shift, refine_steps
            )
        except ValueError:
            return None  # data not fit for it: the IPM copes

    def extended(self, prob: Problem, warm: DenseBackend | None = None):
        """This back-end on `prob`, whose data are this one's plus appended columns, built
        from this one's factorizations (``QuadraticQP.extend``; the interior point fallback
        on first use); the active-set warm start taken from `warm` (a back-end of the same
        problem). None when that does not apply (then build the back-end from scratch)."""
        var = self.main
        fast = var["fast"]
        c0, d = self.prob.data.columns, prob.data
        if fast is None or not fast.extendable or self._variants is not None:
            return None
        if d.columns <= c0:
            return None
        Z = self._stack(d, var["eq_rows"], var["soft_rows"])
        if not np.array_equal(Z[:, :c0], var["qp_args"]["Z"]):
            return None  # not this back-end's columns plus more
        try:
            new_fast = fast.extend(Z[:, c0:])
        except ValueError:
            return None
        new = copy.copy(self)
        new.prob = prob
        args = dict(var["qp_args"], Z=Z)
        new.main = dict(var, qp=None, qp_args=args, fast=new_fast)
        new.reset()
        if warm is not None:
            new.take_warm_start(warm)
        return new

    def rebuilt(self, prob: Problem, warm: DenseBackend | None = None):
        """This back-end on `prob`, whose data have other columns of the same rows (the
        online selection): what does not depend on the columns is kept (problem, weights,
        variant layout, the linear map of the call data), the active-set solver is built on
        the new columns (with this one's refinement depth), the interior point fallback on
        first use; the warm start taken from `warm`. None when this back-end has no
        active-set solver (then build the back-end from scratch)."""
        var = self.main
        if var["fast"] is None or self._variants is not None:
            return None
        if "lin" not in var:  # the call data's linear map: columns do not enter it
            self._linear_map(var)
        Z = self._stack(prob.data, var["eq_rows"], var["soft_rows"])
        new = copy.copy(self)
        new.prob = prob
        new.main = dict(var, qp=None, qp_args=dict(var["qp_args"], Z=Z), fast=None)
        new.main["fast"] = new._fast(new.main, refine_steps=var["fast"].refine_steps)
        if new.main["fast"] is None:
            return None
        new.reset()
        if warm is not None:
            new.take_warm_start(warm)
        return new

    def take_warm_start(self, other: DenseBackend) -> None:
        """Continue from `other`'s active set (a back-end of the same problem on other
        columns: the bounded rows are the same)."""
        a, b = self.main["fast"], getattr(other, "main", {}).get("fast")
        if a is not None and b is not None and a._active.shape == b._active.shape:
            a._active = b._active.copy()

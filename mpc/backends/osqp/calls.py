"""The per-step calls of the OSQP backend into OSQP: :class:`OSQPCalls`."""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp

__all__ = ["OSQPCalls"]


class OSQPCalls:
    """The per-step OSQP calls: update numbers, warm start, solve.

    Set up goes through the public ``osqp.OSQP`` interface. The per-step calls
    go to the compiled solver object behind it (``OSQP._solver``, osqp 1.x)
    when it is there: the public wrappers do work in Python on every call
    (clipping bounds, caches for derivatives, building namespaces of the
    results) that the per-step path does not need. Bounds passed here must
    already lie within +-OSQP_INFTY. Without that object (another osqp
    version), the public methods are used.

    Parameters
    ----------
    solver : osqp.OSQP
        A set-up OSQP workspace.
    direct : bool
        Call the compiled solver object when it has the methods needed (False: always the public methods).

    Attributes
    ----------
    solver : osqp.OSQP
    direct : bool
        True when the calls go to the compiled solver object.
    """

    _NEEDED = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution")

    def __init__(self, solver: osqp.OSQP, direct: bool = True) -> None:
        self.solver = solver
        ext = getattr(solver, "_solver", None)
        self.direct = direct and ext is not None and all(hasattr(ext, n) for n in self._NEEDED)
        self._ext = ext if self.direct else None

    def update(self, l: np.ndarray, u: np.ndarray, Ax: np.ndarray, Px: np.ndarray | None) -> int:
        """New bounds and matrix values (same sparsity); nonzero: OSQP's error code."""
        if self._ext is None:
            if Px is None:
                self.solver.update(l=l, u=u, Ax=Ax)
            else:
                self.solver.update(l=l, u=u, Ax=Ax, Px=Px)
            return 0
        return self._ext.update_data_vec(None, l, u) or self._ext.update_data_mat(Px, None, Ax, None)

    def update_q(self, q: np.ndarray) -> int:
        """A new linear cost term; nonzero: OSQP's error code."""
        if self._ext is None:
            self.solver.update(q=q)
            return 0
        return self._ext.update_data_vec(q, None, None)

    def warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        """Primal and dual starting point of the next solve."""
        if self._ext is None:
            self.solver.warm_start(x=x, y=y)
        else:
            self._ext.warm_start(x, y)

    def solve(self) -> tuple[np.ndarray, np.ndarray, Any]:
        """Solve; primal x, dual y and OSQP's info (status_val, iter, obj_val, ...)."""
        if self._ext is None:
            res = self.solver.solve(raise_error=False)
            return res.x, res.y, res.info
        self._ext.solve()
        sol = self._ext.solution
        return sol.x, sol.y, self._ext.info

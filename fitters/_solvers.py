"""The solvers `fit` offers, by name.

Levenberg-Marquardt, Dogleg and Gauss-Newton are optimistix's own descents and searches
(`DampedNewtonDescent` or `DoglegDescent` or `NewtonDescent`, with `ClassicalTrustRegion`
or a unit `LearningRate`), exactly as optimistix composes them, driven through the
Hessian form of the least-squares problem: the Gauss-Newton Hessian JᵀJ (n x n), the
gradient Jᵀr and the cost of each trial point come from one compiled function
(`value_gram`), the same one the fit's start and analysis use; the step itself is a
Cholesky factorisation of an n x n matrix (`HessianForm.advance`, `fitters._hessian`,
compiled once per size and kept with the fit's other programs).  optimistix's own
least-squares form instead factorises the augmented (m + n) x n Jacobian by QR at every
step, which at image sizes (m in the millions) costs more than the Jacobian itself.

The price is the normal equations' squared condition number: the fit scales the columns
of J to unit norm first, which is what makes it harmless here.
"""

from __future__ import annotations

import dataclasses
import functools

from invlight import InvlightError

__all__ = ["LEAST_SQUARES", "MINIMISERS", "SOLVERS", "LeastSquares", "make_solver"]

SOLVERS = ("lm", "dogleg", "gn", "bfgs", "adam")
LEAST_SQUARES = ("lm", "dogleg", "gn")  # driven through the Hessian form
MINIMISERS = ("bfgs", "adam")  # minimise the cost as a scalar


@dataclasses.dataclass(frozen=True)
class LeastSquares:
    """A least-squares solver (one of LEAST_SQUARES) by its name and tolerances: what its
    compiled steps depend on (`key`, `fitters._programs`).  `form()` builds it, importing
    optimistix and lineax (0.3-0.4 s): only when its step has to be traced."""

    name: str
    rtol: float
    atol: float

    def key(self) -> str:
        return f"{self.name} {self.rtol!r} {self.atol!r}"

    def form(self):
        from ._hessian import hessian_form

        return hessian_form(self.name, self.rtol, self.atol)


# One object per configuration (the compiled steps are keyed by it), a bounded number.
@functools.lru_cache(maxsize=64)
def make_solver(name: str, rtol: float, atol: float, learning_rate: float = 1e-2):
    """The solver `name` (one of SOLVERS) with the given tolerances: a `LeastSquares`, or
    an optimistix minimiser."""
    if name in LEAST_SQUARES:
        return LeastSquares(name, rtol, atol)
    if name == "bfgs":
        import optimistix as optx

        return optx.BFGS(rtol, atol)
    if name == "adam":
        import optax  # only for this solver: a plain fit does not pay its import
        import optimistix as optx

        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol, atol)
    raise InvlightError(f"solver: unknown solver {name!r}; expected one of {', '.join(SOLVERS)}")

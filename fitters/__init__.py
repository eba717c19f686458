"""fitters: recover material and light parameters from images by nonlinear least squares."""

from ._fit import QUALITIES as QUALITIES
from ._fit import SOLVERS as SOLVERS
from ._fit import FitResult as FitResult
from ._fit import fit as fit
from ._fit import write_json as write_json
from ._report import write_report as write_report
from ._select import select_terms as select_terms

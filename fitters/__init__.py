"""fitters: recover material and light parameters from images by nonlinear least squares.

`fit` is the one entry point; `FitResult` what it returns.  The residual function, its
problem and the parameters are public too, for those who build on the same residual
(the benchmark's peers, model selection).
"""

from ._analysis import information_criteria as information_criteria
from ._fit import QUALITIES as QUALITIES
from ._fit import TOLERANCES as TOLERANCES
from ._fit import fit as fit
from ._many import SetError as SetError
from ._many import SetFit as SetFit
from ._many import completed as completed
from ._many import content_hash as content_hash
from ._many import exit_code as exit_code
from ._many import expand_inputs as expand_inputs
from ._many import fit_many as fit_many
from ._many import set_names as set_names
from ._many import summary_row as summary_row
from ._many import write_summary as write_summary
from ._params import COLOUR_FIELDS as COLOUR_FIELDS
from ._params import Parameter as Parameter
from ._params import free_parameters as free_parameters
from ._params import with_values as with_values
from ._problem import LOSSES as LOSSES
from ._problem import Problem as Problem
from ._problem import Residuals as Residuals
from ._problem import flat_residuals as flat_residuals
from ._problem import make_problem as make_problem
from ._programs import warm_up as warm_up
from ._report import write_report as write_report
from ._result import FitResult as FitResult
from ._result import Progress as Progress
from ._result import Stats as Stats
from ._result import Status as Status
from ._result import finite_json as finite_json
from ._result import write_json as write_json
from ._select import select_terms as select_terms
from ._solvers import SOLVERS as SOLVERS

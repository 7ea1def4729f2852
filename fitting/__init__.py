"""fitting: recover Phong materials (ra, rd, rs, h) from images rendered by diffphong.

`fit(targets, scenes, ...)` runs one jit-compiled optimistix least-squares solve over the
pixels that count, after computing every material-independent term once.
"""

import diffphong as _dp

from . import _fit
from ._fit import LOSSES as LOSSES, SOLVERS as SOLVERS

# A study's loop calls `fit`: each call is where the program budget is kept (diffphong.set_program_budget).
fit = _dp.bounded(_fit.fit)
from ._many import fit_many as fit_many
from ._model import MODELS as MODELS
from ._problem import FitError as FitError
from ._result import FitResult as FitResult

"""fitting: recover Phong materials (ra, rd, rs, h) from images rendered by diffphong.

`fit(targets, scenes, ...)` runs one jit-compiled optimistix least-squares solve over the
pixels that count, after computing every material-independent term once.
"""

from ._fit import LOSSES as LOSSES, SOLVERS as SOLVERS, fit as fit
from ._many import fit_many as fit_many
from ._model import MODELS as MODELS
from ._problem import FitError as FitError
from ._result import FitResult as FitResult

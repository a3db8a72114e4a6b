"""AUTO-07p as a second continuation engine for the averaged amplitude/phase equations.

The paper tracked its branches with AUTO-07p (Doedel et al., *AUTO-07p: Continuation and
bifurcation software for ordinary differential equations*, 2007; the manual is
``/usr/share/doc/auto-07p/auto.pdf.gz`` of the Debian package). This package runs the same
tool on an :class:`~analysis.averaging.AveragedSystem` and reads its answer into the
result types of :mod:`analysis.branches`, so that the native engine can be checked
against it point by point.

The package, one module per job:

* :mod:`~analysis.auto07p.codegen` — the Fortran equation file (``FUNC`` with analytic
  ``DFDU``/``DFDP``, ``STPNT``, ``PVLS``) and the constants file from an
  :class:`~analysis.averaging.AveragedSystem` (``IPS=1``: stationary solutions, so Hopf
  points are detected; ``ILP=1``, ``ISP=1``; ``MXBF=0``: no automatic branch switching;
  ``UZSTOP`` at the bounds and at zero amplitudes);
* :mod:`~analysis.auto07p.build` — finding AUTO and the compiler, compiling and linking
  the equation file against AUTO's objects, running it;
* :mod:`~analysis.auto07p.parse` — reading ``fort.7`` and ``fort.9``;
* :mod:`~analysis.auto07p.assembly` — joining the two runs of a start into a
  :class:`~analysis.branches.Branch` with its special points (and cutting closed loops
  and zero amplitudes);
* :mod:`~analysis.auto07p.engine` — :class:`AutoEngine`, the object that
  :func:`analysis.engine.continue_law` takes as ``engine=``.

The dependency order is ``settings ← codegen ← build``, ``settings ← parse``,
``codegen, parse ← assembly ← engine``; outside the package only
:mod:`analysis.arclength` (the problem and the start search) and
:mod:`analysis.branches` (the result types).
"""

from .assembly import ZERO_AMPLITUDE
from .build import DEFAULT_AUTO_DIR, auto07p_available, auto_directory, build, require_auto07p
from .codegen import AutoProblem, constants_file, equation_file, fortran_literal, resolve_parameter
from .engine import AutoEngine
from .parse import Diagnostics, DiagramRow, fortran_float, parse_diagnostics, parse_diagram
from .settings import ENGINE, Auto07pError, AutoSettings

__all__ = [
    "DEFAULT_AUTO_DIR", "ENGINE", "ZERO_AMPLITUDE", "Auto07pError", "AutoEngine", "AutoProblem", "AutoSettings",
    "Diagnostics", "DiagramRow", "auto07p_available", "auto_directory", "build", "constants_file", "equation_file",
    "fortran_float", "fortran_literal", "parse_diagnostics", "parse_diagram", "require_auto07p", "resolve_parameter",
]

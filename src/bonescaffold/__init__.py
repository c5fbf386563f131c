"""bonescaffold: patient-specific porous bone scaffolds from F-rep level sets.

Units are millimetres everywhere. Level sets are signed distances: negative inside.
"""

__version__ = "0.1.0"

from .runtime import prefer_openmp as _prefer_openmp

_prefer_openmp()  # before any parallel kernel runs (see bonescaffold.runtime)

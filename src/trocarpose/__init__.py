"""trocarpose: where are the trocars? 5-DoF trocar pose estimation and tracking.

Conventions used throughout the package:

* Camera frame: OpenCV (x right, y down, z forward).
* Units: millimetres for lengths, pixels for image coordinates, degrees in reports.
* Poses: ``R_m2c`` (3x3) and ``t_m2c`` (3,) map model points to the camera frame,
  ``x_c = R_m2c @ x_m + t_m2c``, exactly as in the BOP format.
* Trocar model frame: z is the symmetry axis pointing out of the eye, the origin is the
  entry point at the centre of the hub's base.
"""

__version__ = "0.1.0"

from .errors import TrocarposeError  # noqa: F401

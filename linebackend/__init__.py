"""linebackend: a factor-graph line SLAM backend.

Layers (an arrow never points back up):

``linebackend.geometry`` (pure numpy: Plücker lines, the orthonormal maps)
  -> ``linebackend.factors`` (GTSAM glue: the line reprojection factor, the line prior, keys)
  -> backend modules (``triangulation``, ``graph``, ``isam``, ``batch``, ``pipeline``, IO)
  -> ``linebackend.cli`` and ``linebackend.visualization`` (the only importer of ``rerun``).

Conventions used everywhere in the package:

* Camera poses are ``gtsam.Pose3`` **T_world_camera** (``world_T_camera``); GTSAM perturbs on
  the right, ``T * Exp(xi)``, tangent ``xi = [omega, v]`` (rotation first).
* Camera frame: x right, y down, z forward. Pixel origin: centre of the top-left pixel.
* Plücker lines: direction ``d`` and moment ``m = p x d`` (``p`` any point on the line).
* Quaternions in files are ``[qx, qy, qz, qw]``; ``gtsam.Rot3.Quaternion`` takes ``w`` first.
"""

from __future__ import annotations

from pathlib import Path

__version__ = "0.1.0"

# In an installed package ``factors/`` and ``datasets/`` live inside ``linebackend/`` (see the
# package-dir mapping in pyproject.toml). When this package is imported straight from a source
# checkout (``python -m pytest`` puts the repository root first on sys.path) they sit beside it,
# so let the import system look there as well.
_package_dir = Path(__file__).resolve().parent
if not (_package_dir / "factors").is_dir() and (_package_dir.parent / "factors").is_dir():
    __path__.append(str(_package_dir.parent))  # type: ignore[name-defined]  # noqa: F821

"""Generator of DeMR's built-in, licence-free quadruped body model (SMAL-compatible).

The official SMAL files cannot be shipped, so ``bodymodels/data/demr_quadruped.npz`` is made
by ``scripts/build_quadruped_model.py`` from procedural anatomy only (no third-party data):

1. :mod:`.skeleton` turns a set of anatomy parameters (:class:`~.skeleton.Anatomy`) into the
   35 SMALST joints, a set of implicit primitives (tapered elliptic capsules and ellipsoids)
   and named surface landmarks. Body frame: metres, +Y up, head toward +Z, animal's left +X;
   the root joint (pelvis) lies at ``x = z = 0`` and the paws stand on ``y = 0``.
2. :mod:`.families` describes each family (cat, dog, horse, cow) as a distribution over those
   parameters (dogs: a mixture of breed archetypes). A new family is one more
   :class:`~.families.Family` entry.
3. :mod:`.implicit` evaluates the smooth union of the primitives; :mod:`.meshing` meshes it
   once (half body, marching cubes, isotropic remeshing, mirrored: exactly left/right
   symmetric, watertight, manifold).
4. :mod:`.deform` maps that template onto any other anatomy by per-primitive local scaling
   (length along the bone, thickness across it) blended over the surface, then projects it
   onto the target's own implicit surface, so every body shares one topology.
5. :mod:`.skinning` (bone heat), :mod:`.shape_space` (PCA, joint regressor) and
   :mod:`.keypoints` (keypoint regressors) produce the remaining model arrays;
   :mod:`.build` writes the files and :mod:`.render` draws the pictures in ``docs/``.
6. :mod:`.frames` converts between the DeMR body frame and SMAL's native frame.

Only :mod:`.meshing` needs the optional build dependencies (scikit-image, gpytoolbox); they
are imported lazily, so the rest of the package imports with numpy and scipy alone.
"""

from bodymodels.quadruped_gen.frames import (
    DEMR_TO_SMAL,
    SMAL_TO_DEMR,
    demr_to_smal_points,
    demr_to_smal_root_rotation,
    smal_to_demr_points,
    smal_to_demr_root_rotation,
)
from bodymodels.quadruped_gen.skeleton import (
    JOINT_NAMES,
    PARENTS,
    Anatomy,
    BodyGeometry,
    build_geometry,
)

__all__ = [
    "Anatomy",
    "BodyGeometry",
    "DEMR_TO_SMAL",
    "JOINT_NAMES",
    "PARENTS",
    "SMAL_TO_DEMR",
    "build_geometry",
    "demr_to_smal_points",
    "demr_to_smal_root_rotation",
    "smal_to_demr_points",
    "smal_to_demr_root_rotation",
]

"""The build of DeMR's built-in human body model (``bodymodels/data/demr_human.npz``) from Anny.

The official SMPL files cannot be redistributed, so DeMR ships its own SMPL-format human,
derived reproducibly from the Anny body model (PyPI ``anny``, code Apache-2.0 © 2025 NAVER
Corp., MakeHuman/MPFB2 assets CC0-1.0). Only Anny's own ``anny`` topology and rig are used;
its ``smpl``/``smplx`` topologies are non-commercial downloads and are never touched.

What the build does, step by step (every step is deterministic for a given ``--seed``):

1. **Anny.** ``anny.Anny(skinning_method="lbs")``: default ``anny`` topology (13,718
   vertices, 27,420 triangles), 104-bone ``anny`` rig, 6 phenotypes (gender, age, muscle,
   weight, height, proportions). Its rest vertices and bone heads are affine in its
   (compact) blend-shape coefficients ``c``; phenotypes map to ``c`` non-linearly.
2. **Population.** ``c`` of ``--train-samples`` bodies drawn from Anny's population prior
   (``anny.shape_distribution.SimpleShapeDistribution``: morphological age uniform over
   0-90 years, so adults and children, WHO-calibrated height/weight given age, uniform
   gender), seeded with ``torch.manual_seed(seed)``.
3. **SMPL-24 rig.** Anny's 104 bones are merged onto SMPL's 24-joint tree (``BONE_GROUPS``);
   each SMPL joint's skinning weight is the sum of its bones' Anny weights, so posing the
   24 joints reproduces Anny's own skinning exactly whenever the bones of a group move
   together (fingers and toes stay at rest). A joint sits at the head of its group's first
   bone (``left_foot``: mean of the five toe-base heads; ``left_hand``: mean of the four
   finger knuckles).
4. **T-pose.** Anny's rest pose is an A-pose (arms ~48° down, elbows bent forward). Fixed
   local rotations at the shoulders, elbows and wrists, found on the mean body, bring the
   upper arms, forearms and hands along ±X; they are applied with the merged weights (Anny's
   skinning) to every body, so T-posed vertices and joints stay affine in ``c``.
5. **Frame.** Anny is Z-up facing −Y; DeMR/SMPL is Y-up facing +Z with the subject's left at
   +X: ``x' = Q x`` with ``Q`` the rotation taking (x, y, z) to (x, z, -y),
   then a translation putting the mean body's pelvis joint at the origin (the feet of every
   body stay near y = -0.85 m, as in Anny, where the ground is nearly shape-independent).
6. **Mesh.** The mouth-interior component (teeth/tongue cavity, invisible with the mouth
   closed) is dropped; the body surface and the two eyeballs are kept (each a closed
   manifold). Anny's mesh is exactly left/right symmetric, and it is decimated to SMPL's
   resolution (``--target-vertices``, 6,890) by mirror-symmetric half-edge collapses
   (shortest edge first, lengths in units of the square root of the local radius of
   curvature, so hands and face keep more vertices; link condition, no flipped triangles, no
   slivers). The model's vertices are thus a subset of Anny's (``extra_anny_vertex_index``),
   every attribute transfers exactly, and the mesh has an exact mirror map
   (``extra_mirror_vertices``).
7. **Shape space.** Exact PCA of the T-posed, decimated vertices over the training bodies
   (computed from the coefficient covariance, since vertices are affine in ``c``). The
   template is the mean body; the first ``--components`` directions, scaled by their standard
   deviations, form ``shapedirs``, so betas ~ N(0, I) (zero mean, unit variance, uncorrelated)
   over the prior. Signs: +beta makes the body taller (second moment of y).
8. **Joint regressor.** Anny's joints come from helper geometry, not from the surface, so
   one is fitted: for each SMPL joint, a ridge regression from the template vertices near it
   to Anny's joint, fitted on the population moments (equivalent to least squares over all
   training bodies and every direction of Anny's shape variation, not only the 16 kept),
   with the weights summing to 1 and reproducing the mean body's joint exactly. The support
   is the vertices within a radius of the joint (``JOINT_RADIUS`` times the smallest of
   ``RADIUS_SCALES`` that meets ``MAX_JOINT_ERROR`` on separate validation bodies) whose
   dominant skinning joint is within ``JOINT_HOPS`` edges of it in the tree; left joints are
   fitted and mirrored. Local support and the ridge keep it well conditioned (row norm
   ≤ ~2.6). Joints slide along near-cylindrical limbs with little trace on the nearby surface
   in Anny's shape space, which is why knees and hips need supports of ~0.3-0.4 m.
9. **Keypoints** for every human layout of ``bodymodels.layouts`` (see ``KEYPOINT_NOTES``):
   COCO-17 and the six foot points come from Anny's ``data/keypoints/coco.pth`` vertex
   regressor (re-fitted onto the decimated mesh by the same local regression, supports of
   5-15 cm); the other layouts combine those points, SMPL joints and the top-of-head vertex.

:func:`~bodymodels.human_gen.build.evaluate_file` (``--evaluate``) checks a built file
independently of the build's affine shortcuts: Anny's own
forward pass T-poses held-out bodies, which are mapped through the file's ``extra_anny_*``
arrays and fitted with its shape space (``tests/test_builtin_human.py`` runs it as a slow test).

The file is written with numpy only (``numpy.lib.format`` members in a zip with fixed
timestamps, i.e. a byte-reproducible ``.npz``) to a temp file, then ``os.replace``-d.

Modules: :mod:`.anny_source` (steps 1-2), :mod:`.rig` (3-5), :mod:`.decimate` (6),
:mod:`.shape_space` (7), :mod:`.regress` (8-9), :mod:`.build` (the pipeline, metrics,
writing, ``evaluate_file``), :mod:`.pictures` (``docs/human_*.png``). The command line is
``scripts/build_human_model.py``; it needs the ``build-models`` extra (``anny``).
"""

"""Anatomy parameters -> SMALST skeleton, implicit primitives and surface landmarks.

Body frame: metres, +Y up, head toward +Z, the animal's left is +X. The root joint (pelvis,
between the hip joints) lies at ``x = z = 0``; the paws stand on ``y = 0``.

Every length is a ratio of a few absolute sizes (body length, head length, ...), so a family
is fully described by distributions over :class:`Anatomy` fields (see :mod:`.families`).
Joint placement follows SMAL's use of its joints (StanfordExtra / Animal-Pose semantics):

- front leg: ``LLeg1`` shoulder joint, ``LLeg2`` elbow ("top" keypoint), ``LLeg3`` carpus
  ("front knee"), ``LFoot`` metacarpo-phalangeal joint (fetlock in ungulates);
- rear leg: ``LLegBack1`` hip joint, ``LLegBack2`` stifle ("top"), ``LLegBack3`` hock ("rear
  knee"), ``LFootBack`` metatarso-phalangeal joint;
- spine: ``root`` between the hip joints, ``pelvis0`` .. ``spine3`` along the back up to the
  withers (``spine3`` carries the neck and both front legs); ``Neck`` at the neck base,
  ``Head`` at the occiput, ``Mouth`` at the jaw hinge, ``LEar``/``REar`` at the ear bases;
  ``Tail1`` .. ``Tail7`` evenly spaced from the tail base, the tail tip beyond ``Tail7``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from bodymodels.skeletons import SMAL_JOINT_NAMES, SMAL_PARENTS

__all__ = [
    "JOINT_NAMES",
    "PARENTS",
    "JOINT_INDEX",
    "Anatomy",
    "Primitive",
    "BodyGeometry",
    "MESHING_EXAGGERATION",
    "build_geometry",
    "bone_segments",
]

JOINT_NAMES: tuple[str, ...] = SMAL_JOINT_NAMES
PARENTS: tuple[int, ...] = SMAL_PARENTS
JOINT_INDEX = {n: i for i, n in enumerate(JOINT_NAMES)}
if len(JOINT_NAMES) != 35 or len(PARENTS) != 35:
    raise RuntimeError("the SMALST tree must have 35 joints")


@dataclass(frozen=True)
class Anatomy:
    """Anatomy parameters of one body (ratios are dimensionless, angles in degrees).

    Attributes:
        body_length: metres, point of shoulder to point of buttock (overall size).
        leg_front: elbow height / body length (front leg length).
        rump: croup height / withers height (rear leg length relative to front).
        chest_depth: withers-to-sternum depth / body length.
        chest_width: chest width / chest depth.
        waist: flank depth / chest depth (tuck-up: < 1 slim waist, > 1 barrel belly).
        hip_width: hip width / chest width.
        neck_length: neck base to occiput / body length.
        neck_thickness: neck base depth / chest depth.
        neck_angle: elevation of the neck above horizontal.
        head_length: occiput to nose / body length (head size).
        head_angle: nose line below horizontal.
        head_width: cranium width / head length.
        muzzle: muzzle (stop to nose) / head length.
        muzzle_width: muzzle tip width / cranium width.
        ear_length: ear length / head length (ear size).
        ear_width: ear width at the base / ear length.
        ear_angle: ear carriage, +1 erect, 0 sideways (cattle), -1 hanging (floppy).
        leg_thickness: forearm radius / body length.
        paw_size: paw (hoof) radius / forearm radius.
        carpus_height: carpus height / elbow height.
        foot_height: front MCP (fetlock) joint height / elbow height.
        hock_height: hock height / hip-joint height.
        tail_length: tail base to tip / body length.
        tail_thickness: tail base radius / body length.
        tail_taper: tail tip radius / base radius (> 1 gives a tuft).
        tail_angle: initial tail direction above the backward horizontal.
        tail_curl: bend added at every tail joint (positive curls upward).
    """

    body_length: float = 0.65
    leg_front: float = 0.46
    rump: float = 1.0
    chest_depth: float = 0.42
    chest_width: float = 0.62
    waist: float = 0.72
    hip_width: float = 0.92
    neck_length: float = 0.34
    neck_thickness: float = 0.58
    neck_angle: float = 40.0
    head_length: float = 0.40
    head_angle: float = 12.0
    head_width: float = 0.42
    muzzle: float = 0.45
    muzzle_width: float = 0.55
    ear_length: float = 0.38
    ear_width: float = 0.62
    ear_angle: float = -0.6
    leg_thickness: float = 0.047
    paw_size: float = 1.0
    carpus_height: float = 0.34
    foot_height: float = 0.08
    hock_height: float = 0.32
    tail_length: float = 0.55
    tail_thickness: float = 0.032
    tail_taper: float = 0.40
    tail_angle: float = -25.0
    tail_curl: float = 4.0

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of the parameters, in declaration order."""
        return tuple(f.name for f in fields(cls))

    def as_vector(self) -> np.ndarray:
        """(P,) float64 parameter values in :meth:`field_names` order."""
        return np.array([getattr(self, n) for n in self.field_names()], dtype=np.float64)

    @classmethod
    def from_vector(cls, values: np.ndarray) -> Anatomy:
        """Inverse of :meth:`as_vector`."""
        names = cls.field_names()
        if len(values) != len(names):
            raise ValueError(f"expected {len(names)} anatomy values, got {len(values)}")
        return cls(**{n: float(v) for n, v in zip(names, values, strict=True)})


#: Multipliers applied to the body that is meshed once (the *meshing body*). Small parts are
#: enlarged so that a uniform-edge-length remesh spends more vertices on them; every real body
#: is a deformation of that mesh, so the real ears/tail/paws end up with denser vertices.
MESHING_EXAGGERATION = {
    "ear_size": 1.45,
    "ear_thickness": 2.4,
    "tail_radius": 1.7,
    "tail_length": 1.15,
    "paw": 1.3,
    "leg_radius": 1.15,
    "head": 1.12,
}


@dataclass
class Primitive:
    """A tapered elliptic capsule (``length > 0``) or an ellipsoid (``length == 0``).

    Local frame: origin ``p0``; ``u`` along the axis, ``s`` and ``n = u x s`` across it.
    Cross-section half-axes ``a`` (along ``s``) and ``b`` (along ``n``) vary linearly from
    ``(a0, b0)`` at ``p0`` to ``(a1, b1)`` at ``p0 + length u``; the ends are capped by
    half-ellipsoids of axial radius ``c0`` / ``c1``.

    Attributes:
        name: unique name (``"l"``/``"r"`` suffix for paired parts).
        group: which part it belongs to (``core``, ``leg_fl``, ``ear_l``, ``tail``, ...).
        k: smooth-union blend radius (metres) used when it joins its group.
    """

    name: str
    group: str
    p0: np.ndarray
    u: np.ndarray
    s: np.ndarray
    length: float
    a0: float
    b0: float
    a1: float
    b1: float
    c0: float
    c1: float
    k: float

    @property
    def n(self) -> np.ndarray:
        """Third frame axis ``u x s``."""
        return np.cross(self.u, self.s)

    @property
    def frame(self) -> np.ndarray:
        """(3,3) rotation with columns ``u, s, n``."""
        return np.stack([self.u, self.s, self.n], axis=1)

    @property
    def p1(self) -> np.ndarray:
        """Axis end point."""
        return self.p0 + self.length * self.u

    def mirrored(self, name: str, group: str) -> Primitive:
        """Mirror image through the ``x = 0`` plane (the left part -> the right part)."""
        m = np.array([-1.0, 1.0, 1.0])
        return replace(self, name=name, group=group, p0=self.p0 * m, u=self.u * m, s=-(self.s * m))


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _capsule(
    name: str,
    group: str,
    p0,
    p1,
    side,
    a0: float,
    b0: float,
    a1: float,
    b1: float,
    k: float,
    c0: float | None = None,
    c1: float | None = None,
) -> Primitive:
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    u = axis / length
    s = np.asarray(side, dtype=np.float64)
    s = _unit(s - s.dot(u) * u)
    return Primitive(
        name, group, p0, u, s, length, float(a0), float(b0), float(a1), float(b1),
        float(min(a0, b0) if c0 is None else c0), float(min(a1, b1) if c1 is None else c1),
        float(k),
    )  # fmt: skip


def _ellipsoid(
    name: str, group: str, center, u, side, ru: float, rs: float, rn: float, k: float
) -> Primitive:
    u = _unit(u)
    s = np.asarray(side, dtype=np.float64)
    s = _unit(s - s.dot(u) * u)
    return Primitive(name, group, np.asarray(center, dtype=np.float64), u, s, 0.0,
                     rs, rn, rs, rn, ru, ru, k)  # fmt: skip


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation matrix (radians)."""
    a = _unit(axis)
    kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


@dataclass
class BodyGeometry:
    """Everything derived from one :class:`Anatomy`.

    Attributes:
        anatomy: the parameters it was built from.
        joints: (35,3) rest joint positions, metres, body frame.
        primitives: implicit primitives, in a fixed order shared by every body.
        group_k: blend radius with which each non-core group joins the core.
        landmarks: named surface points (nose tip, chin, eyes, ear tips, withers, throat,
            tail tip, paw centres), used to pick keypoint vertices.
        bone_ends: joint index -> end points of its bone(s) (children or leaf end points).
    """

    anatomy: Anatomy
    joints: np.ndarray
    primitives: list[Primitive]
    group_k: dict[str, float]
    landmarks: dict[str, np.ndarray]
    bone_ends: dict[int, list[np.ndarray]] = field(default_factory=dict)


def build_geometry(anat: Anatomy, meshing: bool = False) -> BodyGeometry:
    """Skeleton, implicit primitives and landmarks of the body described by ``anat``.

    Args:
        anat: anatomy parameters.
        meshing: apply :data:`MESHING_EXAGGERATION` (only for the body that is meshed once).

    Returns:
        The :class:`BodyGeometry`; the primitive list has the same order and names for every
        ``anat``, which is what lets :mod:`.deform` map one body onto another.
    """
    ex = MESHING_EXAGGERATION if meshing else {}

    def e(key: str) -> float:
        return float(ex.get(key, 1.0))

    x_ax = np.array([1.0, 0.0, 0.0])
    bl = anat.body_length
    depth = anat.chest_depth * bl
    y_elbow = anat.leg_front * bl
    y_sternum = y_elbow - 0.06 * depth
    h_withers = y_sternum + depth
    h_croup = anat.rump * h_withers
    hw_chest = 0.5 * anat.chest_width * depth
    hw_hip = anat.hip_width * hw_chest
    lt = anat.leg_thickness * bl * e("leg_radius")

    z_ps = 0.88 * bl  # point of shoulder
    z_withers = 0.70 * bl
    z_but = -0.12 * bl  # point of buttock
    # ---------------------------------------------------------------- torso stations
    hip_depth = 0.80 * depth * (0.5 + 0.5 * anat.waist / 0.72) ** 0.5
    waist_depth = anat.waist * depth
    y_top_waist = 0.5 * (h_withers + h_croup) - 0.05 * depth
    st_front = (z_ps - 0.30 * depth, y_sternum + 0.56 * depth, 0.36 * depth, 0.80 * hw_chest)
    st_chest = (0.60 * bl, y_sternum + 0.50 * depth, 0.50 * depth, hw_chest)
    st_waist = (0.32 * bl, y_top_waist - 0.5 * waist_depth, 0.5 * waist_depth, 0.88 * hw_chest)
    st_hip = (0.0, h_croup - 0.02 * depth - 0.5 * hip_depth, 0.5 * hip_depth, hw_hip)
    st_rear = (z_but + 0.14 * hip_depth, h_croup - 0.08 * depth - 0.46 * hip_depth,
               0.40 * hip_depth, 0.82 * hw_hip)  # fmt: skip
    stations = np.array([st_rear, st_hip, st_waist, st_chest, st_front])
    prims: list[Primitive] = []
    k_torso = 0.06 * depth
    names = ["torso_rump", "torso_loin", "torso_belly", "torso_chest"]
    for i, nm in enumerate(names):
        za, ya, ba, aa = stations[i]
        zb, yb, bb, ab = stations[i + 1]
        prims.append(_capsule(
            nm, "core", (0, ya, za), (0, yb, zb), x_ax, aa, ba, ab, bb, k_torso,
            c0=0.35 * ba if i == 0 else None, c1=0.8 * bb if i == 3 else None,
        ))  # fmt: skip

    # ---------------------------------------------------------------- spine joints
    joints = np.zeros((35, 3))
    # Joints are fixed local points of a host primitive (axial fraction, lateral and dorsal
    # fractions of the local half-axes), so the template deformation carries them exactly.
    loin = prims[1]
    y_hip = st_hip[1] - 0.05 * hip_depth
    joints[0] = _local_point(loin, 0.0, 0.0, -0.10)
    joints[17] = _local_point(loin, 0.0, 0.62, -0.10)
    for j, (pi, t) in zip(range(1, 7), ((1, 0.40), (1, 0.80), (2, 0.20), (2, 0.60), (3, 0.0),
                                         (3, 0.40)), strict=True):  # fmt: skip
        joints[j] = _local_point(prims[pi], t, 0.0, 0.45)

    # ---------------------------------------------------------------- neck and head
    na = np.radians(anat.neck_angle)
    ndir = np.array([0.0, np.sin(na), np.cos(na)])
    n_up = np.array([0.0, np.cos(na), -np.sin(na)])
    neck_len = anat.neck_length * bl
    joints[15] = (0.0, y_sternum + 0.70 * depth, z_ps - 0.16 * depth)
    joints[16] = joints[15] + neck_len * ndir
    nb = 0.5 * anat.neck_thickness * depth
    hl = anat.head_length * bl * e("head")
    ha = np.radians(anat.head_angle)
    hdir = np.array([0.0, -np.sin(ha), np.cos(ha)])
    hup = np.array([0.0, np.cos(ha), np.sin(ha)])
    cran_lat = 0.5 * anat.head_width * hl
    cran_up = 1.0 * cran_lat
    neck_top_b = min(0.75 * nb, 1.1 * cran_up)
    prims.append(_capsule(
        "neck", "core", joints[15] - 0.35 * neck_len * ndir, joints[16],
        x_ax, 0.78 * nb, nb, 0.85 * neck_top_b, neck_top_b, 0.30 * nb,
    ))  # fmt: skip
    head = joints[16]
    l_cran = (1.0 - anat.muzzle) * hl
    cran_c = head + 0.42 * l_cran * hdir + 0.28 * cran_up * hup
    prims.append(_ellipsoid("cranium", "core", cran_c, hdir, x_ax, 0.70 * l_cran,
                            cran_lat, cran_up, 0.35 * cran_up))  # fmt: skip
    mz_a1 = anat.muzzle_width * cran_lat
    mz_b1 = 1.05 * mz_a1
    stop = head + l_cran * hdir
    mz_c1 = 0.9 * min(mz_a1, mz_b1)
    nose_c = head + (hl - mz_c1) * hdir - 0.05 * cran_up * hup
    prims.append(_capsule(
        "muzzle", "core", stop - 0.35 * l_cran * hdir + 0.05 * cran_up * hup, nose_c, x_ax,
        0.80 * cran_lat, 0.78 * cran_up, mz_a1, mz_b1, 0.25 * cran_up, c1=mz_c1,
    ))  # fmt: skip
    hinge = head + 0.40 * l_cran * hdir - 0.55 * cran_up * hup
    joints[32] = hinge
    chin_c = head + (hl - 2.2 * mz_c1) * hdir - (0.75 * mz_b1) * hup
    jaw_b1 = 0.50 * mz_b1
    prims.append(_capsule(
        "jaw", "core", hinge, chin_c, x_ax, 0.66 * cran_lat, 0.40 * cran_up, 0.75 * mz_a1,
        jaw_b1, 0.18 * cran_up,
    ))  # fmt: skip

    # ---------------------------------------------------------------- ears
    el = 1.15 * anat.ear_length * hl * e("ear_size") / e("head")
    ear_base = head + 0.30 * l_cran * hdir + 0.80 * cran_up * hup + 0.50 * cran_lat * x_ax
    joints[33] = ear_base
    theta = float(np.clip(anat.ear_angle, -1.0, 1.0))
    # erect frame: axis up and slightly out, width lateral, flap facing forward
    u_e = _unit([0.30, 1.0, 0.0])
    phi = np.radians(72.0) * (1.0 - theta)  # 0 erect .. 144 deg hanging, about the forward axis
    r1 = _rot(np.array([0.0, 0.0, 1.0]), -phi)
    u_ear = r1 @ u_e
    s_ear = r1 @ _unit(np.cross([0.0, 0.0, 1.0], u_e) * -1.0)
    twist = np.radians(80.0) * max(0.0, -theta)  # hanging ears lie flat against the head
    r2 = _rot(u_ear, twist)
    s_ear = r2 @ s_ear
    tilt = _rot(x_ax, np.radians(-10.0 + 25.0 * max(0.0, -theta)))  # hanging ears tip back
    u_ear = tilt @ u_ear
    s_ear = tilt @ s_ear
    ea0 = 0.5 * anat.ear_width * el
    eb0 = max(0.12 * ea0, 0.004 * bl) * e("ear_thickness")
    ear = _capsule(
        "ear_l", "ear_l", ear_base - 0.18 * el * u_ear, ear_base + 0.82 * el * u_ear, s_ear,
        ea0, eb0, 0.28 * ea0, 0.6 * eb0, 0.25 * eb0, c1=0.28 * ea0,
    )  # fmt: skip
    ear_tip = ear_base + (0.82 * el + 0.28 * ea0) * u_ear

    # ---------------------------------------------------------------- front leg (left)
    x_front = 0.70 * hw_chest
    joints[7] = (0.60 * hw_chest, y_sternum + 0.52 * depth, z_ps - 0.14 * depth)
    z_elbow = z_ps - 0.12 * bl
    joints[8] = (x_front, y_elbow, z_elbow)
    y_carpus = anat.carpus_height * y_elbow
    joints[9] = (x_front, y_carpus, z_elbow + 0.02 * bl)
    y_foot = anat.foot_height * y_elbow
    joints[10] = (x_front, y_foot, joints[9][2] + 0.01 * bl)
    paw_r = anat.paw_size * lt * e("paw") / e("leg_radius")
    front_paw_c = _paw_centre(joints[10], paw_r, y_foot)
    legs_front = [
        _capsule("uparm_l", "leg_fl", joints[7], joints[8], x_ax, 1.75 * lt, 2.0 * lt, 1.25 * lt,
                 1.35 * lt, 0.5 * lt),
        _capsule("forearm_l", "leg_fl", joints[8], joints[9], x_ax, 1.2 * lt, 1.25 * lt,
                 0.80 * lt, 0.78 * lt, 0.4 * lt),
        _capsule("mcarp_l", "leg_fl", joints[9], joints[10], x_ax, 0.78 * lt, 0.74 * lt,
                 0.72 * lt, 0.70 * lt, 0.3 * lt),
        _capsule("fpaw_l", "leg_fl", joints[10], front_paw_c, x_ax, 0.75 * lt, 0.72 * lt,
                 paw_r, 0.78 * paw_r, 0.35 * lt, c1=0.95 * paw_r),
    ]  # fmt: skip

    # ---------------------------------------------------------------- rear leg (left)
    x_rear = 0.78 * hw_hip
    joints[18] = (x_rear, 0.60 * y_hip, 0.17 * y_hip)
    y_hock = anat.hock_height * y_hip
    joints[19] = (x_rear, y_hock, -0.14 * y_hip)
    y_rfoot = anat.foot_height * y_elbow * 0.95
    joints[20] = (x_rear, y_rfoot, joints[19][2] + 0.04 * y_hock)
    rear_paw_c = _paw_centre(joints[20], 0.95 * paw_r, y_rfoot)
    legs_rear = [
        _capsule("thigh_l", "leg_rl", joints[17] + (0, 0.12 * hip_depth, -0.035 * bl), joints[18],
                 x_ax, 2.3 * lt, 2.7 * lt, 1.45 * lt, 1.7 * lt, 0.6 * lt),
        _capsule("gaskin_l", "leg_rl", joints[18], joints[19], x_ax, 1.3 * lt, 1.5 * lt,
                 0.72 * lt, 0.85 * lt, 0.45 * lt),
        _capsule("mtars_l", "leg_rl", joints[19], joints[20], x_ax, 0.70 * lt, 0.78 * lt,
                 0.66 * lt, 0.68 * lt, 0.3 * lt),
        _capsule("rpaw_l", "leg_rl", joints[20], rear_paw_c, x_ax, 0.68 * lt, 0.66 * lt,
                 0.95 * paw_r, 0.74 * paw_r, 0.35 * lt, c1=0.9 * paw_r),
    ]  # fmt: skip

    # ---------------------------------------------------------------- tail
    tl = anat.tail_length * bl * e("tail_length")
    tr = anat.tail_thickness * bl * e("tail_radius")
    ta = np.radians(anat.tail_angle)
    # the tail leaves the top of the blunt rear end of the rump
    # the tail leaves the top of the (blunt) rear end, level with the point of buttock
    tail_base = np.array([0.0, h_croup - 0.12 * hip_depth - 0.5 * tr, z_but + 0.3 * tr])
    dir0 = np.array([0.0, np.sin(ta), -np.cos(ta)])
    joints[25] = tail_base
    pts = [tail_base]
    seg = tl / 7.0
    ang = ta
    for _ in range(7):
        pts.append(pts[-1] + seg * np.array([0.0, np.sin(ang), -np.cos(ang)]))
        ang += np.radians(anat.tail_curl)
    for i in range(1, 7):
        joints[25 + i] = pts[i]
    radii = tr * np.interp(np.arange(8) / 7.0, [0.0, 1.0], [1.0, anat.tail_taper])
    tail_prims = [_capsule(
        "tail_root", "tail", tail_base - 0.5 * seg * dir0, pts[1], x_ax,
        1.15 * radii[0], radii[0], radii[1], radii[1], 0.5 * tr,
    )]  # fmt: skip
    for i in range(1, 7):
        tail_prims.append(_capsule(
            f"tail{i}", "tail", pts[i], pts[i + 1], x_ax, radii[i], radii[i], radii[i + 1],
            radii[i + 1], 0.5 * radii[i + 1],
        ))  # fmt: skip
    tail_tip = pts[7] + radii[7] * _unit(pts[7] - pts[6])

    # ---------------------------------------------------------------- mirror, assemble
    def mirror_joint(j_left: int, j_right: int) -> None:
        joints[j_right] = joints[j_left] * np.array([-1.0, 1.0, 1.0])

    for jl, jr in (
        (7, 11),
        (8, 12),
        (9, 13),
        (10, 14),
        (17, 21),
        (18, 22),
        (19, 23),
        (20, 24),
        (33, 34),
    ):
        mirror_joint(jl, jr)
    for p in legs_front:
        prims.append(p)
    for p in legs_front:
        prims.append(p.mirrored(p.name[:-1] + "r", "leg_fr"))
    for p in legs_rear:
        prims.append(p)
    for p in legs_rear:
        prims.append(p.mirrored(p.name[:-1] + "r", "leg_rr"))
    prims.append(ear)
    prims.append(ear.mirrored("ear_r", "ear_r"))
    prims.extend(tail_prims)
    group_k = {
        "leg_fl": 0.55 * hw_chest, "leg_fr": 0.55 * hw_chest,
        "leg_rl": 0.50 * hw_hip, "leg_rr": 0.50 * hw_hip,
        "ear_l": 0.45 * ea0, "ear_r": 0.45 * ea0, "tail": 1.2 * tr,
    }  # fmt: skip

    mx = np.array([-1.0, 1.0, 1.0])
    eye_l = head + (l_cran - 0.02 * hl) * hdir + 0.42 * cran_up * hup + 0.62 * cran_lat * x_ax
    throat_b = nb + 0.7 * (neck_top_b - nb)
    throat = joints[15] + 0.72 * neck_len * ndir - 1.05 * throat_b * n_up
    landmarks = {
        "nose_tip": head + hl * hdir - 0.05 * cran_up * hup,
        "chin": chin_c - jaw_b1 * hup,
        "eye_l": eye_l,
        "eye_r": eye_l * mx,
        "ear_tip_l": ear_tip,
        "ear_tip_r": ear_tip * mx,
        "withers": np.array([0.0, h_withers, z_withers]),
        "throat": throat,
        "tail_tip": tail_tip,
        "paw_fl": front_paw_c,
        "paw_fr": front_paw_c * mx,
        "paw_rl": rear_paw_c,
        "paw_rr": rear_paw_c * mx,
    }
    bone_ends = bone_segments(joints, landmarks)
    return BodyGeometry(anat, joints, prims, group_k, landmarks, bone_ends)


def _local_point(prim: Primitive, t: float, fs: float, fn: float) -> np.ndarray:
    """Point at axial fraction ``t`` of a capsule, offset by fractions of its half-axes."""
    a = prim.a0 + (prim.a1 - prim.a0) * t
    b = prim.b0 + (prim.b1 - prim.b0) * t
    return prim.p0 + t * prim.length * prim.u + fs * a * prim.s + fn * b * prim.n


def _paw_centre(foot: np.ndarray, paw_r: float, y_foot: float) -> np.ndarray:
    """Centre of the paw (hoof) ellipsoid-capsule end: on the ground, ahead of the foot joint."""
    y_c = 0.78 * paw_r
    fwd = 0.55 * paw_r + 0.45 * max(y_foot - y_c, 0.0)
    return np.array([foot[0], y_c, foot[2] + fwd])


def bone_segments(joints: np.ndarray, landmarks: dict[str, np.ndarray]) -> dict[int, list]:
    """End points of the bone(s) moved by each joint (used by bone-heat skinning).

    A joint's bone runs from the joint to each child; leaves end at a landmark (paw centre,
    tail tip, nose, chin, ear tip).

    Args:
        joints: (35,3) rest joints.
        landmarks: landmark points from :func:`build_geometry`.

    Returns:
        joint index -> list of (3,) end points.
    """
    ends: dict[int, list[np.ndarray]] = {j: [] for j in range(35)}
    for j in range(1, 35):
        ends[PARENTS[j]].append(joints[j])
    leaf_end = {10: "paw_fl", 14: "paw_fr", 20: "paw_rl", 24: "paw_rr", 31: "tail_tip",
                32: "chin", 33: "ear_tip_l", 34: "ear_tip_r"}  # fmt: skip
    for j, lm in leaf_end.items():
        ends[j].append(landmarks[lm])
    # the head's own bone is the skull and upper muzzle, occiput -> nose
    ends[16] = [landmarks["nose_tip"]]
    return ends

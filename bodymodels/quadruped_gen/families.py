"""Families as distributions over :class:`~.skeleton.Anatomy` parameters.

A :class:`Family` is a weighted mixture of :class:`Archetype` s (dog breeds; one archetype for
the other families). Each archetype gives a mean and a standard deviation for the parameters
it changes; the others come from the family's defaults. Samples are drawn independently per
parameter from truncated normals, so the proportions stay within plausible bounds.

Numbers are typical adult proportions, read off breed standards and livestock/zoological
references (withers heights and body lengths in metres; the ratios follow from them):

- cat (domestic): withers 0.23-0.28, body 0.33-0.40, head short and broad, erect ears, tail
  0.25-0.30 (about 0.75 of the body).
- dogs: chihuahua withers 0.15-0.23; dachshund (standard) 0.20-0.23 with a body twice as long
  as tall and legs a third of the height; beagle 0.33-0.41; labrador 0.55-0.62; German
  shepherd 0.55-0.65, body 1.15x the height; greyhound 0.68-0.76, deep narrow chest, strong
  tuck-up; great dane 0.72-0.86; pug 0.25-0.33, very short muzzle, cobby body.
- horse (riding horse, ponies included in the spread): withers 1.42-1.73, body about 1.05x
  the height, chest depth about 0.45 of the height, long neck carried at 45-50 degrees,
  head 0.55-0.65 long, hanging tail of dock and hair.
- cow (dairy/beef cattle): withers 1.30-1.50, body 1.15x the height, deep barrel (chest
  depth about 0.53 of the height), short neck carried low, broad muzzle, sideways ears, thin
  tail hanging to the hocks with a switch.

To add a family (zebra, deer, sheep, bear, ...) append a :class:`Family` to :data:`FAMILIES`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bodymodels.quadruped_gen.skeleton import Anatomy

__all__ = ["Archetype", "Family", "FAMILIES", "FAMILY_NAMES", "PARAM_BOUNDS", "sample_family",
           "family_mean_anatomy"]  # fmt: skip

#: Hard bounds of every parameter (samples are clipped into them).
PARAM_BOUNDS: dict[str, tuple[float, float]] = {
    "body_length": (0.12, 2.4), "leg_front": (0.15, 0.7), "rump": (0.88, 1.12),
    "chest_depth": (0.25, 0.6), "chest_width": (0.4, 1.0), "waist": (0.35, 1.2),
    "hip_width": (0.75, 1.25), "neck_length": (0.15, 0.6), "neck_thickness": (0.4, 0.85),
    "neck_angle": (5.0, 60.0), "head_length": (0.2, 0.55), "head_angle": (0.0, 60.0),
    "head_width": (0.28, 0.85), "muzzle": (0.1, 0.62), "muzzle_width": (0.4, 0.95),
    "ear_length": (0.15, 0.7), "ear_width": (0.35, 0.9), "ear_angle": (-1.0, 1.0),
    "leg_thickness": (0.028, 0.06), "paw_size": (0.8, 1.35), "carpus_height": (0.25, 0.58),
    "foot_height": (0.05, 0.3), "hock_height": (0.22, 0.58), "tail_length": (0.25, 0.9),
    "tail_thickness": (0.012, 0.05), "tail_taper": (0.25, 1.8), "tail_angle": (-85.0, 60.0),
    "tail_curl": (-10.0, 25.0),
}  # fmt: skip


@dataclass(frozen=True)
class Archetype:
    """One mode of a family: parameter -> (mean, standard deviation).

    Attributes:
        name: e.g. ``"beagle"``.
        weight: mixture weight within the family (normalised over the family).
        params: parameters that differ from the family defaults.
    """

    name: str
    weight: float
    params: dict[str, tuple[float, float]]


@dataclass(frozen=True)
class Family:
    """A family: default (mean, sd) for every parameter plus a mixture of archetypes.

    Attributes:
        name: family label (``cat``, ``dog``, ``horse``, ``cow``).
        defaults: parameter -> (mean, sd) used where an archetype says nothing.
        archetypes: the mixture; one archetype gives a unimodal family.
    """

    name: str
    defaults: dict[str, tuple[float, float]]
    archetypes: tuple[Archetype, ...] = field(default_factory=tuple)

    def archetype_list(self) -> tuple[Archetype, ...]:
        """The archetypes, or one implicit archetype made of the defaults."""
        return self.archetypes or (Archetype(self.name, 1.0, {}),)


def _d(**kw: tuple[float, float]) -> dict[str, tuple[float, float]]:
    return dict(kw)


# Within-breed spreads: about 6-8 % on sizes, 4-8 % on ratios.
_DOG_DEFAULTS = _d(
    body_length=(0.62, 0.045), leg_front=(0.49, 0.025), rump=(1.0, 0.015),
    chest_depth=(0.46, 0.02), chest_width=(0.62, 0.04), waist=(0.70, 0.05),
    hip_width=(0.92, 0.04), neck_length=(0.30, 0.025), neck_thickness=(0.66, 0.03),
    neck_angle=(40.0, 4.0), head_length=(0.45, 0.02), head_angle=(12.0, 3.0),
    head_width=(0.50, 0.03), muzzle=(0.45, 0.025), muzzle_width=(0.62, 0.04),
    ear_length=(0.40, 0.04), ear_width=(0.68, 0.05), ear_angle=(-0.7, 0.12),
    leg_thickness=(0.052, 0.003), paw_size=(1.0, 0.05), carpus_height=(0.34, 0.02),
    foot_height=(0.08, 0.008), hock_height=(0.32, 0.02), tail_length=(0.55, 0.05),
    tail_thickness=(0.034, 0.003), tail_taper=(0.40, 0.05), tail_angle=(-15.0, 10.0),
    tail_curl=(4.0, 2.0),
)  # fmt: skip

DOG = Family("dog", _DOG_DEFAULTS, (
    Archetype("chihuahua", 0.12, _d(
        body_length=(0.21, 0.02), leg_front=(0.55, 0.03), chest_depth=(0.42, 0.02),
        chest_width=(0.70, 0.04), head_length=(0.46, 0.025), head_width=(0.70, 0.04),
        muzzle=(0.28, 0.03), ear_length=(0.62, 0.05), ear_width=(0.72, 0.05),
        ear_angle=(0.85, 0.08), leg_thickness=(0.042, 0.003), neck_length=(0.28, 0.03),
        tail_length=(0.65, 0.06), tail_thickness=(0.028, 0.003), tail_angle=(30.0, 10.0),
        tail_curl=(12.0, 3.0),
    )),
    Archetype("dachshund", 0.12, _d(
        body_length=(0.46, 0.035), leg_front=(0.20, 0.02), chest_depth=(0.30, 0.02),
        chest_width=(0.70, 0.04), waist=(0.75, 0.05), head_length=(0.40, 0.02),
        head_width=(0.38, 0.03), muzzle=(0.52, 0.03), ear_length=(0.55, 0.05),
        ear_angle=(-0.9, 0.06), leg_thickness=(0.050, 0.003), paw_size=(1.15, 0.05),
        neck_length=(0.26, 0.02), tail_length=(0.45, 0.04), tail_angle=(-10.0, 8.0),
        carpus_height=(0.32, 0.02), hock_height=(0.30, 0.02),
    )),
    Archetype("beagle", 0.14, _d(
        body_length=(0.40, 0.025), leg_front=(0.50, 0.025), chest_depth=(0.46, 0.02),
        head_length=(0.45, 0.02), ear_length=(0.60, 0.05), ear_width=(0.55, 0.04),
        ear_angle=(-0.95, 0.04), tail_length=(0.55, 0.05), tail_angle=(35.0, 8.0),
        tail_curl=(5.0, 2.0),
    )),
    Archetype("labrador", 0.18, _d()),
    Archetype("german_shepherd", 0.14, _d(
        body_length=(0.70, 0.04), leg_front=(0.46, 0.02), rump=(0.95, 0.015),
        chest_depth=(0.43, 0.02), head_length=(0.38, 0.02), head_width=(0.40, 0.03),
        muzzle=(0.50, 0.025), ear_length=(0.45, 0.04), ear_width=(0.60, 0.04),
        ear_angle=(0.9, 0.06), tail_length=(0.60, 0.05), tail_thickness=(0.040, 0.004),
        tail_angle=(-45.0, 8.0), tail_curl=(8.0, 2.0),
    )),
    Archetype("greyhound", 0.10, _d(
        body_length=(0.72, 0.04), leg_front=(0.56, 0.025), rump=(1.02, 0.015),
        chest_depth=(0.47, 0.02), chest_width=(0.52, 0.03), waist=(0.42, 0.04),
        hip_width=(0.95, 0.04), head_length=(0.40, 0.02), head_width=(0.32, 0.02),
        muzzle=(0.55, 0.025), muzzle_width=(0.48, 0.04), ear_length=(0.28, 0.03),
        ear_angle=(-0.15, 0.1), leg_thickness=(0.041, 0.0025), paw_size=(0.95, 0.04),
        neck_length=(0.34, 0.025), tail_length=(0.75, 0.05), tail_thickness=(0.022, 0.002),
        tail_taper=(0.30, 0.04), tail_angle=(-60.0, 8.0), tail_curl=(6.0, 2.0),
    )),
    Archetype("great_dane", 0.10, _d(
        body_length=(0.82, 0.05), leg_front=(0.54, 0.025), chest_depth=(0.46, 0.02),
        head_length=(0.45, 0.02), head_width=(0.36, 0.025), muzzle=(0.50, 0.025),
        muzzle_width=(0.62, 0.04), ear_length=(0.30, 0.03), ear_angle=(-0.6, 0.1),
        tail_length=(0.60, 0.05), tail_thickness=(0.030, 0.003), tail_angle=(-50.0, 8.0),
    )),
    Archetype("pug", 0.10, _d(
        body_length=(0.30, 0.02), leg_front=(0.46, 0.025), chest_depth=(0.50, 0.02),
        chest_width=(0.90, 0.04), waist=(0.85, 0.04), head_length=(0.40, 0.02),
        head_width=(0.80, 0.03), muzzle=(0.13, 0.02), muzzle_width=(0.80, 0.04),
        ear_length=(0.30, 0.03), ear_angle=(-0.4, 0.1), neck_length=(0.24, 0.02),
        neck_thickness=(0.75, 0.03), leg_thickness=(0.056, 0.003), tail_length=(0.35, 0.03),
        tail_angle=(55.0, 6.0), tail_curl=(22.0, 2.0),
    )),
))  # fmt: skip

CAT = Family("cat", _d(
    body_length=(0.33, 0.025), leg_front=(0.37, 0.02), rump=(1.04, 0.015),
    chest_depth=(0.34, 0.015), chest_width=(0.80, 0.04), waist=(0.78, 0.05),
    hip_width=(0.95, 0.04), neck_length=(0.17, 0.02), neck_thickness=(0.74, 0.03),
    neck_angle=(30.0, 4.0), head_length=(0.33, 0.015), head_angle=(8.0, 3.0),
    head_width=(0.82, 0.03), muzzle=(0.19, 0.02), muzzle_width=(0.55, 0.04),
    ear_length=(0.55, 0.04), ear_width=(0.85, 0.04), ear_angle=(0.9, 0.05),
    leg_thickness=(0.050, 0.003), paw_size=(1.05, 0.05), carpus_height=(0.30, 0.02),
    foot_height=(0.08, 0.008), hock_height=(0.30, 0.02), tail_length=(0.75, 0.05),
    tail_thickness=(0.033, 0.003), tail_taper=(0.60, 0.05), tail_angle=(-40.0, 8.0),
    tail_curl=(8.0, 2.5),
))  # fmt: skip

HORSE = Family("horse", _d(
    body_length=(1.65, 0.12), leg_front=(0.56, 0.02), rump=(1.0, 0.012),
    chest_depth=(0.44, 0.015), chest_width=(0.62, 0.03), waist=(0.95, 0.04),
    hip_width=(1.05, 0.04), neck_length=(0.48, 0.03), neck_thickness=(0.60, 0.03),
    neck_angle=(48.0, 4.0), head_length=(0.36, 0.015), head_angle=(45.0, 5.0),
    head_width=(0.32, 0.02), muzzle=(0.55, 0.02), muzzle_width=(0.55, 0.04),
    ear_length=(0.25, 0.02), ear_width=(0.45, 0.04), ear_angle=(0.9, 0.05),
    leg_thickness=(0.038, 0.002), paw_size=(1.18, 0.05), carpus_height=(0.52, 0.02),
    foot_height=(0.26, 0.015), hock_height=(0.52, 0.02), tail_length=(0.60, 0.05),
    tail_thickness=(0.042, 0.004), tail_taper=(0.70, 0.06), tail_angle=(-45.0, 6.0),
    tail_curl=(-6.0, 1.5),
))  # fmt: skip

COW = Family("cow", _d(
    body_length=(1.65, 0.10), leg_front=(0.44, 0.02), rump=(1.0, 0.012),
    chest_depth=(0.47, 0.015), chest_width=(0.70, 0.04), waist=(1.08, 0.04),
    hip_width=(1.10, 0.04), neck_length=(0.30, 0.02), neck_thickness=(0.70, 0.03),
    neck_angle=(15.0, 4.0), head_length=(0.33, 0.015), head_angle=(50.0, 5.0),
    head_width=(0.48, 0.025), muzzle=(0.45, 0.02), muzzle_width=(0.85, 0.04),
    ear_length=(0.40, 0.03), ear_width=(0.50, 0.04), ear_angle=(0.0, 0.08),
    leg_thickness=(0.040, 0.002), paw_size=(1.10, 0.05), carpus_height=(0.45, 0.02),
    foot_height=(0.20, 0.015), hock_height=(0.45, 0.02), tail_length=(0.60, 0.04),
    tail_thickness=(0.018, 0.002), tail_taper=(1.5, 0.1), tail_angle=(-62.0, 3.0),
    tail_curl=(-4.0, 1.0),
))  # fmt: skip

#: Family registry, in label order (``family`` integers in the samples file index this).
FAMILIES: tuple[Family, ...] = (CAT, DOG, HORSE, COW)
FAMILY_NAMES: tuple[str, ...] = tuple(f.name for f in FAMILIES)


def _merged(family: Family, arch: Archetype) -> dict[str, tuple[float, float]]:
    out = dict(family.defaults)
    out.update(arch.params)
    missing = set(Anatomy.field_names()) - set(out)
    if missing:
        raise ValueError(f"family {family.name}: no distribution for {sorted(missing)}")
    return out


def sample_family(family: Family, n: int, rng: np.random.Generator) -> list[tuple[str, Anatomy]]:
    """Draw ``n`` bodies of ``family``.

    Args:
        family: the family.
        n: number of samples.
        rng: random generator (the only source of randomness: fixed seed -> same bodies).

    Returns:
        ``n`` pairs (archetype name, anatomy).
    """
    archs = family.archetype_list()
    w = np.array([a.weight for a in archs], dtype=np.float64)
    choice = rng.choice(len(archs), size=n, p=w / w.sum())
    names = Anatomy.field_names()
    out = []
    for c in choice:
        dist = _merged(family, archs[c])
        vals = {}
        for nm in names:
            mean, sd = dist[nm]
            lo, hi = PARAM_BOUNDS[nm]
            vals[nm] = float(np.clip(mean + sd * rng.standard_normal(), lo, hi))
        out.append((archs[c].name, Anatomy(**vals)))
    return out


def family_mean_anatomy(family: Family, archetype: str | None = None) -> Anatomy:
    """Anatomy at the mean parameters of one archetype (default: the weighted mixture mean)."""
    archs = family.archetype_list()
    if archetype is not None:
        archs = tuple(a for a in archs if a.name == archetype)
        if not archs:
            raise KeyError(f"family {family.name} has no archetype {archetype!r}")
    w = np.array([a.weight for a in archs], dtype=np.float64)
    w /= w.sum()
    vals = {}
    for nm in Anatomy.field_names():
        means = [_merged(family, a)[nm][0] for a in archs]
        vals[nm] = float(np.dot(w, means))
    return Anatomy(**vals)

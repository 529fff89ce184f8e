"""Dataset class names -> DeMR body class (``human`` / ``quadruped``) and quadruped family.

Families are the SMAL families DeMR's quadruped shape priors cover: ``cat``, ``dog``,
``horse``, ``cow``, ``hippo``. Names are matched case-insensitively (spaces and hyphens read as
``_``, a plural ``s`` dropped) against:

- human names: person, people, human, man, woman, child, ...;
- species and taxonomic families: each SMAL family's own members (``Canidae``: dog, wolf, fox;
  ``Felidae``: cat, lion, tiger, ...; ``Equidae``: horse, zebra, donkey; ``Bovidae``: cow,
  buffalo, bison, sheep, goat, antelope, ...; ``Hippopotamidae``: hippo). Sheep and goats are
  bovids, so they take the ``cow`` family.

A quadruped name outside the table (giraffe, bear, ...) takes the family the caller maps it to
(``family_map={"giraffe": "horse"}``), else ``default_family`` with a logged warning (once per
name), else is an error. COCO categories are looked up by ``name`` first, then
``supercategory`` (AP-10K's supercategories are taxonomic families).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from fitting.readers.errors import AnnotationError

__all__ = [
    "BODY_CLASSES",
    "DEFAULT_FAMILY",
    "FAMILIES",
    "ClassLabel",
    "ClassResolver",
    "SPECIES_FAMILY",
    "normalise_name",
]

logger = logging.getLogger("fitting.readers")

BODY_CLASSES = ("human", "quadruped")
FAMILIES = ("cat", "dog", "horse", "cow", "hippo")
DEFAULT_FAMILY = "dog"

_HUMAN_NAMES = frozenset(
    "person people human man woman men women child children boy girl pedestrian player "
    "homo_sapiens".split()
)

_FAMILY_MEMBERS = {
    "dog": "dog canidae canine canis puppy wolf fox arctic_fox red_fox coyote jackal dingo",
    "cat": "cat felidae feline kitten lion tiger leopard snow_leopard cheetah king_cheetah "
    "jaguar panther lynx bobcat cougar puma ocelot",
    "horse": "horse equidae equine equus pony foal zebra donkey mule",
    "cow": "cow bovidae bovine cattle ox oxen bull calf buffalo bison yak sheep argali_sheep "
    "lamb ram goat antelope gazelle",
    "hippo": "hippo hippopotamus hippopotamidae",
}
SPECIES_FAMILY: dict[str, str] = {
    name: family for family, names in _FAMILY_MEMBERS.items() for name in names.split()
}
"""Built-in species / taxonomic-family name -> DeMR family (normalised names)."""

# Names that say "some animal" without naming one: they never select a family.
_GENERIC = frozenset("animal animals quadruped mammal".split())


def normalise_name(name: str) -> str:
    """Lower case, surrounding space removed, runs of spaces/hyphens as ``_``."""
    return re.sub(r"[\s\-]+", "_", name.strip().lower())


@dataclass(frozen=True)
class ClassLabel:
    """``body_class`` (``"human"``/``"quadruped"``) and ``family`` (None for humans);
    ``assumed`` marks a fallback family (the annotation named no known species)."""

    body_class: str
    family: str | None = None
    assumed: bool = False


HUMAN = ClassLabel("human", None)


@dataclass
class ClassResolver:
    """Maps class names to :class:`ClassLabel`, with user additions and a fallback family.

    Attributes:
        family_map: extra ``name -> family`` entries (family one of :data:`FAMILIES`, or
            ``"human"``); they take precedence over the built-in table.
        default_family: family for quadruped names nothing maps (warned once per name); None
            makes such names an error.
    """

    family_map: Mapping[str, str] | None = None
    default_family: str | None = DEFAULT_FAMILY
    _user: dict[str, ClassLabel] = field(init=False, default_factory=dict)
    _warned: set[str] = field(init=False, default_factory=set)

    def __post_init__(self) -> None:
        for name, fam in (self.family_map or {}).items():
            self._user[normalise_name(name)] = _label_for(fam, f"family_map[{name!r}]")
        if self.default_family is not None and self.default_family not in FAMILIES:
            raise ValueError(
                f"default_family must be one of {list(FAMILIES)} or None, "
                f"got {self.default_family!r}"
            )

    def lookup(self, name: str | None) -> ClassLabel | None:
        """The label a single name maps to, or None when it is unknown or generic."""
        if not name or not isinstance(name, str):
            return None
        key = normalise_name(name)
        for k in (key, key[:-1] if key.endswith("s") and len(key) > 3 else None):
            if k is None or k in _GENERIC:
                continue
            if k in self._user:
                return self._user[k]
            if k in _HUMAN_NAMES:
                return HUMAN
            if k in SPECIES_FAMILY:
                return ClassLabel("quadruped", SPECIES_FAMILY[k])
        return None

    def parse_override(self, name: str) -> ClassLabel:
        """A ``class_override`` argument: any known name, a family, ``human`` or ``quadruped``."""
        if normalise_name(name) == "quadruped":
            if self.default_family is None:
                raise ValueError("class_override='quadruped' needs a default_family")
            return ClassLabel("quadruped", self.default_family, assumed=True)
        label = self.lookup(name)
        if label is None:
            raise ValueError(
                f"class_override {name!r} is not a known class; use 'human', one of "
                f"{list(FAMILIES)}, a species name, or add it to family_map"
            )
        return label

    def resolve(self, names: Iterable[str | None], layout_class: str) -> ClassLabel:
        """The label of a record whose class names are ``names`` (most specific first).

        Args:
            names: candidate names (e.g. COCO category ``name``, then ``supercategory``);
                unknown and None entries are skipped.
            layout_class: body class of the record's keypoint layout; the label must agree.

        Raises:
            AnnotationError: the names give the other body class than the layout, or a
                quadruped name maps to no family and there is no ``default_family``.
        """
        names = [n for n in names if isinstance(n, str) and n.strip()]
        for name in names:
            label = self.lookup(name)
            if label is not None:
                return self.check(label, layout_class, name)
        if layout_class == "human":
            return HUMAN
        shown = "/".join(names) if names else "(no class given)"
        if self.default_family is None:
            raise AnnotationError(
                f"class {shown!r} maps to no quadruped family; pass family_map="
                f"{{{(names[0] if names else 'name')!r}: <one of {list(FAMILIES)}>}}"
            )
        if shown not in self._warned:
            self._warned.add(shown)
            logger.warning(
                "class %r maps to no quadruped family; using default family %r (pass "
                "family_map to choose the nearest family)",
                shown,
                self.default_family,
            )
        return ClassLabel("quadruped", self.default_family, assumed=True)

    @staticmethod
    def check(label: ClassLabel, layout_class: str, name: str | None = None) -> ClassLabel:
        """``label`` itself, or an AnnotationError when it contradicts ``layout_class``."""
        if label.body_class != layout_class:
            what = f"class {name!r} ({label.body_class})" if name else f"class {label.body_class}"
            raise AnnotationError(
                f"{what} does not match the keypoint layout, which annotates a {layout_class}"
            )
        return label


def _label_for(family: str, what: str) -> ClassLabel:
    key = normalise_name(family)
    if key in ("human", "person"):
        return HUMAN
    if key in FAMILIES:
        return ClassLabel("quadruped", key)
    raise ValueError(f"{what}: {family!r} is not 'human' or one of {list(FAMILIES)}")

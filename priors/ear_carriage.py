"""Ear carriage: a mixture prior over the direction an ear points, relative to the head.

Why
---
A quadruped's ear carriage is bimodal or trimodal, not Gaussian: dogs' ears are pendant (drop,
folded) or pricked (erect), a few held semi-erect, rose or sideways. A unimodal prior (the
family shape Gaussian holds the carriage at its mean, the L2 pose prior at the shape's own)
settles on the mean of those modes, ears held out sideways ~35° below the horizontal: a carriage
almost no dog has. Where the ear tips are not labelled (occluded, held out, never annotated),
that is where the fit leaves them.

What
----
In the *head frame* of the shaped rest body — lateral axis from the right to the left ear base,
forward from the ear bases' midpoint to the nose, up = forward × lateral (the axes of DeMR's
body frame: +X left, +Y up, +Z forward) — each ear's unit direction ``d`` (ear joint -> ear
tip keypoint, rotated by the ear's local rotation; the right ear mirrored onto the left) has
the density of a von Mises-Fisher mixture

    p(d) = sum_k w_ck  kappa_k / (2 pi (1 - exp(-2 kappa_k)))  exp(kappa_k (mu_k . d - 1))

over the carriages :data:`CARRIAGES` (erect, drop, semi), with weights ``w_ck`` of the animal's
family ``c`` (:data:`FAMILY_CARRIAGE_WEIGHTS`). The energy is twice the negative log-likelihood
of both ears above the best value any carriage's mean direction reaches
(:meth:`EarCarriagePrior.nll_floor`), as the learned pose priors' (``priors.pose``).

The frame and the directions come from keypoints of the shaped rest body (ear bases, nose, ear
tips of the StanfordExtra-24 layout) and the ears' local rotations, so the prior means the same
on the built-in quadruped and on official SMAL files whatever their native rest frame, and it
follows the shape: a shape whose ears already hang pays nothing to keep them there.

The fitter evaluates it every silhouette iteration, so :meth:`EarCarriagePrior.forward` computes
the energy and its gradient (to the betas and the ear rotations) in closed form in one pass
(``_EarEnergy``); :meth:`EarCarriagePrior.reference_energy` is the same energy by autograd, which
the tests hold it to.

Where the numbers come from
---------------------------
- Mean directions: the generator's pendant (beagle, dachshund), pricked (German shepherd,
  chihuahua, cat, horse) and sideways (greyhound's rose ear, cattle) ears
  (``bodymodels.quadruped_gen.families``, authored from breed standards), measured in this head
  frame (``tests/test_ear_carriage.py`` checks each archetype lands on its carriage).
- Spread: ``kappa`` 6 (a circular SD of ~24°): ears move with attention and mood — pricked
  forward, laid back, relaxed — by 20-30° about their carriage.
- Dogs' weights: the carriage of each of the 120 breeds of the Stanford Dogs / StanfordExtra
  collection (:data:`STANFORD_DOGS_EAR_CARRIAGE`, from the breeds' FCI/AKC standards: pendant
  and folded ears are ``drop``; pricked ``erect``; rose, semi-erect and tipped ``semi``; breeds
  shown cropped in most photographs are counted as seen). Cats, horses and hippos prick their
  ears, cattle carry them sideways (pendulous in zebu breeds).

Use and measurements
--------------------
The fitter charges it on quadrupeds by default (``ClassSettings.ear_carriage`` 5e-3,
``--fit-quadruped-ear-carriage``; the figures are in that field's help), in the silhouette
stages only, and names every fit's nearest carriage in ``FitQuality.ear_carriage``.
- Why there: the keypoint stages choose the posture, and there the ears have no evidence when
  their tips are not labelled. Freed from the L2 prior in those stages, they changed which
  posture some real dogs ended in. The ears' outline is what shows their carriage.
- Where it helps: on real dogs, whose fitted shape rarely carries the ears as the dog does, it
  makes drop ears hang instead of splaying sideways (held-out ear tips of 12 StanfordExtra
  dogs, all of pendant- or fold-eared breeds).
- Where it does not: on the generator's own dogs the fitted shape already carries the ears as
  the true one does (pendant within 16°), and the prior pulls their semi carriages to drop.
- Pricked ears are not recovered with or without it: they stand above the head's outline,
  where the soft silhouette has no gradient, and turning a pendant ear erect is a shape change
  the ear joints' ranges do not allow. Setting the ears straight to each carriage's mean and
  scoring those by the silhouette (tried) did not recover them either: the erect one broke
  the ears' joint limits and the mask's ear regions are a few pixels of the crop.
- Tried and not kept: a drop carriage hanging along the camera's down (the head's world
  rotation detached, so that a lowered head carries pendant ears forward). On the 12 dogs it
  was neutral in float32 (held-out PCK median 0.708 either way) and worse in float64 (0.708
  against 0.729); the Weimaraner whose ears it was meant for is fitted with its head turned
  away from the camera, which no ear carriage mends. Detaching the betas from the ear energy
  was worse too (float64 0.681-0.701): the shape's ear vectors follow the prior.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from bodymodels.model import BodyModel
from priors.closed_form import first_order_only

__all__ = [
    "CARRIAGES",
    "FAMILY_CARRIAGE_WEIGHTS",
    "STANFORD_DOGS_EAR_CARRIAGE",
    "EarCarriage",
    "EarCarriagePrior",
    "carriage_census",
    "ear_carriage_prior_for_model",
]

log = logging.getLogger(__name__)

#: Keypoint layout whose ear bases, nose and ear tips define the head frame and the ears.
EAR_LAYOUT = "stanford_extra24"
#: Indices in :data:`EAR_LAYOUT`: left / right ear base, nose, left / right ear tip.
_LEFT_BASE, _RIGHT_BASE, _NOSE, _LEFT_TIP, _RIGHT_TIP = 14, 15, 16, 18, 19


@dataclass(frozen=True)
class EarCarriage:
    """One carriage of the mixture.

    Attributes:
        name: ``erect``, ``drop`` or ``semi``.
        direction: (3,) unit direction of the left ear (base -> tip) in the head frame
            (+X out to the left, +Y up, +Z forward towards the nose).
        kappa: von Mises-Fisher concentration (1/rad² near the mean).
    """

    name: str
    direction: tuple[float, float, float]
    kappa: float


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(x * x for x in v))
    return tuple(x / n for x in v)  # type: ignore[return-value]


#: Concentration of every carriage: a circular SD of ~24° (module docstring).
CARRIAGE_KAPPA = 6.0
#: The carriages, in the head frame of the left ear (module docstring: their sources).
CARRIAGES: tuple[EarCarriage, ...] = (
    EarCarriage("erect", _unit((0.35, 0.65, -0.68)), CARRIAGE_KAPPA),
    EarCarriage("drop", _unit((0.42, -0.87, 0.25)), CARRIAGE_KAPPA),
    EarCarriage("semi", _unit((0.96, -0.15, 0.02)), CARRIAGE_KAPPA),
)

#: Ear carriage of each breed of the Stanford Dogs collection (ImageNet's 120 dog synsets, the
#: breeds StanfordExtra annotates), from the breed standards (module docstring).
STANFORD_DOGS_EAR_CARRIAGE: dict[str, str] = {
    "Chihuahua": "erect", "Japanese_spaniel": "drop", "Maltese_dog": "drop",
    "Pekinese": "drop", "Shih-Tzu": "drop", "Blenheim_spaniel": "drop", "papillon": "erect",
    "toy_terrier": "erect", "Rhodesian_ridgeback": "drop", "Afghan_hound": "drop",
    "basset": "drop", "beagle": "drop", "bloodhound": "drop", "bluetick": "drop",
    "black-and-tan_coonhound": "drop", "Walker_hound": "drop", "English_foxhound": "drop",
    "redbone": "drop", "borzoi": "semi", "Irish_wolfhound": "semi",
    "Italian_greyhound": "semi", "whippet": "semi", "Ibizan_hound": "erect",
    "Norwegian_elkhound": "erect", "otterhound": "drop", "Saluki": "drop",
    "Scottish_deerhound": "semi", "Weimaraner": "drop", "Staffordshire_bullterrier": "semi",
    "American_Staffordshire_terrier": "semi", "Bedlington_terrier": "drop",
    "Border_terrier": "drop", "Kerry_blue_terrier": "drop", "Irish_terrier": "drop",
    "Norfolk_terrier": "drop", "Norwich_terrier": "erect", "Yorkshire_terrier": "erect",
    "wire-haired_fox_terrier": "drop", "Lakeland_terrier": "drop", "Sealyham_terrier": "drop",
    "Airedale": "drop", "cairn": "erect", "Australian_terrier": "erect",
    "Dandie_Dinmont": "drop", "Boston_bull": "erect", "miniature_schnauzer": "drop",
    "giant_schnauzer": "drop", "standard_schnauzer": "drop", "Scotch_terrier": "erect",
    "Tibetan_terrier": "drop", "silky_terrier": "erect", "soft-coated_wheaten_terrier": "drop",
    "West_Highland_white_terrier": "erect", "Lhasa": "drop", "flat-coated_retriever": "drop",
    "curly-coated_retriever": "drop", "golden_retriever": "drop", "Labrador_retriever": "drop",
    "Chesapeake_Bay_retriever": "drop", "German_short-haired_pointer": "drop",
    "vizsla": "drop", "English_setter": "drop", "Irish_setter": "drop", "Gordon_setter": "drop",
    "Brittany_spaniel": "drop", "clumber": "drop", "English_springer": "drop",
    "Welsh_springer_spaniel": "drop", "cocker_spaniel": "drop", "Sussex_spaniel": "drop",
    "Irish_water_spaniel": "drop", "kuvasz": "drop", "schipperke": "erect",
    "groenendael": "erect", "malinois": "erect", "briard": "drop", "kelpie": "erect",
    "komondor": "drop", "Old_English_sheepdog": "drop", "Shetland_sheepdog": "semi",
    "collie": "semi", "Border_collie": "semi", "Bouvier_des_Flandres": "drop",
    "Rottweiler": "drop", "German_shepherd": "erect", "Doberman": "erect",
    "miniature_pinscher": "erect", "Greater_Swiss_Mountain_dog": "drop",
    "Bernese_mountain_dog": "drop", "Appenzeller": "drop", "EntleBucher": "drop",
    "boxer": "drop", "bull_mastiff": "drop", "Tibetan_mastiff": "drop",
    "French_bulldog": "erect", "Great_Dane": "drop", "Saint_Bernard": "drop",
    "Eskimo_dog": "erect", "malamute": "erect", "Siberian_husky": "erect",
    "affenpinscher": "erect", "basenji": "erect", "pug": "drop", "Leonberg": "drop",
    "Newfoundland": "drop", "Great_Pyrenees": "drop", "Samoyed": "erect",
    "Pomeranian": "erect", "chow": "erect", "keeshond": "erect", "Brabancon_griffon": "semi",
    "Pembroke": "erect", "Cardigan": "erect", "toy_poodle": "drop", "miniature_poodle": "drop",
    "standard_poodle": "drop", "Mexican_hairless": "erect", "dingo": "erect", "dhole": "erect",
    "African_hunting_dog": "erect",
}  # fmt: skip

#: Smallest weight a carriage gets in any family (a rare carriage stays possible).
MIN_CARRIAGE_WEIGHT = 0.02


def carriage_census(table: dict[str, str]) -> tuple[float, ...]:
    """Fractions of the entries of ``table`` (breed -> carriage name) in :data:`CARRIAGES` order,
    each raised to at least :data:`MIN_CARRIAGE_WEIGHT` and renormalised."""
    names = [c.name for c in CARRIAGES]
    unknown = sorted(set(table.values()) - set(names))
    if unknown:
        raise ValueError(f"unknown ear carriages {unknown}; choose from {names}")
    counts = np.array([sum(v == n for v in table.values()) for n in names], dtype=np.float64)
    frac = np.maximum(counts / counts.sum(), MIN_CARRIAGE_WEIGHT)
    return tuple(float(x) for x in frac / frac.sum())


#: Carriage weights (erect, drop, semi) per family of the quadruped shape priors; a family not
#: listed (and an unknown one) takes the carriage that fits best of all families' weights.
FAMILY_CARRIAGE_WEIGHTS: dict[str, tuple[float, float, float]] = {
    "dog": carriage_census(STANFORD_DOGS_EAR_CARRIAGE),  # type: ignore[dict-item]
    "cat": (0.94, 0.03, 0.03),  # pricked; folds (Scottish fold) and laid-back ears are rare
    "horse": (0.94, 0.02, 0.04),  # pricked, laid back when relaxed or annoyed
    "cow": (0.04, 0.16, 0.80),  # held sideways; pendulous in zebu breeds
    "hippo": (0.94, 0.02, 0.04),  # small pricked ears
}


class EarCarriagePrior(torch.nn.Module):
    """The ear-carriage mixture of one body model (module docstring).

    Build it with :func:`ear_carriage_prior_for_model`. Buffers follow the model's dtype.

    Args:
        ear_joints: (2,) indices of the left and right ear joints.
        rest_template: (7,3) rest positions, metres, in the model's native rest frame, of the
            left / right ear base keypoint, the nose, the left / right ear tip keypoint, the
            left / right ear joint, at betas zero.
        rest_dirs: (7,3,S) their change per unit of each beta.
        family_names: names of the shape prior's classes, in class-index order (weights per
            :data:`FAMILY_CARRIAGE_WEIGHTS`); empty: one row, the dog's weights.
        dtype: buffer dtype.
    """

    def __init__(
        self,
        ear_joints: tuple[int, int],
        rest_template: torch.Tensor,
        rest_dirs: torch.Tensor,
        family_names: tuple[str, ...] = (),
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        self.ear_joints = (int(ear_joints[0]), int(ear_joints[1]))
        self.family_names = tuple(family_names)
        self.carriage_names = tuple(c.name for c in CARRIAGES)
        rows = [FAMILY_CARRIAGE_WEIGHTS.get(n) for n in self.family_names] or [
            FAMILY_CARRIAGE_WEIGHTS["dog"]
        ]
        known = [r for r in rows if r is not None]
        fallback = np.max(np.array(known or [FAMILY_CARRIAGE_WEIGHTS["dog"]]), axis=0)
        w = np.array([r if r is not None else fallback / fallback.sum() for r in rows])
        kappa = np.array([c.kappa for c in CARRIAGES])
        # log of w_ck kappa_k / (2 pi (1 - exp(-2 kappa_k))): the density at each mean direction
        log_norm = np.log(kappa) - np.log(2 * np.pi) - np.log1p(-np.exp(-2 * kappa))
        self.register_buffer("rest_template", torch.as_tensor(rest_template, dtype=dtype))
        self.register_buffer("rest_dirs", torch.as_tensor(rest_dirs, dtype=dtype))
        self.register_buffer(
            "mu", torch.tensor([c.direction for c in CARRIAGES], dtype=dtype)
        )  # (K,3)
        self.register_buffer("kappa", torch.as_tensor(kappa, dtype=dtype))
        self.register_buffer("log_coef", torch.as_tensor(np.log(w) + log_norm, dtype=dtype))
        #: (2,3) signs that mirror the right ear's head-frame direction onto the left
        self.register_buffer(
            "mirror", torch.tensor([[1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]], dtype=dtype)
        )
        # the head frame's and the ears' raw vectors are linear in the betas: lateral (left -
        # right ear base), forward (nose - ear bases' midpoint), left / right ear joint -> tip
        comb = torch.tensor(
            [
                [1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                [-0.5, -0.5, 1.0, 0.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0],
                [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0],
            ],
            dtype=dtype,
        )
        self.register_buffer("vec_template", (comb @ self.rest_template).reshape(12))
        self.register_buffer(
            "vec_dirs", torch.einsum("vp,pcs->vcs", comb, self.rest_dirs).reshape(12, -1)
        )
        self._floor = self._nll_floor_rows()  # (C,) python floats
        self.register_buffer("floor", torch.tensor(self._floor, dtype=dtype))  # (C,)

    # ------------------------------------------------------------------ geometry
    def _vectors_and_frame(self, betas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,4,3) the raw vectors (lateral, forward, left / right ear joint -> tip) of shapes
        (B,S') and (B,3,3) the head frame, rows the head's axes (+X left, +Y up, +Z forward)
        in the model's native rest frame."""
        f = _head_frame(self, betas)
        return f.q, f.frame

    def directions(self, betas: torch.Tensor, ear_rotations: torch.Tensor) -> torch.Tensor:
        """(B,2,3) unit direction of each ear in the head frame, the right ear mirrored onto
        the left (+X out, +Y up, +Z forward).

        Args:
            betas: (B,S') shape coefficients.
            ear_rotations: (B,2,3,3) local rotations of the left and right ear joints (in the
                model's native joint frames, as the model's ``pose`` takes them).
        """
        q, frame = self._vectors_and_frame(betas)
        d = _normalise((ear_rotations @ q[:, 2:, :, None])[..., 0])  # ear joint -> tip
        return (d @ frame.transpose(1, 2)) * self.mirror  # (B,2,3), the right ear's X negated

    # ------------------------------------------------------------------ density
    def _component_log_density(self, h: torch.Tensor) -> torch.Tensor:
        """(B,2,C,K) ``log w_ck f_k(d)`` of head-frame directions (B,2,3)."""
        cos = h @ self.mu.T  # (B,2,K)
        return self.log_coef[None, None] + (self.kappa * (cos - 1.0))[:, :, None]

    def _nll_floor_rows(self) -> list[float]:
        with torch.no_grad():
            # each carriage's mean direction as a batch of one-ear rows: logp (K,1,C)
            logp = torch.logsumexp(self._component_log_density(self.mu[:, None, :]), -1)
        # the two-ear NLL floor of class c: both ears at the best of those directions
        return [float(-2.0 * logp[:, 0, c].max()) for c in range(logp.shape[-1])]

    def nll_floor(self) -> list[float]:
        """(C,) the two-ear NLL of each class at the best carriage mean (its energy's zero)."""
        return list(self._floor)

    def forward(
        self,
        betas: torch.Tensor,
        ear_rotations: torch.Tensor,
        classes: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B,) twice the two-ear negative log-likelihood above the class's floor.

        Value and gradient (to the betas and the ear rotations) are computed in closed form
        (:class:`_EarEnergy`), equal to :meth:`reference_energy`'s.

        Args:
            betas: (B,S') shape coefficients.
            ear_rotations: (B,2,3,3) local rotations of the ear joints (model's joint frames).
            classes: (B,) long shape-prior class of each row (-1: unknown, the class that fits
                best); None: class 0.
        """
        return _EarEnergy.apply(betas, ear_rotations, classes, self)

    def reference_energy(
        self,
        betas: torch.Tensor,
        ear_rotations: torch.Tensor,
        classes: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`forward` by autograd through :meth:`directions` (slower): the reference the
        tests hold it to."""
        h = self.directions(betas, ear_rotations)
        logp = torch.logsumexp(self._component_log_density(h), dim=-1)  # (B,2,C)
        return _select_class(-2.0 * (logp.sum(1) + self.floor), classes)

    def classify(self, betas: torch.Tensor, ear_rotations: torch.Tensor) -> list[str]:
        """The carriage both ears are closest to (largest summed ``kappa mu . d``), per row."""
        with torch.no_grad():
            return self.nearest_carriage(self.directions(betas, ear_rotations))

    def nearest_carriage(self, directions: torch.Tensor) -> list[str]:
        """:meth:`classify` of head-frame directions (B,2,3) already computed
        (:meth:`directions`)."""
        score = (self.kappa * (directions @ self.mu.T)).sum(1)  # (B,K)
        return [self.carriage_names[int(k)] for k in score.argmax(-1)]


class _HeadFrame(NamedTuple):
    """The head frame of some shapes and what its gradient needs (:func:`_head_frame`)."""

    q: torch.Tensor  # (B,4,3) lateral q0, forward q1, left / right ear joint -> tip
    lat: torch.Tensor  # (B,3) q0 / |q0|
    fw: torch.Tensor  # (B,3) w / |w|, w = q1 - (q1 . lat) lat
    n0: torch.Tensor  # (B,1) |q0|
    c1: torch.Tensor  # (B,1) q1 . lat
    nw: torch.Tensor  # (B,1) |w|
    frame: torch.Tensor  # (B,3,3) rows lat, fw x lat, fw


def _head_frame(prior: EarCarriagePrior, betas: torch.Tensor) -> _HeadFrame:
    """The raw vectors of shapes (B,S') (linear in the betas) and the head frame built from
    them (+X left, +Y up, +Z forward, in the model's native rest frame)."""
    q = torch.addmm(prior.vec_template, betas, prior.vec_dirs[:, : betas.shape[-1]].T)
    q = q.view(-1, 4, 3)
    n0 = q[:, 0].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    lat = q[:, 0] / n0
    c1 = (q[:, 1] * lat).sum(-1, keepdim=True)
    w = q[:, 1] - c1 * lat
    nw = w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    fw = w / nw
    frame = torch.stack([lat, torch.linalg.cross(fw, lat, dim=-1), fw], dim=1)
    return _HeadFrame(q, lat, fw, n0, c1, nw, frame)


def _select_class(energy: torch.Tensor, classes: torch.Tensor | None) -> torch.Tensor:
    """(B,) each row's class's energy of (B,C) ``energy`` (-1: the lowest; None: class 0)."""
    if classes is None:
        return energy[:, 0]
    e = energy.gather(1, classes.clamp(0, energy.shape[1] - 1)[:, None])[:, 0]
    return torch.where(classes >= 0, e, energy.min(-1).values)


class _EarEnergy(torch.autograd.Function):
    """:meth:`EarCarriagePrior.forward` and its gradient with respect to the betas and the ear
    rotations, computed together without an autograd graph: the mixture, the head frame and the
    ear vectors have closed-form gradients, and a graph of their ~60 small operations cost more
    per call than the rest of the prior terms together.

    Forward, per row: the raw vectors ``q = T + D beta`` (lateral ``q0``, forward ``q1``, ear
    vectors ``v_e``), ``l = q0/|q0|``, ``w = q1 - (q1.l) l``, ``f = w/|w|``, ``p = f x l``
    (the head frame ``F``, rows ``l, p, f``), ``u_e = R_e v_e``, ``d_e = u_e/|u_e|``,
    ``h_e = m_e * (F d_e)`` (mirror ``m_e``) and ``E = -2 sum_e log sum_k exp(a_ck + kappa_k
    (mu_k . h_e - 1)) - 2 floor_c``. Backward, by the chain rule through those steps:
    ``dE/dh_e = -2 sum_k r_ek kappa_k mu_k`` (``r`` the components' responsibilities in the
    row's class); ``dE/dF = sum_e (m_e * dE/dh_e) d_e^T``; ``dE/du_e = (I - d_e d_e^T) F^T
    (m_e * dE/dh_e) / |u_e|``, ``dE/dR_e = dE/du_e v_e^T``, ``dE/dv_e = R_e^T dE/du_e``; the
    cross product adds ``l x g_p`` to ``g_f`` and ``g_p x f`` to ``g_l``; then
    ``g_w = (I - f f^T) g_f / |w|``, ``dE/dq1 = g_w - l (l.g_w)``, ``g_l -= (q1.l) g_w +
    (l.g_w) q1``, ``dE/dq0 = (I - l l^T) g_l / |q0|``, and ``dE/dbeta = D^T dE/dq``.
    """

    @staticmethod
    def forward(ctx, betas, ear_rotations, classes, prior):  # noqa: D102
        hf = _head_frame(prior, betas)
        q1, vectors, lat, fw, frame = hf.q[:, 1], hf.q[:, 2:], hf.lat, hf.fw, hf.frame
        n0, c1, nw = hf.n0, hf.c1, hf.nw
        u = (ear_rotations @ vectors[..., None])[..., 0]  # (B,2,3)
        norm = u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        d = u / norm
        h = (d @ frame.transpose(1, 2)) * prior.mirror  # (B,2,3)
        lp = prior._component_log_density(h)  # (B,2,C,K)
        lse = torch.logsumexp(lp, dim=-1)  # (B,2,C)
        energy_all = -2.0 * (lse.sum(1) + prior.floor)  # (B,C)
        if classes is None:
            cls = torch.zeros(u.shape[0], dtype=torch.long, device=u.device)
        else:
            cls = torch.where(classes >= 0, classes, energy_all.argmin(-1))
        rows = torch.arange(u.shape[0], device=u.device)
        resp = torch.exp(lp[rows, :, cls] - lse[rows, :, cls, None])  # (B,2,K)
        dh = ((-2.0 * resp * prior.kappa) @ prior.mu) * prior.mirror  # m * dE/dh (B,2,3)
        dd = dh @ frame  # F^T (m * dE/dh), as rows
        du = (dd - d * (d * dd).sum(-1, keepdim=True)) / norm
        d_rot = du[..., :, None] * vectors[..., None, :]  # (B,2,3,3)
        d_vec = (ear_rotations.transpose(-1, -2) @ du[..., None])[..., 0]  # (B,2,3)
        g = dh.transpose(1, 2) @ d  # dE/dF (B,3,3), rows: g_l, g_p, g_f
        g_l = g[:, 0] + torch.linalg.cross(g[:, 1], fw, dim=-1)
        g_f = g[:, 2] + torch.linalg.cross(lat, g[:, 1], dim=-1)
        g_w = (g_f - fw * (fw * g_f).sum(-1, keepdim=True)) / nw
        lg = (lat * g_w).sum(-1, keepdim=True)
        d_q1 = g_w - lat * lg
        g_l = g_l - c1 * g_w - lg * q1
        d_q0 = (g_l - lat * (lat * g_l).sum(-1, keepdim=True)) / n0
        d_q = torch.cat([d_q0, d_q1, d_vec.flatten(1)], dim=1)  # (B,12)
        ctx.save_for_backward(d_q @ prior.vec_dirs[:, : betas.shape[-1]], d_rot)
        return energy_all.gather(1, cls[:, None])[:, 0]

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        first_order_only("EarCarriagePrior.forward", "EarCarriagePrior.reference_energy")
        d_betas, d_rot = ctx.saved_tensors
        return grad[:, None] * d_betas, grad[:, None, None, None] * d_rot, None, None


def _normalise(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def ear_carriage_prior_for_model(
    model: BodyModel, family_names: tuple[str, ...] = ()
) -> EarCarriagePrior | None:
    """The ear-carriage prior of ``model``, or None when it has no ``LEar``/``REar`` joints or
    no StanfordExtra-24 keypoints for the ear bases, nose and ear tips (a human, a model
    without ears).

    Args:
        model: the body model.
        family_names: the shape prior's class names (``ClassShapePrior.class_names``), so that
            each class gets its family's carriage weights.
    """
    names = [n.lower() for n in model.joint_names]
    if "lear" not in names or "rear" not in names or EAR_LAYOUT not in model.layouts:
        return None
    defined = model.keypoint_defined(EAR_LAYOUT)
    kps = (_LEFT_BASE, _RIGHT_BASE, _NOSE, _LEFT_TIP, _RIGHT_TIP)
    if not bool(defined[list(kps)].all()):
        log.info("%s: no ear-carriage prior (its ear or nose keypoints are undefined)", model.name)
        return None
    ears = (names.index("lear"), names.index("rear"))
    jw, vw = (torch.as_tensor(np.asarray(a), dtype=torch.float64)[list(kps)]
              for a in model.data.keypoint_regressors[EAR_LAYOUT])  # (5,J), (5,V)  # fmt: skip
    v_t, v_d = model.v_template.detach().double(), model.shapedirs.detach().double()
    j_t, j_d = model.j_template.detach().double(), model.j_shapedirs.detach().double()
    kp_t = jw @ j_t + vw @ v_t  # (5,3)
    kp_d = torch.einsum("kj,jcs->kcs", jw, j_d) + torch.einsum("kv,vcs->kcs", vw, v_d)
    template = torch.cat([kp_t, j_t[list(ears)]], dim=0)  # (7,3)
    dirs = torch.cat([kp_d, j_d[list(ears)]], dim=0)  # (7,3,S)
    return EarCarriagePrior(ears, template, dirs, tuple(family_names), model.v_template.dtype)

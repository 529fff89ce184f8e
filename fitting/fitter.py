"""The staged, batched SMPLify-style fitter.

Stages, for ``B`` independent instances fitted together:

1. **Rigid** — for each of ``N`` yaw hypotheses (the body upright, turned by ``360k/N``
   degrees: facing the camera, side-on both ways, from behind…), a closed-form depth and
   position from the spread of the torso keypoints, then Adam on root orientation and
   translation against the torso/head keypoints. The hypotheses cover the front/back and
   left/right flips that trap single-start fitters. (nlopt's derivative-free global search,
   CRS2 then BOBYQA with 3000 evaluations, reaches lower rigid objectives but costs ~1.4 s per
   instance against ~5 ms here and does not flip less; ``bench/bench_rigid.py``.) Humans
   also start from real poses: the motion-capture exemplars whose projections best match each
   instance's keypoints (``ClassSettings.exemplar_starts``, :mod:`fitting.exemplar_starts`),
   root and body pose both; quadrupeds from the posture library's clusters.
2. **Select** — a short pose+shape fit of every hypothesis; each instance keeps its
   ``keep_hypotheses`` lowest objectives (optionally adding shape restarts along its class
   prior's principal axes, ``ClassSettings.shape_hypothesis_axes``).
3. **Pose + shape** — robust keypoints, class-selective shape prior, pose prior (L2 on the
   local rotations, or a Gaussian/mixture from :mod:`priors` on the joints it covers) and
   joint-limit priors, on every kept problem. A learned prior may be annealed
   (``ClassSettings.learned_pose_prior_final``: humans): a final pose+shape stage at its
   lower final weight and, batched beside the strong-weight problems in the pose+shape stage,
   competing copies at the final weight with the body pose restarted (``anneal_compete``);
   every later stage and choice charges the final weight. The lowest final objective wins.
   With a mask (``ClassSettings.select_with_mask``) the problem that is lowest counting its
   silhouette terms goes on as well, and after stage 4 the lower full objective of the two.
4. **Silhouette** — for instances with a mask: discrete tail/ear alternatives scored first
   (:mod:`fitting.parts`), then the same objective plus the negative soft IoU and the
   mask-outline distance (:func:`fitting.silhouette.outline_term`), with the ear-carriage
   mixture (``ClassSettings.ear_carriage``) on the ears instead of the L2 prior: the ears'
   outline is the evidence on their carriage, and the posture is chosen before it.
5. **Sequence** — only for observations with ``sequence_ids``: the frames of each sequence
   take its mean shape (then fixed) and are refined together with the temporal term (squared
   acceleration of the 3D joints) added to their own objectives.

Instances never interact, except the frames of one sequence in stage 5: every other term is
per instance, the optimiser is elementwise (:class:`fitting.optim.BatchedAdam`), and converged
or failed instances are frozen (a sequence's frames together).

The free variables of all problems live in one :class:`fitting.state.FitState`; the prior
terms are :class:`fitting.prior_terms.FitPriors`'s; the discrete and late stages (annealing,
part and limb alternatives, sequences) are :class:`fitting.stages.FitterStages`'s.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fitting.alternatives import (
    default_postures,
    limb_chains,
    posture_classes,
    posture_exclusion,
    posture_runner_up,
    posture_starts,
    prune_starts,
)
from fitting.camera import BODY_TO_CAMERA, project_perspective
from fitting.config import LIMB_FLIP_STAGES, FitConfig
from fitting.exemplar_starts import ExemplarSearch, default_exemplars
from fitting.objective import (
    keypoint_term,
    torso_weights,
)
from fitting.optim import BatchedAdam, ConvergenceTracker
from fitting.parts import part_moves
from fitting.plausibility import plausibility
from fitting.prior_terms import FitPriors
from fitting.problem import BodyParams, FitQuality, Observations
from fitting.silhouette import CropGrid, hard_iou, make_crop_grid, outline_term, silhouette_term
from fitting.stages import POSE_VARS as _POSE_VARS
from fitting.stages import FitterStages
from fitting.state import FitState, take_rows
from priors.ear_carriage import ear_carriage_prior_for_model

__all__ = ["BodyFitter", "FitOutput", "yaw_hypotheses"]

log = logging.getLogger(__name__)

_MIN_DEPTH = 0.05  # metres: closest a body may be placed by the closed-form initialisation
#: ``FitQuality.posture`` of the plain yaw hypotheses (the rest pose: upright, standing) and of
#: a given initialisation (e.g. the regressor's).
REST_POSTURE, INIT_POSTURE, EXEMPLAR_POSTURE = "stand", "init", "exemplar"


def yaw_hypotheses(n: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(n,3,3) root rotations: upright, facing the camera, turned about the vertical by 360k/n°."""
    out = []
    for k in range(n):
        yaw = 2 * math.pi * k / n
        r = axis_angle_to_matrix(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64))
        out.append(r @ BODY_TO_CAMERA.double())
    return torch.stack(out).to(dtype)


@dataclass
class FitOutput:
    """Result of :meth:`BodyFitter.fit`.

    Attributes:
        params: fitted parameters, camera frame (failed instances keep their start values).
        quality: one record per instance.
        keypoints_2d: (B,K,2) projected model keypoints, pixels; NaN for keypoints of the
            layout the model does not define (e.g. ear bases on the 33-joint SMAL).
        keypoints_3d: (B,K,3) model keypoints, camera frame, metres; NaN likewise.
        joints_3d: (B,J,3) joints, camera frame, metres.
    """

    params: BodyParams
    quality: list[FitQuality]
    keypoints_2d: torch.Tensor
    keypoints_3d: torch.Tensor
    joints_3d: torch.Tensor

    def cpu(self) -> FitOutput:
        """The same result with every tensor on the CPU."""
        return FitOutput(
            self.params.to("cpu"),
            self.quality,
            self.keypoints_2d.cpu(),
            self.keypoints_3d.cpu(),
            self.joints_3d.cpu(),
        )


class BodyFitter(FitterStages):
    """Fits one body model to batches of observations in one keypoint layout.

    Args:
        model: the body model (its ``frame_rotation``, if any, is handled by the model).
        config: schedule and weights.
        shape_prior: a class-selective prior (``priors.ClassShapePrior``) over this model's
            betas, or None for a standard normal prior (betas ~ N(0, I)).
        joint_limits: a ``priors.JointLimitPrior`` for this model's joints, or None.
        pose_prior: a ``priors.PosePrior`` in this model's joint frames (e.g. learned from fits,
            ``priors.build.fit_pose_prior``; SMAL's walking prior; SMPLify's mixture), or None.
            The joints it covers are charged its energy (weight
            ``ClassSettings.learned_pose_prior`` of its class, else
            ``LossWeights.learned_pose_prior``) instead of the class's L2 pose prior; the
            others keep the L2 prior. It must leave the root (joint 0) out. Move it to the
            model's device first.
        postures: posture starts (:class:`fitting.alternatives.Posture`, e.g.
            ``priors.postures.posture_clusters(model)``) tried beside the yaw hypotheses, each
            at every yaw, keeping its ``ClassSettings.posture_yaws`` best yaws after the rigid
            stage; None: :func:`fitting.alternatives.default_postures` (sit, lie and lateral
            lying, and with ``ClassSettings.head_turn_starts`` standing with the head turned
            to either side, for SMAL-tree quadrupeds; none for humans); ``()``: the yaw
            hypotheses only. The winning start's name is recorded in ``FitQuality.posture``;
            starts of one name compete as one posture (``posture_classes``).
        exemplars: human motion-capture exemplar starts (:mod:`fitting.exemplar_starts`);
            None: the shipped default.
        ear_prior: a ``priors.ear_carriage.EarCarriagePrior`` of ``model`` charged instead of
            the L2 pose prior on the ears in the stages that fit the silhouette (the keypoint
            stages, which choose the posture, keep the L2 prior on them), None for none, or
            ``"default"``: the model's own
            (:func:`priors.ear_carriage.ear_carriage_prior_for_model`, weights of
            ``shape_prior``'s families) when ``ClassSettings.ear_carriage`` > 0 (the
            quadruped default) and the model has ears. Weighted by
            ``ClassSettings.ear_carriage``. Its energy (``FitQuality.ear_energy``) and the
            nearest carriage of every fit of a model with ears (``FitQuality.ear_carriage``)
            are recorded, with or without a mask.
    """

    def __init__(
        self,
        model: BodyModel,
        config: FitConfig | None = None,
        shape_prior=None,
        joint_limits=None,
        pose_prior=None,
        postures=None,
        exemplars=None,
        ear_prior="default",
    ) -> None:
        self.model = model
        self.config = config or FitConfig()
        self._class_cfg = self.config.class_settings(model.body_class)
        ears = ear_carriage_prior_for_model(  # in the model's dtype; None without ears
            model, tuple(getattr(shape_prior, "class_names", ()) or ())
        )
        if ear_prior == "default":
            ear_prior = ears if self._class_cfg.ear_carriage > 0 else None
        self.priors = FitPriors(
            model,
            shape_prior,
            joint_limits,
            pose_prior,
            self._class_cfg.learned_pose_robust,
            ear_prior,
        )
        #: the ear model that names each fit's carriage (``FitQuality.ear_carriage``), whether
        #: or not its prior is charged
        self._ear_record = self.priors.ear_prior or ears
        self.dtype = model.v_template.dtype
        self._parts = part_moves(model)
        self._pose_weight = self._class_cfg.pose_prior
        lw = self._class_cfg.joint_limits
        self._limit_weight = self.config.weights.joint_limits if lw is None else lw
        sw = self._class_cfg.shape_prior
        self._shape_weight = self.config.weights.shape_prior if sw is None else sw
        if postures is None:
            postures = default_postures(model, head_turns=self._class_cfg.head_turn_starts)
        self.postures = list(postures)
        #: (P+1,) the posture class of each start group (head-turned stands are stands)
        self._posture_class = posture_classes(self.postures, REST_POSTURE)
        self._flip_bones = tuple(self._class_cfg.limb_flips)
        self._limb_chains = limb_chains(model, self._flip_bones)
        stage = self._class_cfg.limb_flip_stage
        if stage not in LIMB_FLIP_STAGES:
            raise ValueError(f"limb_flip_stage {stage!r}: choose from {LIMB_FLIP_STAGES}")
        self._flip_stages = stage.split("+") if self._limb_chains else []
        self._exemplars = None
        if self._class_cfg.exemplar_starts > 0:
            ex = default_exemplars(model) if exemplars is None else exemplars
            self._exemplars = None if ex is None else ExemplarSearch(model, ex)

    @property
    def learned_pose_weight(self) -> float:
        """Weight of the learned pose prior in the stages that decide the pose (selection,
        pose+shape): the class's setting, else the shared one."""
        w = self._class_cfg.learned_pose_prior
        return self.config.weights.learned_pose_prior if w is None else w

    @property
    def learned_pose_weight_final(self) -> float:
        """Weight of the learned pose prior in the final refinement (the final keypoint stage,
        the silhouette and sequence stages, the reported objective):
        ``ClassSettings.learned_pose_prior_final``, unset: :attr:`learned_pose_weight`."""
        w = self._class_cfg.learned_pose_prior_final
        return self.learned_pose_weight if w is None else w

    @property
    def _annealing(self) -> bool:
        """Whether the learned prior's final weight differs from its strong one."""
        return (
            self.priors.pose_prior is not None
            and self.learned_pose_weight_final != self.learned_pose_weight
        )

    @property
    def shape_prior(self):
        """The class-selective shape prior (or None), :attr:`priors` ``.shape_prior``."""
        return self.priors.shape_prior

    @property
    def joint_limits(self):
        """The joint-limit prior (or None)."""
        return self.priors.joint_limits

    @property
    def pose_prior(self):
        """The learned pose prior in the fitter's dtype (or None)."""
        return self.priors.pose_prior

    # ------------------------------------------------------------------ energy
    def _energy(
        self,
        st: FitState,
        tg: dict,
        kp_weight: torch.Tensor,
        *,
        priors: bool,
        grid: CropGrid | None = None,
    ) -> tuple[torch.Tensor, dict]:
        cfg, w = self.config, self.config.weights
        rot, transl = st.rotations(), st.transl()
        focal = st.focal
        if grid is None:
            kp3d, _ = self.model.keypoints(tg["layout"], st.betas, rot, transl)
        else:
            out = self.model(st.betas, rot, transl)
            kp3d = out.keypoints(tg["layout"])
        px, _ = project_perspective(kp3d, focal, tg["principal"])
        terms = {
            "keypoints": keypoint_term(
                px, tg["keypoints"], tg["confidence"] * kp_weight, tg["scale"], cfg.gmof_sigma
            )
        }
        total = w.keypoints * terms["keypoints"]
        if priors:
            pr = self.priors
            terms["shape"] = pr.shape_energy(st.betas, tg["class_index"], tg["class_probs"])
            terms.update(pr.pose_terms(st.body_aa))
            terms["limits"] = pr.limit_energy(st.body_aa, rot[:, 1:])
            total = (
                total
                + self._shape_weight * terms["shape"]
                + self._pose_weight * terms["pose"]
                + self._limit_weight * terms["limits"]
            )
            if "ears_l2" in terms:  # keypoint stages: the L2 prior; silhouette: the carriages
                if grid is None:
                    total = total + self._pose_weight * terms["ears_l2"]
                else:
                    c = (tg["class_index"], tg["class_probs"])
                    terms["ears"] = pr.ear_energy(st.betas, rot[:, 1:], *c)
                    total = total + self._class_cfg.ear_carriage * terms["ears"]
            if "learned_pose" in terms:  # the stage's weight (_fit sets it per stage)
                wl = tg.get("learned_pose_weight", self.learned_pose_weight)
                total = total + wl * terms["learned_pose"]
        if grid is not None:
            vpx, depth = project_perspective(out.vertices, focal, tg["principal"])
            e_mask, mask_terms = self._mask_energy(vpx, depth, grid)
            terms.update(mask_terms)
            total = total + e_mask
        return total, terms

    def _mask_energy(
        self, vpx: torch.Tensor, depth: torch.Tensor, grid: CropGrid
    ) -> tuple[torch.Tensor, dict]:
        """Weighted silhouette and outline terms (B,) of projected vertices (B,V,2) pixels with
        depths (B,V) metres against the grids' masks, and the unweighted terms."""
        cfg, w = self.config, self.config.weights
        terms = {
            "silhouette": silhouette_term(vpx, depth, self.model.faces, grid, cfg.silhouette_sigma)
        }
        total = w.silhouette * terms["silhouette"]
        if self._class_cfg.outline > 0:
            terms["outline"] = outline_term(vpx, depth, grid, cfg.outline_sigma)
            total = total + self._class_cfg.outline * terms["outline"]
        return total, terms

    def _optimise(
        self,
        st: FitState,
        tg: dict,
        names: tuple[str, ...],
        lr: float,
        iters: int,
        kp_weight: torch.Tensor | None = None,
        priors: bool = True,
        grid: CropGrid | None = None,
        energy=None,
        groups: torch.Tensor | None = None,
    ) -> ConvergenceTracker:
        """Adam on the columns ``names`` of every active problem.

        ``energy(st) -> (N,)`` overrides the default objective (:meth:`_energy` with
        ``kp_weight``, ``priors`` and ``grid``). ``groups`` (N,) long: coupled rows (frames of
        a sequence) stop together, once every row of their group has converged.
        """
        if energy is None:

            def energy(s: FitState) -> torch.Tensor:
                return self._energy(s, tg, kp_weight, priors=priors, grid=grid)[0]

        n = st.x.shape[0]
        st.x = st.x.detach().clone().requires_grad_(True)
        lrs = lr * st.column_mask(names).to(st.x.dtype)
        lrs[st.slices["betas"]] *= self.config.shape_step_factor
        opt = BatchedAdam([st.x], [lrs], state=[st.adam])
        tracker = ConvergenceTracker(
            n, self.config.convergence_window, self.config.convergence_tol, device=st.x.device
        )
        active = tg["active"].clone()
        for it in range(iters):
            if not active.any():
                break
            opt.zero_grad()
            e = energy(st)
            e = torch.where(active, e, torch.zeros_like(e))
            e.sum().backward()
            opt.step(active)
            tracker.update(it, e, active)
            done = tracker.converged
            if groups is not None:
                waiting = torch.zeros(int(groups.max()) + 1, dtype=torch.long)
                waiting.index_add_(0, groups, (~done).long())
                done = waiting[groups] == 0
            active = active & ~done
        st.x = st.x.detach()
        st.adam = opt.state[0]
        return tracker

    def _starts(self, with_init: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The starts of every instance: root rotations (H,3,3) camera frame, local poses
        (H,J-1,3) and (H',) long posture group (0: the yaw hypotheses and a given start; k: the
        k-th posture), ``H' = H + 1`` with a given start (it comes first and takes its own
        root and pose), ``H' = 1`` when it is the only start."""
        cfg, dt = self.config, self.dtype
        yaw = yaw_hypotheses(cfg.yaw_hypotheses, dt)
        roots = yaw
        body = torch.zeros(len(yaw), self.model.num_joints - 1, 3, dtype=dt)
        group = torch.zeros(len(yaw), dtype=torch.long)
        if self.postures and self._class_cfg.posture_yaws > 0:
            p_roots, p_body = posture_starts(self.postures, yaw, self.model.num_joints)
            roots, body = torch.cat([roots, p_roots]), torch.cat([body, p_body])
            k = torch.arange(1, len(self.postures) + 1).repeat_interleave(len(yaw))
            group = torch.cat([group, k])
        if with_init:
            # the learned start competes with the others unless told otherwise
            n = len(group) + 1 if cfg.init_with_hypotheses else 1
            group = torch.cat([torch.zeros(1, dtype=torch.long), group])[:n]
            body = torch.cat([body[:1], body])[:n]
        return roots, body, group

    def _posture_name(self, start: int, with_init: bool) -> str:
        """The posture of start ``start`` (:meth:`_starts` order)."""
        if with_init:
            if start == 0:
                return INIT_POSTURE
            start -= 1
        k = start // self.config.yaw_hypotheses
        postures = self.postures if self._class_cfg.posture_yaws > 0 else []
        if k > len(postures):
            return EXEMPLAR_POSTURE
        return REST_POSTURE if k == 0 else postures[k - 1].name

    def _rigid_energy(self, st: FitState, tg: dict, kp_weight: torch.Tensor):
        """The keypoint term as a function of the root rotation and translation only.

        With the body pose and shape fixed, the keypoints for root rotation ``R`` are
        ``R (p - j0) + j0 + t``, ``p`` the keypoints with an identity root and ``j0`` the root
        joint, so the rigid stage never re-runs the body model (exactly the same energy).
        """
        with torch.no_grad():
            n = st.x.shape[0]
            eye = torch.eye(3, dtype=st.x.dtype).expand(n, 1, 3, 3)
            rot = torch.cat([eye, axis_angle_to_matrix(st.body_aa)], dim=1)
            p, joints = self.model.keypoints(tg["layout"], st.betas, rot, None)
            j0 = joints[:, :1]
            local = p - j0
        conf = tg["confidence"] * kp_weight

        def energy(s: FitState) -> torch.Tensor:
            r = axis_angle_to_matrix(s.root_aa) @ s.root_hyp
            kp3d = local @ r.transpose(1, 2) + j0 + s.transl()[:, None]
            px, _ = project_perspective(kp3d, s.focal, tg["principal"])
            e = keypoint_term(px, tg["keypoints"], conf, tg["scale"], self.config.gmof_sigma)
            return self.config.weights.keypoints * e

        return energy

    # ------------------------------------------------------------------ init
    def _closed_form_placement(self, st: FitState, tg: dict, kp_weight: torch.Tensor) -> None:
        """Depth from the 2D/3D spread of the weighted keypoints, position from their centroid.

        With ``p`` the model keypoints before translation, centroid ``c3`` and xy-spread ``s3``,
        and the observed centroid ``c2`` and spread ``s2``: the centroid's depth is
        ``Z = f s3 / s2`` and the translation puts it on the ray through ``c2``.
        """
        with torch.no_grad():
            p, _ = self.model.keypoints(tg["layout"], st.betas, st.rotations(), None)
            w = tg["confidence"] * kp_weight
            wn = w / w.sum(-1, keepdim=True).clamp_min(1e-9)
            c2 = (wn[..., None] * tg["keypoints"]).sum(1)
            c3 = (wn[..., None] * p).sum(1)
            s2 = (wn * ((tg["keypoints"] - c2[:, None]) ** 2).sum(-1)).sum(-1).sqrt()
            s3 = (wn * ((p[..., :2] - c3[:, None, :2]) ** 2).sum(-1)).sum(-1).sqrt()
            f = st.focal
            z = (f * s3 / s2.clamp_min(1e-6)).clamp_min(_MIN_DEPTH)
            st.set("txy", (c2 - tg["principal"]) * (z / f)[:, None] - c3[:, :2])
            st.set("log_tz", (z - c3[:, 2]).clamp_min(_MIN_DEPTH).log())

    # ------------------------------------------------------------------ main
    def fit(
        self, obs: Observations, init: BodyParams | None = None, keep_translation: bool = False
    ) -> FitOutput:
        """Fit every instance of ``obs``.

        Args:
            obs: observations in the model's keypoint layout ``obs.layout``.
            init: optional initial parameters (e.g. the regressor's): an extra hypothesis that
                competes with the yaw hypotheses (``config.init_with_hypotheses``), or the only
                start.
            keep_translation: start from ``init.transl`` instead of the closed-form placement.

        Returns:
            :class:`FitOutput` with a quality record per instance (failures included), on the
            CPU. The work runs on the model's device.
        """
        dev = self.model.v_template.device
        args = (obs.to(dev), None if init is None else init.to(dev), keep_translation)
        if dev.type == "cpu":  # the device context intercepts every torch call: skip it on CPU
            return self._fit(*args).cpu()
        with torch.device(dev):
            out = self._fit(*args)
        return out.cpu()

    def _fit(self, obs: Observations, init: BodyParams | None, keep_translation: bool) -> FitOutput:
        cfg, dt = self.config, self.dtype
        b = obs.batch_size
        if obs.layout not in self.model.layouts:
            raise KeyError(
                f"model {self.model.name!r} cannot regress layout {obs.layout!r}; "
                f"it has {self.model.layouts}"
            )
        kp = obs.keypoints.to(dt)
        conf = obs.confidence.to(dt).clone()
        finite = torch.isfinite(kp).all(-1)
        conf = torch.where(finite & (conf > 0), conf, torch.zeros_like(conf))
        conf = conf * self.model.keypoint_defined(obs.layout).to(dt)
        kp = torch.where(finite[..., None], kp, torch.zeros_like(kp))
        hw = obs.image_size.to(dt)
        principal = obs.principal_points().to(dt)
        focal = obs.focal.to(dt) if obs.focal is not None else cfg.focal_factor * hw.max(-1).values
        scale = obs.bbox[:, 2:].to(dt).max(-1).values
        quality = [FitQuality() for _ in range(b)]
        nvis = (conf > 0).sum(-1)
        valid = torch.ones(b, dtype=torch.bool)
        for i in range(b):
            reason = ""
            if nvis[i] < cfg.min_keypoints:
                reason = (
                    f"only {int(nvis[i])} usable keypoints (need {cfg.min_keypoints}); "
                    "NaN, unlabelled and held-out keypoints do not count"
                )
            elif not (torch.isfinite(scale[i]) and scale[i] > 0):
                reason = f"degenerate bounding box {obs.bbox[i].tolist()}"
            if reason:
                valid[i] = False
                quality[i] = FitQuality(status="failed", reason=reason)
        torso = torso_weights(_layout_names(obs.layout)).to(dt)
        ones = torch.ones_like(torso)

        # --- hypotheses ------------------------------------------------------------------
        vidx = torch.nonzero(valid).flatten()
        nb = len(vidx)
        params0 = self._start_params(obs, init, focal)
        if nb == 0:
            return self._output(obs, params0, quality, principal)
        roots, body_starts, group = self._starts(init is not None)
        hyps = roots[None].expand(nb, -1, -1, -1)
        if init is not None:  # the learned start replaces or joins the others
            hyps = torch.cat([axis_angle_to_matrix(init.pose[vidx, 0].to(dt))[:, None], hyps], 1)
            hyps = hyps[:, : len(group)]
        body_h = body_starts[None].expand(nb, -1, -1, -1)
        if self._exemplars is not None and (init is None or cfg.init_with_hypotheses):
            m = self._class_cfg.exemplar_starts
            ex_roots, ex_body, _ = self._exemplars.starts(obs.layout, kp[vidx], conf[vidx], m)
            hyps = torch.cat([hyps, ex_roots], 1)
            body_h = torch.cat([body_h, ex_body.to(dt)], 1)
            group = torch.cat([group, torch.zeros(ex_roots.shape[1], dtype=torch.long)])
        nh = hyps.shape[1]
        rep = vidx.repeat_interleave(nh)  # instance index of each problem
        cls = obs.class_index[rep] if obs.class_index is not None else None
        betas0 = self.priors.initial_betas(cls, len(rep))
        body0 = body_h.reshape(len(rep), -1, 3).clone()
        if init is not None:  # hypothesis 0 of each instance starts from the given parameters
            first = torch.arange(nb) * nh
            betas0[first] = init.betas[vidx].to(dt)
            body0[first] = init.pose[vidx, 1:].to(dt)
        st = FitState.pack(
            hyps.reshape(-1, 3, 3),
            torch.zeros(len(rep), 3, dtype=dt),
            body0,
            betas0,
            torch.zeros(len(rep), 2, dtype=dt),
            torch.zeros(len(rep), 1, dtype=dt),
            focal[rep].log(),
        )
        tg = {
            "layout": obs.layout,
            "keypoints": kp[rep],
            "confidence": conf[rep],
            "principal": principal[rep],
            "scale": scale[rep],
            "class_index": cls,
            "class_probs": obs.class_probs[rep].to(dt) if obs.class_probs is not None else None,
            "active": torch.ones(len(rep), dtype=torch.bool),
            "learned_pose_weight": self.learned_pose_weight,
        }
        # rigid fit on the trunk and head when enough of them are visible
        ntorso = ((tg["confidence"] * torso) > 0).sum(-1)
        kpw = torch.where((ntorso >= 3)[:, None], torso, ones)
        self._closed_form_placement(st, tg, kpw)
        if init is not None and keep_translation:
            first = torch.arange(nb) * nh
            txy, log_tz = st.get("txy").clone(), st.get("log_tz").clone()
            txy[first] = init.transl[vidx, :2].to(dt)
            log_tz[first] = init.transl[vidx, 2:].to(dt).clamp_min(_MIN_DEPTH).log()
            st.set("txy", txy)
            st.set("log_tz", log_tz)
        iters = torch.zeros(len(rep), dtype=torch.long)
        conv = torch.ones(len(rep), dtype=torch.bool)
        tr = self._optimise(
            st,
            tg,
            ("root_aa", "txy", "log_tz"),
            cfg.lr_rigid,
            self._class_cfg.rigid_iterations,
            energy=self._rigid_energy(st, tg, kpw),
        )
        iters += tr.iterations
        start_of = torch.arange(nh).expand(nb, nh)  # (nb,nh) start index of each problem
        if bool((group > 0).any()):  # posture starts: keep each posture's best yaws
            with torch.no_grad():
                e_rigid = self._rigid_energy(st, tg, kpw)(st)
            start_of = prune_starts(e_rigid.reshape(nb, nh), group, self._class_cfg.posture_yaws)
            pick = (torch.arange(nb)[:, None] * nh + start_of).flatten()
            st, iters, conv = st.index(pick), iters[pick], conv[pick]
            tg, rep = take_rows(tg, pick, len(rep)), rep[pick]
            nh = start_of.shape[1]
        tr = self._optimise(
            st,
            tg,
            _POSE_VARS,
            cfg.lr_pose,
            cfg.select_iterations,
            ones,
            priors=True,
        )
        iters += tr.iterations
        if "select" in self._flip_stages:
            self._choose_limb_flips(st, tg)

        # --- finish the best hypotheses (and shape restarts); the lowest objective wins ----
        has_mask = torch.tensor(
            [obs.masks[int(i)] is not None and bool(np.any(obs.masks[int(i)])) for i in vidx],
            dtype=torch.bool,
        )
        grid = None
        if has_mask.any() and cfg.silhouette_iterations > 0 and self._class_cfg.use_masks:
            sidx = torch.nonzero(has_mask).flatten()
            grid = make_crop_grid(
                obs.bbox[vidx[sidx]].to(dt),
                [obs.masks[int(vidx[i])] for i in sidx],
                cfg.silhouette_resolution,
                dt,
            )
            grid_of = torch.full((nb,), -1, dtype=torch.long)  # each instance's grid row
            grid_of[sidx] = torch.arange(len(sidx))
        with torch.no_grad():
            e, _ = self._energy(st, tg, ones, priors=True)
        keep = max(1, min(self._class_cfg.keep_hypotheses, nh))
        e = e.reshape(nb, nh)
        runner_up = None  # (nb,) the second-best posture's best problem, carried on too
        if bool((group > 0).any()):  # one posture goes on: the best counting the mask terms
            mask_e = None
            if grid is not None:
                mask_e = self._rows_mask_energy(st, tg, grid, grid_of, nh).reshape(nb, nh)
            classes = self._posture_class[group][start_of]  # (nb,nh) posture of each problem
            if self._class_cfg.posture_runner_up:
                runner_up = posture_runner_up(e, mask_e, classes)
            e = e + posture_exclusion(e, mask_e, classes)
            keep = max(1, min(keep, int(torch.isfinite(e).sum(-1).min())))
        top = e.topk(keep, dim=-1, largest=False).indices  # (nb,keep)
        if runner_up is not None:  # the runner-up posture's best (or, lacking one, the best)
            top = torch.cat([top, torch.where(runner_up >= 0, runner_up, top[:, 0])[:, None]], 1)
            keep += 1
        cls0, probs0 = tg["class_index"], tg["class_probs"]
        offsets = self.priors.shape_offsets(
            st.betas[torch.arange(nb) * nh + top[:, 0]],
            None if cls0 is None else cls0[::nh],
            None if probs0 is None else probs0[::nh],
            self._class_cfg.shape_hypothesis_axes,
            cfg.shape_hypothesis_sigma,
        )
        nalt = offsets.shape[1]  # shape restarts of each instance's best hypothesis
        top = torch.cat([top, top[:, :1].expand(nb, nalt)], dim=1)
        per = keep + nalt  # problems per instance
        pick = (torch.arange(nb)[:, None] * nh + top).flatten()
        st = st.index(pick)
        if nalt:
            betas = st.betas.reshape(nb, per, -1).clone()
            betas[:, keep:] += offsets
            st.set("betas", betas.reshape(nb * per, -1))
        iters, hyp = iters[pick], start_of.gather(1, top).flatten()
        tg = take_rows(tg, pick, len(rep))
        n_pose = self._class_cfg.pose_iterations
        st, tg, (iters, hyp), per, strong = self._with_competitors(
            st, tg, body0[pick], (iters, hyp), nb, per
        )
        tr = self._optimise(st, tg, _POSE_VARS, cfg.lr_pose, n_pose, ones, priors=True)
        iters += tr.iterations
        conv = tr.converged | (tr.iterations < n_pose)
        tg = self._final_refinement(st, tg, strong, iters, conv)
        with torch.no_grad():
            e, _ = self._energy(st, tg, ones, priors=True)
        e = e.reshape(nb, per)
        first = second = e.argmin(-1)
        if grid is not None and per > 1 and self._class_cfg.select_with_mask:
            # the problem that is best counting its silhouette terms is finished too
            mask_e = self._rows_mask_energy(st, tg, grid, grid_of, per).reshape(nb, per)
            second = (e + mask_e).argmin(-1)
        alt = torch.nonzero(second != first).flatten()  # instances finishing two problems
        n_alt = len(alt)
        pick = torch.cat([torch.arange(nb) * per + first, alt * per + second[alt]])
        st, iters, conv, best = st.index(pick), iters[pick], conv[pick], hyp[pick]
        tg = take_rows(tg, pick, nb * per)
        if "final" in self._flip_stages:
            self._choose_limb_flips(st, tg)

        # --- silhouette ------------------------------------------------------------------
        if grid is not None:
            rows = torch.cat([sidx, nb + torch.arange(n_alt)])
            rgrid = grid.index(torch.cat([torch.arange(len(sidx)), grid_of[alt]]))
            sub = st.index(rows)
            sub.reset_moments()
            stg = take_rows(tg, rows, nb + n_alt)
            names_sil = _POSE_VARS
            if cfg.optimise_focal:
                names_sil = names_sil + ("log_f",)
            if cfg.part_hypotheses and self._parts:
                self._choose_part_moves(sub, stg, rgrid)
            tr = self._optimise(
                sub,
                stg,
                names_sil,
                cfg.lr_silhouette,
                cfg.silhouette_iterations,
                ones,
                priors=True,
                grid=rgrid,
            )
            st.assign(rows, sub)
            iters[rows] += tr.iterations
            conv[rows] &= tr.converged | (tr.iterations < cfg.silhouette_iterations)
            if n_alt:  # the lower final objective, silhouette terms included, of the two
                both = torch.cat([alt, nb + torch.arange(n_alt)])
                with torch.no_grad():
                    e2, _ = self._energy(
                        st.index(both),
                        take_rows(tg, both, nb + n_alt),
                        ones,
                        priors=True,
                        grid=grid.index(grid_of[alt].repeat(2)),
                    )
                won = torch.nonzero(e2[n_alt:] < e2[:n_alt]).flatten()
                if len(won):
                    dst, src = alt[won], nb + won
                    st.assign(dst, st.index(src))
                    iters[dst], conv[dst], best[dst] = iters[src], conv[src], best[src]
        if n_alt:
            keep = torch.arange(nb)
            st, iters, conv, best = st.index(keep), iters[keep], conv[keep], best[keep]
            tg = take_rows(tg, keep, nb + n_alt)

        # --- sequences: one shape each, temporal smoothness --------------------------------
        if obs.sequence_ids is not None and cfg.sequence_iterations > 0:
            seq = obs.sequence_ids[vidx]
            sil = None if grid is None else (torch.nonzero(has_mask).flatten(), grid)
            tr = self._sequence_stage(st, tg, seq, sil)
            if tr is not None:
                iters += tr.iterations
                conv &= tr.converged | (tr.iterations < cfg.sequence_iterations)

        # --- results ---------------------------------------------------------------------
        with torch.no_grad():
            fitted = BodyParams(
                betas=st.betas,
                pose=torch.cat([matrix_to_axis_angle(st.rotations()[:, :1]), st.body_aa], dim=1),
                transl=st.transl(),
                focal=st.focal,
            )
            e, terms = self._energy(st, tg, ones, priors=True)
            maha = self.priors.moment_mahalanobis(st.betas, tg["class_index"], tg["class_probs"])
            ious = torch.full((nb,), float("nan"), dtype=torch.float64, device="cpu")
            if grid is not None:
                sidx = torch.nonzero(has_mask).flatten()
                out = self.model(st.betas[sidx], st.rotations()[sidx], st.transl()[sidx])
                vpx, depth = project_perspective(
                    out.vertices, fitted.focal[sidx], tg["principal"][sidx]
                )
                ious[sidx.cpu()] = hard_iou(vpx, depth, self.model.faces, grid).cpu()
        plaus = plausibility(
            self.model, self.joint_limits, fitted.betas, fitted.pose, fitted.transl
        )
        carriages = None
        if self._ear_record is not None:
            with torch.no_grad():
                rot = st.rotations()
            carriages = self._ear_record.classify(
                st.betas, rot[:, list(self._ear_record.ear_joints)]
            )
            if self.priors.ear_prior is not None:  # charged or not (no mask), it is recorded
                with torch.no_grad():
                    terms["ears"] = self.priors.ear_energy(
                        st.betas, rot[:, 1:], tg["class_index"], tg["class_probs"]
                    )
        for k, i in enumerate(vidx.tolist()):
            params0.betas[i] = fitted.betas[k]
            params0.pose[i] = fitted.pose[k]
            params0.transl[i] = fitted.transl[k]
            params0.focal[i] = fitted.focal[k]
            quality[i] = FitQuality(
                status="ok",
                iou=float(ious[k]),
                shape_energy=float(terms["shape"][k]),
                shape_mahalanobis=float(maha[k]),
                pose_energy=float(terms["pose"][k]),
                learned_pose_energy=float(terms["learned_pose"][k])
                if "learned_pose" in terms
                else float("nan"),
                limit_energy=float(terms["limits"][k]),
                loss=float(e[k]),
                converged=bool(conv[k]),
                hypothesis=int(best[k]),
                posture=self._posture_name(int(best[k]), init is not None),
                iterations=int(iters[k]),
                ear_energy=float(terms["ears"][k]) if "ears" in terms else float("nan"),
                ear_carriage=carriages[k] if carriages is not None else "",
                **plaus[k],
            )
        return self._output(obs, params0, quality, principal)

    def _start_params(
        self, obs: Observations, init: BodyParams | None, focal: torch.Tensor
    ) -> BodyParams:
        b, dt = obs.batch_size, self.dtype
        if init is not None:
            return BodyParams(
                init.betas.clone().to(dt),
                init.pose.clone().to(dt),
                init.transl.clone().to(dt),
                focal.clone(),
            )
        return BodyParams(
            torch.zeros(b, self.model.num_betas, dtype=dt),
            torch.zeros(b, self.model.num_joints, 3, dtype=dt),
            torch.zeros(b, 3, dtype=dt),
            focal.clone(),
        )

    def _output(
        self,
        obs: Observations,
        params: BodyParams,
        quality: list[FitQuality],
        principal: torch.Tensor,
    ) -> FitOutput:
        with torch.no_grad():
            out = self.model(params.betas, params.pose, params.transl)
            kp3d = out.keypoints(obs.layout)
            px, _ = project_perspective(kp3d, params.focal, principal)
        defined = self.model.keypoint_defined(obs.layout)
        kp3d = torch.where(defined[:, None], kp3d, torch.full_like(kp3d, float("nan")))
        px = torch.where(defined[:, None], px, torch.full_like(px, float("nan")))
        ev = obs.eval_confidence.to(self.dtype) * defined
        ev = torch.where(torch.isfinite(obs.keypoints).all(-1), ev, torch.zeros_like(ev)).cpu()
        err = (px - torch.nan_to_num(obs.keypoints.to(self.dtype))).norm(dim=-1).cpu()
        scale = obs.bbox[:, 2:].max(-1).values.to(self.dtype).cpu()
        for i, q in enumerate(quality):
            if q.status != "ok":
                continue
            m = ev[i] > 0
            q.kp_err_px = float(err[i][m].mean()) if m.any() else float("nan")
            q.kp_err_norm = q.kp_err_px / float(scale[i])
        return FitOutput(params, quality, px, kp3d, out.joints)


def _layout_names(layout: str) -> tuple[str, ...]:
    from bodymodels.layouts import get_layout

    return get_layout(layout).names

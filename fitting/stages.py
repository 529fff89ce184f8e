"""The discrete and late stages of :class:`fitting.fitter.BodyFitter`, as a mixin.

:class:`FitterStages` holds the stages that choose among alternatives or run after the main
pose+shape stage, so that ``fitter.py`` keeps the objective, the optimiser loop, the starts
and the order of the stages:

- annealing of the learned pose prior: the competing final-weight problems batched beside the
  strong-weight ones (:meth:`FitterStages._with_competitors`) and the final refinement
  (:meth:`FitterStages._final_refinement`);
- the discrete tail/ear alternatives scored against the mask
  (:meth:`FitterStages._choose_part_moves`) and the silhouette terms of rows
  (:meth:`FitterStages._rows_mask_energy`);
- the limb depth flips (:meth:`FitterStages._choose_limb_flips`);
- the sequence stage (:meth:`FitterStages._sequence_stage`).

The mixin uses the fitter's ``model``, ``config``, ``_class_cfg``, ``priors``, ``dtype``,
``_parts``, ``_limb_chains``, ``_flip_bones``, the learned-prior weights and its ``_energy`` /
``_mask_energy`` / ``_optimise``; it has no state of its own.
"""

from __future__ import annotations

import logging

import torch

from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fitting.alternatives import choose_greedy, limb_flip_candidates
from fitting.camera import project_perspective
from fitting.objective import sequence_triples, temporal_term
from fitting.optim import ConvergenceTracker
from fitting.silhouette import CropGrid
from fitting.state import FitState, take_rows

__all__ = ["POSE_VARS", "FitterStages"]

log = logging.getLogger(__name__)

#: Variables of the pose+shape stages (the rigid stage frees only the root and translation).
POSE_VARS = ("root_aa", "body_aa", "betas", "txy", "log_tz")


class FitterStages:
    """Stages of :class:`fitting.fitter.BodyFitter` (see the module docstring)."""

    def _sequence_stage(
        self,
        st: FitState,
        tg: dict,
        seq: torch.Tensor,
        sil: tuple[torch.Tensor, CropGrid] | None,
    ) -> ConvergenceTracker | None:
        """Refine the frames of each sequence together (in place): every frame takes its
        sequence's mean fitted shape, which then stays fixed, and the objective adds the
        temporal term on the 3D joints to each frame's own (keypoints, priors and, for frames
        with a mask, the silhouette). Frames couple only within their sequence.

        Args:
            st: the fitted state, one row per valid instance.
            tg: its task dict.
            seq: (n,) sequence id of each row, rows of a sequence in temporal order.
            sil: (rows with a mask, their crop grids) or None.
        """
        cfg, w = self.config, self.config.weights
        triples = sequence_triples(seq)
        ids, inverse = torch.unique(seq, return_inverse=True)
        if len(ids) == len(seq):  # every sequence has one frame: nothing to share or smooth
            return None
        mean = torch.zeros(len(ids), st.betas.shape[1], dtype=st.x.dtype)
        mean.index_add_(0, inverse, st.betas)
        mean /= torch.bincount(inverse, minlength=len(ids))[:, None].to(st.x.dtype)
        st.set("betas", mean[inverse])
        st.reset_moments()
        ones = torch.ones_like(tg["confidence"])

        def energy(s: FitState) -> torch.Tensor:
            e = self._energy(s, tg, ones, priors=True)[0]
            rot, transl = s.rotations(), s.transl()
            if sil is not None:
                rows, grid = sil
                out = self.model(s.betas[rows], rot[rows], transl[rows])
                vpx, depth = project_perspective(out.vertices, s.focal[rows], tg["principal"][rows])
                e = e.index_add(0, rows, self._mask_energy(vpx, depth, grid)[0])
            if w.temporal > 0 and triples.numel():
                _, joints = self.model.keypoints(tg["layout"], s.betas, rot, transl)
                e = e + w.temporal * temporal_term(joints, triples)
            return e

        return self._optimise(
            st,
            tg,
            ("root_aa", "body_aa", "txy", "log_tz"),
            cfg.lr_silhouette,
            cfg.sequence_iterations,
            energy=energy,
            groups=inverse,
        )

    def _with_competitors(
        self,
        st: FitState,
        tg: dict,
        body_start: torch.Tensor,
        track: tuple[torch.Tensor, ...],
        nb: int,
        per: int,
    ) -> tuple[FitState, dict, tuple[torch.Tensor, ...], int, torch.Tensor]:
        """The problems of the pose+shape stage under annealing (SMPLify-style): the ``per``
        kept problems of each instance at the learned prior's strong weight (it chooses the
        pose's mode) and, with ``ClassSettings.anneal_compete``, ``per`` competing copies at
        the final weight, their body pose back at its start (the strong prior may have bent it
        into a mode the keypoints contradict: sitting, crouching). Both run in the one stage,
        batched, each row at its own weight (``tg["learned_pose_weight"]`` (N,)); the
        lowest-final-objective choice later picks among all.

        Args:
            st: the ``nb * per`` problems before the pose+shape stage, ``per`` per instance.
            tg: their task dict.
            body_start: (nb * per, J-1, 3) radians, each problem's starting body pose.
            track: per-problem tensors (iterations, hypothesis) to carry along.

        Returns: (problems, task dict, track, problems per instance, the rows (long) at the
        strong weight, which the final refinement (:meth:`_final_refinement`) then takes to
        the final weight).
        """
        n = nb * per
        if not (self._class_cfg.anneal_compete and self._annealing):
            return st, tg, track, per, torch.arange(n)
        # each instance's problems: its strong-weight ones, then its final-weight ones
        src = torch.arange(n).reshape(nb, 1, per).expand(nb, 2, per).flatten()
        weak = (torch.arange(nb)[:, None] * 2 * per + per + torch.arange(per)).flatten()
        strong = (torch.arange(nb)[:, None] * 2 * per + torch.arange(per)).flatten()
        both = st.index(src)
        rival = both.index(weak)
        rival.set("body_aa", body_start[src[weak]])
        rival.reset_moments()
        both.assign(weak, rival)
        tg = take_rows(tg, src, n)
        weight = torch.full((2 * n,), self.learned_pose_weight, dtype=self.dtype)
        weight[weak] = self.learned_pose_weight_final
        tg["learned_pose_weight"] = weight
        return both, tg, tuple(t[src] for t in track), 2 * per, strong

    def _final_refinement(
        self,
        st: FitState,
        tg: dict,
        strong: torch.Tensor,
        iters: torch.Tensor,
        conv: torch.Tensor,
    ) -> dict:
        """The learned prior's final weight from here on (the final keypoint stage, the
        silhouette and sequence stages, the reported objective): ``tg`` switches to
        ``learned_pose_weight_final`` and, when it differs from the strong weight, the
        problems ``strong`` (long) that ran at the strong weight are refined at it for
        ``final_iterations`` (in place, with ``iters`` and ``conv``; new optimiser moments):
        the strong prior chose the pose's mode, the keypoints are then matched within it.
        The competing rows, at the final weight since their start, are left as they are
        (running them on measured 3-4 mm worse on the held-out mocap bench).

        Returns: the task dict at the final weight.
        """
        n_final = self._class_cfg.final_iterations
        tg = {**tg, "learned_pose_weight": self.learned_pose_weight_final}
        if not self._annealing or n_final <= 0 or len(strong) == 0:
            return tg
        n = st.x.shape[0]
        sub = st.index(strong)
        sub.reset_moments()
        ones = torch.ones_like(tg["confidence"][strong])
        tr = self._optimise(
            sub, take_rows(tg, strong, n), POSE_VARS, self.config.lr_pose, n_final, ones
        )
        st.assign(strong, sub)
        iters[strong] += tr.iterations
        conv[strong] &= tr.converged | (tr.iterations < n_final)
        return tg

    def _rows_mask_energy(
        self, st: FitState, tg: dict, grid: CropGrid, grid_of: torch.Tensor, per: int
    ) -> torch.Tensor:
        """(n,) weighted silhouette/outline energy of every problem whose instance has a mask
        (0 elsewhere); ``per`` consecutive problems per instance, ``grid_of`` (instances,) the
        row of ``grid`` of each instance (-1: no mask). No gradient."""
        n = st.x.shape[0]
        owner = grid_of[torch.arange(n) // per]
        rows = torch.nonzero(owner >= 0).flatten()
        out = torch.zeros(n, dtype=st.x.dtype)
        with torch.no_grad():
            body = self.model(st.betas[rows], st.rotations()[rows], st.transl()[rows])
            vpx, depth = project_perspective(body.vertices, st.focal[rows], tg["principal"][rows])
            out[rows] = self._mask_energy(vpx, depth, grid.index(owner[rows]))[0]
        return out

    def _choose_part_moves(self, st: FitState, tg: dict, grid: CropGrid) -> None:
        """Try the discrete tail/ear alternatives of :mod:`fitting.parts`, part by part: each
        problem takes the move that lowers its full objective (silhouette included) the most,
        if any does. Scoring only, no optimisation: one batched evaluation per part."""
        ones = torch.ones_like(tg["confidence"])
        with torch.no_grad():
            e0, _ = self._energy(st, tg, ones, priors=True, grid=grid)
        for part in self._parts:
            n, m = st.x.shape[0], part.rotations.shape[0]
            with torch.no_grad():
                rep = torch.arange(n).repeat_interleave(m)
                cand = st.index(rep)
                rot = part.apply(cand.rotations(), torch.arange(m).repeat(n))
                cand.set("body_aa", matrix_to_axis_angle(rot[:, 1:]))
                ctg = take_rows(tg, rep, n)
                e, _ = self._energy(cand, ctg, ones[rep], priors=True, grid=grid.index(rep))
                e = e.reshape(n, m)
                best = e.argmin(-1)
                e_best = e.gather(1, best[:, None])[:, 0]
                better = e_best < e0
                e0 = torch.where(better, e_best, e0)  # the next part starts from this objective
            if better.any():
                idx = torch.nonzero(better).flatten()
                st.assign(idx, cand.index(idx * m + best[idx]))
                log.debug("%s moves taken by %d of %d instances", part.name, len(idx), n)

    def _choose_limb_flips(self, st: FitState, tg: dict) -> torch.Tensor:
        """Depth-flip alternatives of the limbs (:mod:`fitting.alternatives`), in place.

        Without refinement (``ClassSettings.limb_flip_refine`` 0), limb by limb: each problem
        takes the alternative that lowers its objective (keypoints and priors) the most, if any
        does; the flips keep the joints' projections exactly, so this is scoring only. With
        refinement, every alternative of every limb and the problem itself run that many
        pose+shape iterations in one batch; each limb's best alternative is taken where it
        ends below the problem, the taken limbs are combined, and the combination, the best
        single alternative, the refined problem or the problem as it was wins, whichever is
        lowest.

        Returns (N,G) bool, which limb each problem flipped.
        """
        n = st.x.shape[0]
        ones = torch.ones_like(tg["confidence"])
        root = st.rotations()[:, :1]
        transl, betas = st.transl(), st.betas

        def propose(chain):
            def fn(body_aa: torch.Tensor) -> torch.Tensor:
                rot = torch.cat([root, axis_angle_to_matrix(body_aa)], 1)
                _, joints = self.model.keypoints(tg["layout"], betas, rot, transl)
                return limb_flip_candidates(rot, joints, self.model, chain, self._flip_bones)

            return fn

        groups = [propose(c) for c in self._limb_chains]
        refine = self._class_cfg.limb_flip_refine
        if refine > 0:
            taken = self._refined_limb_flips(st, tg, groups, refine)
        else:

            def energy(body_aa: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
                cand = st.index(rows)
                cand.set("body_aa", body_aa)
                return self._energy(cand, take_rows(tg, rows, n), ones[rows], priors=True)[0]

            with torch.no_grad():
                e0 = self._energy(st, tg, ones, priors=True)[0]
                body_aa, _, taken = choose_greedy(st.body_aa, e0, groups, energy)
            st.set("body_aa", body_aa)
        log.debug("limb flips taken: %s of %d problems", taken.sum(0).tolist(), n)
        return taken

    def _refined_limb_flips(self, st: FitState, tg: dict, groups, iters: int) -> torch.Tensor:
        """The refined variant of :meth:`_choose_limb_flips` (see there)."""
        n, cfg = st.x.shape[0], self.config
        ones = torch.ones_like(tg["confidence"])
        with torch.no_grad():
            e_orig = self._energy(st, tg, ones, priors=True)[0]
            cands = [g(st.body_aa) for g in groups]  # each (n,M,J-1,3)
        sizes = [c.shape[1] for c in cands]
        per = 1 + sum(sizes)  # the problem itself, then every limb's alternatives
        body = torch.cat([st.body_aa[:, None], *cands], 1)  # (n,per,J-1,3)
        rows = torch.arange(n).repeat_interleave(per)
        work = st.index(rows)
        work.set("body_aa", body.reshape(n * per, -1))
        work.reset_moments()
        wtg = take_rows(tg, rows, n)
        self._optimise(work, wtg, POSE_VARS, cfg.lr_pose, iters, ones[rows], priors=True)
        with torch.no_grad():
            e = self._energy(work, wtg, ones[rows], priors=True)[0].reshape(n, per)
        x = work.x.reshape(n, per, -1)
        e_self = e[:, 0]
        combo = x[:, 0].clone()
        taken = torch.zeros(n, len(groups), dtype=torch.bool)
        start = 1
        sl = st.slices["body_aa"]
        for g, (chain, m) in enumerate(zip(self._limb_chains, sizes, strict=True)):
            e_g, k = e[:, start : start + m].min(-1)
            taken[:, g] = e_g < e_self
            cols = torch.tensor(
                [sl.start + 3 * (j - 1) + i for j in (chain.a, chain.b, chain.c) for i in range(3)]
            )
            src = x[torch.arange(n), start + k]
            combo[:, cols] = torch.where(taken[:, g, None], src[:, cols], combo[:, cols])
            start += m
        cstate = st.index(torch.arange(n))
        cstate.x = combo
        with torch.no_grad():
            e_combo = self._energy(cstate, tg, ones, priors=True)[0]
        e_best, best = e.min(-1)  # the problem itself or the best single alternative
        use_combo = e_combo < e_best
        chosen = torch.where(use_combo[:, None], combo, x[torch.arange(n), best])
        taken = torch.where(use_combo[:, None], taken, torch.zeros_like(taken))
        single = (~use_combo) & (best > 0)
        if single.any():  # which limb the best single alternative belongs to
            owner = torch.repeat_interleave(torch.arange(len(groups)), torch.tensor(sizes))
            taken[single, owner[best[single] - 1]] = True
        keep = torch.minimum(e_combo, e_best) >= e_orig  # nothing beats the unrefined problem
        chosen = torch.where(keep[:, None], st.x, chosen)
        taken[keep] = False
        st.x = chosen.detach()
        st.reset_moments()
        return taken

"""The regressor as the fitting jobs' learned initialisation (picklable, loaded lazily).

``fitting`` may not import ``regressor``, so the jobs take an initialiser callable; these two
adapters wrap :class:`regressor.initializer.RegressorInitializer` for them. They hold only
their options until first called, so they can be sent to worker processes and Ray actors,
each of which then loads its own copy of the network.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from fitting.problem import BodyParams, Initialisation

__all__ = ["FitInitializer", "PseudoLabelInitializer", "shipped_initializer"]


class _Lazy:
    def __init__(
        self, checkpoint: str | Path | None = None, device: str = "cpu", focal_factor: float = 1.5
    ) -> None:
        self.checkpoint, self.device, self.focal_factor = checkpoint, device, focal_factor
        self._reg = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_reg": None}

    def _predict(self, instances):
        if self._reg is None:
            from regressor.initializer import RegressorInitializer

            self._reg = RegressorInitializer(
                self.checkpoint, device=self.device, focal_factor=self.focal_factor
            )
        return self._reg.predict(instances)

    def _model(self, body_class: str):
        """The body model the network's ``body_class`` parameters are for."""
        return self._reg.human_model if body_class == "human" else self._reg.quadruped_model


def _family(pred) -> tuple[str | None, float]:
    """The predicted animal family of a prediction (None for a human class)."""
    from regressor.model import is_human_class

    if is_human_class(pred.class_name):
        return None, float("nan")
    return pred.class_name, float(pred.class_probs.max())


class FitInitializer(_Lazy):
    """``init_fn(instances, body_class) -> Initialisation`` (one row per instance, with the
    classifier's family) for :func:`fitting.run.run_fit`."""

    def __call__(self, instances, body_class: str) -> Initialisation:
        preds = self._predict(instances)
        params = [p.params_for(body_class) for p in preds]
        fams = [_family(p) for p in preds]
        return Initialisation(
            BodyParams(
                *(
                    torch.cat([getattr(p, f) for p in params])
                    for f in ("betas", "pose", "transl", "focal")
                )
            ),
            [f for f, _ in fams],
            [q for _, q in fams],
            model=self._model(body_class),
        )


class PseudoLabelInitializer(_Lazy):
    """``init_fn(instances) -> [Initialisation, ...]`` (one row each) for
    :func:`fitting.pseudolabel.pseudo_label`."""

    def __call__(self, instances) -> list[Initialisation]:
        preds = self._predict(instances)
        out = []
        for p, inst in zip(preds, instances, strict=True):
            fam, q = _family(p)
            out.append(
                Initialisation(
                    p.params_for(inst.body_class), [fam], [q], model=self._model(inst.body_class)
                )
            )
        return out


def shipped_initializer(
    kind: type[_Lazy],
    init: str,
    device: str = "cpu",
    focal_factor: float = 1.5,
    checkpoint: str | Path | None = None,
) -> _Lazy | None:
    """An initialiser of class ``kind`` over ``checkpoint`` (None: the shipped one), or None when
    ``init`` is not ``"regressor"`` or no shipped checkpoint is installed (the jobs then start
    from keypoints).

    Raises:
        FileNotFoundError: a given ``checkpoint`` does not exist.
    """
    if init != "regressor":
        return None
    if checkpoint is not None:
        if not Path(checkpoint).is_file():
            raise FileNotFoundError(
                f"regressor checkpoint {checkpoint} does not exist (scripts/train_regressor.py "
                "writes OUT_DIR/checkpoint.pt, and --export FILE a compact one)"
            )
        return kind(checkpoint, device=device, focal_factor=focal_factor)
    from regressor.initializer import DEFAULT_CHECKPOINT

    if not DEFAULT_CHECKPOINT.is_file():
        logging.getLogger(__name__).warning(
            "no regressor checkpoint at %s: keypoint initialisation", DEFAULT_CHECKPOINT
        )
        return None
    return kind(device=device, focal_factor=focal_factor)

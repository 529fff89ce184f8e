"""Builders: estimate class-selective shape priors from data (pose priors: priors.build_pose).

Inputs (each reader returns :class:`ShapeSamples`):

- a table of shape parameters with class labels — :func:`read_shape_table` (``.npz`` with
  ``betas`` (N,S) + ``family``/``labels`` + ``family_names``, or ``.csv`` with a class column);
- meshes in the model's topology, one folder per class — :func:`samples_from_meshes`
  (registers the model to each mesh, :mod:`priors.register`);
- a folder of fit results written by ``scripts/fit.py`` — :func:`samples_from_fit_results`
  (``<id>.json`` with ``class``, ``status``, ``quality.score``; ``<id>.npz`` with ``betas``).

:func:`fit_shape_prior` turns samples into a :class:`~priors.io.PriorRecord` and a
:class:`BuildReport` (per class: sample count, shrinkage, condition number, held-out
log-likelihood against the pooled all-classes prior).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from priors.config import FitResultsConfig, RegistrationConfig, ShapeFitConfig, TableConfig
from priors.estimate import (
    InsufficientSamplesError,
    condition_number,
    estimate_gaussian,
    fit_gmm,
    gmm_logpdf,
    kfold_indices,
    min_samples_required,
)
from priors.io import PriorRecord
from priors.shape import PriorModelMismatchError, canonical_class_name

__all__ = [
    "ShapeSamples",
    "ClassReport",
    "BuildReport",
    "read_shape_table",
    "samples_from_fit_results",
    "samples_from_meshes",
    "fit_shape_prior",
    "MESH_SUFFIXES",
]

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".ply")
_LABEL_KEYS = ("family", "labels", "label", "classes", "class")
_NAME_KEYS = ("family_names", "class_names", "names")
_GROUP_KEYS = ("groups", "archetype")


@dataclass
class ShapeSamples:
    """Shape parameters with class labels.

    Attributes:
        betas: (N,S) float64 shape parameters.
        labels: (N,) int64 class index of each row.
        class_names: (C,) class names (canonical: lower case, singular).
        model_name: identity of the model whose shape space the betas live in (``""``: unknown).
        ids: (N,) identifier of each sample (file stem, row number) for messages.
        source: where the samples came from (for provenance).
        groups: optional (N,) sub-class group of each sample (e.g. the breed archetype a
            generated dog was drawn from); with ``ShapeFitConfig.group_components`` each group
            of a class becomes one mixture component.
    """

    betas: np.ndarray
    labels: np.ndarray
    class_names: list[str]
    model_name: str = ""
    ids: list[str] = field(default_factory=list)
    source: str = ""
    groups: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.betas = np.asarray(self.betas, dtype=np.float64)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        self.class_names = [canonical_class_name(n) for n in self.class_names]
        if not self.ids:
            self.ids = [str(i) for i in range(len(self.labels))]
        if self.groups is not None:
            self.groups = np.asarray(self.groups).astype(str).reshape(-1)
        self.validate()

    @property
    def num_betas(self) -> int:
        """``S``."""
        return int(self.betas.shape[1])

    def validate(self) -> None:
        """Raise ``ValueError`` for wrong shapes, NaN/inf rows or out-of-range labels."""
        b = self.betas
        if b.ndim != 2 or b.shape[0] == 0 or b.shape[1] == 0:
            raise ValueError(
                f"{self.source or 'samples'}: betas must be a non-empty (N,S) matrix, got {b.shape}"
            )
        if self.labels.shape != (b.shape[0],):
            raise ValueError(f"{len(self.labels)} labels for {b.shape[0]} rows of betas")
        if len(self.ids) != b.shape[0]:
            raise ValueError(f"{len(self.ids)} ids for {b.shape[0]} rows")
        if self.groups is not None and self.groups.shape != (b.shape[0],):
            raise ValueError(f"{len(self.groups)} group labels for {b.shape[0]} rows")
        bad = np.nonzero(~np.all(np.isfinite(b), axis=1))[0]
        if len(bad):
            raise ValueError(
                f"{self.source or 'samples'}: {len(bad)} row(s) contain NaN or inf, e.g. "
                f"{[self.ids[i] for i in bad[:5]]}; remove or repair them"
            )
        if len(set(self.class_names)) != len(self.class_names):
            raise ValueError(f"duplicate class names {self.class_names}")
        if self.labels.min() < 0 or self.labels.max() >= len(self.class_names):
            raise ValueError(
                f"labels must be in 0..{len(self.class_names) - 1} for classes {self.class_names}, "
                f"got {self.labels.min()}..{self.labels.max()}"
            )

    def counts(self) -> np.ndarray:
        """(C,) samples per class."""
        return np.bincount(self.labels, minlength=len(self.class_names))


# ---------------------------------------------------------------------- readers
def _labels_from_values(values: list, names: list[str] | None, where: str):
    """Map raw label values (ints or names) to indices; returns (labels, class_names)."""
    if names is not None:
        names = [canonical_class_name(n) for n in names]
    try:
        ints = [int(v) for v in values]
        is_int = all(str(v).strip().lstrip("-").isdigit() for v in values)
    except (TypeError, ValueError):
        is_int = False
    if is_int:
        if names is None:
            names = [f"class{i}" for i in range(max(ints) + 1)]
        return np.array(ints), names
    canon = [canonical_class_name(str(v)) for v in values]
    if names is None:
        names = list(dict.fromkeys(canon))  # first-appearance order
    unknown = sorted(set(canon) - set(names))
    if unknown:
        raise ValueError(f"{where}: labels {unknown} are not among the class names {names}")
    return np.array([names.index(c) for c in canon]), names


def read_shape_table(path: str | Path, config: TableConfig | None = None) -> ShapeSamples:
    """Read shape parameters with class labels from ``.npz`` or ``.csv``.

    ``.npz``: ``betas`` (N,S), labels under ``family``/``labels``/``classes`` (ints indexing
    ``family_names``/``class_names``, or names), optional ``model_name`` and sub-class groups
    under ``groups``/``archetype``.
    ``.csv``: a header row; the class column (``config.class_column``) and the columns starting
    with ``config.beta_prefix`` (in header order).
    """
    cfg = config or TableConfig()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"table {path} does not exist")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            if "betas" not in keys:
                raise ValueError(f"{path}: no 'betas' array (keys: {sorted(keys)})")
            lab_key = next((k for k in _LABEL_KEYS if k in keys), None)
            if lab_key is None:
                raise ValueError(
                    f"{path}: no class labels (one of {_LABEL_KEYS}; keys: {sorted(keys)})"
                )
            name_key = next((k for k in _NAME_KEYS if k in keys), None)
            names = [str(s) for s in z[name_key]] if name_key else None
            labels, names = _labels_from_values(z[lab_key].tolist(), names, str(path))
            grp_key = next((k for k in _GROUP_KEYS if k in keys), None)
            return ShapeSamples(
                z["betas"], labels, names,
                model_name=str(z["model_name"]) if "model_name" in keys else "",
                source=str(path), groups=z[grp_key] if grp_key else None,
            )  # fmt: skip
    if path.suffix == ".csv":
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            raise ValueError(f"{path}: empty table")
        header = list(rows[0].keys())
        if cfg.class_column not in header:
            raise ValueError(f"{path}: no class column {cfg.class_column!r} (columns: {header})")
        cols = [c for c in header if c.startswith(cfg.beta_prefix)]
        if not cols:
            raise ValueError(
                f"{path}: no columns starting with {cfg.beta_prefix!r} (columns: {header})"
            )
        betas = np.empty((len(rows), len(cols)))
        for i, r in enumerate(rows):
            for k, c in enumerate(cols):
                try:
                    betas[i, k] = float(r[c]) if r[c] not in ("", None) else math.nan
                except ValueError:
                    raise ValueError(
                        f"{path}: row {i + 2} column {c!r}: {r[c]!r} is not a number"
                    ) from None
        labels, names = _labels_from_values([r[cfg.class_column] for r in rows], None, str(path))
        return ShapeSamples(betas, labels, names, ids=[f"row{i + 2}" for i in range(len(rows))],
                            source=str(path))  # fmt: skip
    raise ValueError(f"{path}: unsupported table type {path.suffix!r} (use .npz or .csv)")


@dataclass
class FitResultsSummary:
    """What :func:`samples_from_fit_results` used and skipped (lists of instance ids)."""

    used: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    low_quality: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)


def _read_fit_results(
    folder: str | Path, cfg: FitResultsConfig, key: str, model_name: str | None
) -> tuple[list[np.ndarray], list[str], list[str], str, FitResultsSummary]:
    """Array ``key`` of every usable fit in ``folder``: (arrays, classes, ids, model name,
    summary). Shared by the shape and pose readers (see :func:`samples_from_fit_results`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"fit-results folder {folder} does not exist")
    if (folder / "instances").is_dir() and not cfg.recursive:  # a fit.py output folder
        folder = folder / "instances"
    files = sorted(folder.rglob("*.json") if cfg.recursive else folder.glob("*.json"))
    summary = FitResultsSummary()
    arrays, classes, ids, models = [], [], [], set()
    for js in files:
        sid = str(js.relative_to(folder).with_suffix(""))
        try:
            meta = json.loads(js.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            log.warning("%s: unreadable fit result (%s)", js, exc)
            summary.unreadable.append(sid)
            continue
        if not isinstance(meta, dict) or "status" not in meta:
            continue  # not a fit-result file
        if meta.get("status") != "ok":
            summary.failed.append(sid)
            continue
        score = (meta.get("quality") or {}).get("score")
        if cfg.min_quality is not None and (score is None or not float(score) >= cfg.min_quality):
            summary.low_quality.append(sid)
            continue
        npz = js.with_suffix(".npz")
        try:
            with np.load(npz, allow_pickle=False) as z:
                a = np.asarray(z[key], dtype=np.float64)
        except (OSError, KeyError, ValueError) as exc:
            log.warning("%s: no usable %s (%s)", npz, key, exc)
            summary.unreadable.append(sid)
            continue
        if "class" not in meta:
            log.warning("%s: no 'class' key; skipped", js)
            summary.unreadable.append(sid)
            continue
        m = meta.get("model_name", meta.get("model"))
        if isinstance(m, str) and m:
            models.add(m)
        arrays.append(a)
        classes.append(str(meta["class"]))
        ids.append(sid)
        summary.used.append(sid)
    if not arrays:
        raise ValueError(
            f"{folder}: no usable fit results ({len(summary.failed)} failed, "
            f"{len(summary.low_quality)} below quality {cfg.min_quality}, "
            f"{len(summary.unreadable)} unreadable)"
        )
    shapes = {a.size for a in arrays}
    if len(shapes) > 1:
        raise ValueError(f"{folder}: fits have {key} of different sizes {sorted(shapes)}")
    if len(models) > 1:
        raise PriorModelMismatchError(f"{folder}: fits of several models {sorted(models)}")
    found = models.pop() if models else ""
    if model_name is not None and found and found != model_name:
        raise PriorModelMismatchError(f"{folder}: fits are of model {found!r}, not {model_name!r}")
    return arrays, classes, ids, found or (model_name or ""), summary


def samples_from_fit_results(
    folder: str | Path, config: FitResultsConfig | None = None, model_name: str | None = None
) -> tuple[ShapeSamples, FitResultsSummary]:
    """Collect betas of successful fits from a ``scripts/fit.py`` output folder.

    Each instance has ``<id>.json`` (keys ``class``, ``status`` "ok"/"failed", ``quality``
    {"score": float, ...}, optionally ``model``/``model_name``) and ``<id>.npz`` with ``betas``
    (S,) or (1,S). Failed fits, fits below ``config.min_quality`` and unreadable pairs are
    skipped (and listed in the summary). With ``model_name``, a fit of another model is an error.
    """
    cfg = config or FitResultsConfig()
    betas, classes, ids, model, summary = _read_fit_results(folder, cfg, "betas", model_name)
    labels, names = _labels_from_values(classes, None, str(folder))
    return ShapeSamples(np.stack([b.reshape(-1) for b in betas]), labels, names, model, ids,
                        source=f"fit results in {folder}"), summary  # fmt: skip


@dataclass
class MeshSummary:
    """Per-mesh registration outcome of :func:`samples_from_meshes`."""

    ids: list[str] = field(default_factory=list)
    rmse: list[float] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)


def samples_from_meshes(
    folder: str | Path, model, config: RegistrationConfig | None = None
) -> tuple[ShapeSamples, MeshSummary]:
    """Register ``model`` to every mesh under ``folder/<class>/`` and collect the betas.

    Args:
        folder: one sub-folder per class, holding ``.obj``/``.ply`` meshes in the model's
            topology (same vertex count and order).
        model: :class:`bodymodels.model.BodyModel`.
        config: registration settings; meshes fitted worse than ``max_rmse`` are rejected.
    """
    from priors.register import read_mesh_vertices, register_meshes

    cfg = config or RegistrationConfig()
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"mesh folder {folder} does not exist")
    class_dirs = sorted(d for d in folder.iterdir() if d.is_dir())
    names, betas, labels, ids = [], [], [], []
    summary = MeshSummary()
    for d in class_dirs:
        files = sorted(p for p in d.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        if not files:
            continue
        verts = []
        for p in files:
            v = read_mesh_vertices(p)
            if v.shape[0] != model.num_vertices:
                raise ValueError(
                    f"{p}: {v.shape[0]} vertices, model {model.name!r} has {model.num_vertices}; "
                    "meshes must be in the model's topology (same vertices, same order)"
                )
            verts.append(v)
        res = register_meshes(model, np.stack(verts), cfg)
        ci = len(names)
        names.append(d.name)
        for p, b, e in zip(files, res.betas, res.rmse, strict=True):
            sid = f"{d.name}/{p.stem}"
            summary.ids.append(sid)
            summary.rmse.append(float(e))
            if e > cfg.max_rmse:
                log.warning("%s: registration RMSE %.4f m > %.4f m; not used", sid, e, cfg.max_rmse)
                summary.rejected.append(sid)
                continue
            betas.append(b)
            labels.append(ci)
            ids.append(sid)
    if not betas:
        raise ValueError(
            f"{folder}: no mesh registered within {cfg.max_rmse} m (or no meshes in class folders)"
        )
    return ShapeSamples(np.stack(betas), np.array(labels), names, model.name, ids,
                        source=f"meshes in {folder}"), summary  # fmt: skip


# ---------------------------------------------------------------------- estimation
@dataclass
class ClassReport:
    """Build statistics of one class.

    Attributes:
        name: class name.
        n: samples given.
        n_used: samples kept after outlier trimming.
        shrinkage: Ledoit–Wolf/fixed intensity used (mean over components for mixtures).
        floored: covariance eigenvalues raised to the floor.
        condition: condition number of the covariance (largest over components).
        heldout_ll: mean held-out log-likelihood per sample under the class prior (nats).
        heldout_ll_pooled: the same samples under the pooled all-classes prior.
    """

    name: str
    n: int
    n_used: int
    shrinkage: float
    floored: int
    condition: float
    heldout_ll: float = math.nan
    heldout_ll_pooled: float = math.nan

    @property
    def heldout_gain(self) -> float:
        """Held-out nats/sample gained by the class prior over the pooled prior."""
        return self.heldout_ll - self.heldout_ll_pooled


@dataclass
class BuildReport:
    """Per-class statistics of a build, and its pooled Gaussian's."""

    classes: list[ClassReport]
    pooled: ClassReport
    num_betas: int
    config: ShapeFitConfig

    def table(self) -> str:
        """Plain-text summary table."""
        cols = ("class", "n", "used", "shrink", "floored", "cond", "LL_class", "LL_pooled", "gain")
        widths = (10, 7, 7, 8, 8, 11, 11, 11, 10)
        head = "".join(f"{c:<{w}}" if i == 0 else f"{c:>{w}}" for i, (c, w) in
                       enumerate(zip(cols, widths, strict=True)))  # fmt: skip
        lines = [f"shape prior over {self.num_betas} betas; held-out LL = mean log-likelihood "
                 f"per sample in nats, {self.config.n_folds}-fold",
                 head, "-" * len(head)]  # fmt: skip
        for r in [*self.classes, self.pooled]:
            vals = (f"{r.name:<10}", f"{r.n:>7}", f"{r.n_used:>7}", f"{r.shrinkage:>8.3f}",
                    f"{r.floored:>8}", f" {r.condition:>10.4g}", f" {r.heldout_ll:>10.2f}",
                    f" {r.heldout_ll_pooled:>10.2f}", f" {r.heldout_gain:>9.2f}")  # fmt: skip
            lines.append("".join(vals))
        return "\n".join(lines)

    def as_dict(self) -> dict:
        """JSON-serialisable form."""
        return {
            "num_betas": self.num_betas,
            "config": asdict(self.config),
            "classes": [asdict(r) | {"heldout_gain": r.heldout_gain} for r in self.classes],
            "pooled": asdict(self.pooled),
        }


@dataclass
class _ClassFit:
    weights: np.ndarray  # (K,)
    means: np.ndarray  # (K,D)
    covs: np.ndarray  # (K,D,D)
    n_used: int
    shrinkage: float
    floored: int

    def logpdf(self, x: np.ndarray) -> np.ndarray:
        return gmm_logpdf(x, self.weights, self.means, self.covs)


def _fit_class(
    x: np.ndarray, cfg: ShapeFitConfig, name: str, groups: np.ndarray | None = None
) -> _ClassFit:
    if groups is not None and cfg.group_components and len(np.unique(groups)) > 1:
        # one Gaussian per group, weighted by its share of the samples
        parts = [
            _fit_class(x[groups == g], _single(cfg), f"{name} group {g!r}")
            for g in np.unique(groups)
        ]
        n_used = np.array([p.n_used for p in parts], dtype=np.float64)
        return _ClassFit(
            n_used / n_used.sum(),
            np.concatenate([p.means for p in parts]),
            np.concatenate([p.covs for p in parts]),
            int(n_used.sum()),
            float(np.mean([p.shrinkage for p in parts])),
            sum(p.floored for p in parts),
        )
    n, d = x.shape
    need = max(cfg.min_samples, min_samples_required(d, cfg.shrinkage))
    if n < need:
        alt = min_samples_required(d, "ledoit_wolf")
        hint = (
            f"; Ledoit-Wolf shrinkage (--shrinkage ledoit_wolf) would allow as few as "
            f"{max(cfg.min_samples, alt)}"
            if cfg.shrinkage == "none" and n >= max(cfg.min_samples, alt)
            else ""
        )
        raise InsufficientSamplesError(
            f"{name} has {n} sample(s); {need} are needed for a {d}-component covariance with "
            f"shrinkage={cfg.shrinkage!r} and min_samples={cfg.min_samples}{hint}"
        )
    g = estimate_gaussian(
        x, cfg.shrinkage, cfg.fixed_shrinkage, cfg.eig_floor, cfg.trim_quantile,
        cfg.trim_max_fraction, name=name,
    )  # fmt: skip
    if cfg.n_components <= 1:
        return _ClassFit(np.ones(1), g.mean[None], g.cov[None], g.n_used, g.shrinkage, g.floored)
    xk = x[g.kept]
    gmm = fit_gmm(xk, cfg.n_components, cfg.eig_floor, cfg.gmm_max_iter, seed=cfg.seed, name=name)
    floored = sum(
        int(np.sum(np.linalg.eigvalsh(c) <= cfg.eig_floor * (1 + 1e-9))) for c in gmm.covs
    )
    return _ClassFit(gmm.weights, gmm.means, gmm.covs, len(xk), 0.0, floored)


def _heldout(
    x_by_class: list[np.ndarray],
    cfg: ShapeFitConfig,
    names: list[str],
    g_by_class: list[np.ndarray | None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean held-out log-likelihood per class under its class prior and the pooled prior."""
    c = len(x_by_class)
    ll_c, ll_p = np.full(c, math.nan), np.full(c, math.nan)
    if cfg.n_folds < 2:
        return ll_c, ll_p
    for ci, xc in enumerate(x_by_class):
        n = len(xc)
        k = min(cfg.n_folds, n)
        if k < 2:
            continue
        others = [x for j, x in enumerate(x_by_class) if j != ci]
        tot_c = tot_p = 0.0
        try:
            for train, test in kfold_indices(n, k, cfg.seed):
                gc = g_by_class[ci] if g_by_class else None
                fc = _fit_class(
                    xc[train], cfg, f"{names[ci]} (fold)", None if gc is None else gc[train]
                )
                pooled_x = np.concatenate([*others, xc[train]])
                fp = _fit_class(pooled_x, _single(cfg), "pooled (fold)")
                tot_c += fc.logpdf(xc[test]).sum()
                tot_p += fp.logpdf(xc[test]).sum()
        except InsufficientSamplesError:
            log.info("%s: too few samples for %d-fold held-out evaluation", names[ci], k)
            continue
        ll_c[ci], ll_p[ci] = tot_c / n, tot_p / n
    return ll_c, ll_p


def _single(cfg: ShapeFitConfig) -> ShapeFitConfig:
    """The config for the pooled prior: one Gaussian, same estimator."""
    return ShapeFitConfig(**{**asdict(cfg), "n_components": 1, "min_samples": 2})


def _condition(fit: _ClassFit) -> float:
    return max(condition_number(c) for c in fit.covs)


def fit_shape_prior(
    samples: ShapeSamples,
    config: ShapeFitConfig | None = None,
    model_name: str | None = None,
    num_betas: int | None = None,
    licence: str = "",
    provenance: str = "",
    model_fingerprint: str = "",
) -> tuple[PriorRecord, BuildReport]:
    """Estimate a class-selective shape prior.

    Args:
        samples: betas with class labels.
        config: estimator settings.
        model_name: the model the prior is for; refused if the samples name another model.
        num_betas: the model's shape-space size ``S``; samples with more components are an
            error (fewer: the prior covers the leading components, with a warning).
        licence: licence of the input data, recorded in the file.
        provenance: extra provenance text (script, inputs).
        model_fingerprint: :func:`priors.shape.model_fingerprint` of the model, recorded so a
            regenerated model (same name, new shape space) refuses the prior.

    Raises:
        PriorModelMismatchError: the samples belong to another model.
        InsufficientSamplesError: a class has too few samples (the message says what would do).
        ValueError: wrong dimensionality, NaNs, bad options.
    """
    cfg = config or ShapeFitConfig()
    if model_name is not None and samples.model_name and samples.model_name != model_name:
        raise PriorModelMismatchError(
            f"{samples.source}: samples are of model {samples.model_name!r}, not {model_name!r}"
        )
    s = samples.num_betas
    if num_betas is not None:
        if s > num_betas:
            raise ValueError(
                f"{samples.source}: samples have {s} shape components but the model has "
                f"{num_betas}; they are not from this model's shape space"
            )
        if s < num_betas:
            log.warning("samples have %d of the model's %d betas; the prior covers the first %d",
                        s, num_betas, s)  # fmt: skip
    names = samples.class_names
    counts = samples.counts()
    x_by_class = [samples.betas[samples.labels == c] for c in range(len(names))]
    g_by_class = [
        None if samples.groups is None else samples.groups[samples.labels == c]
        for c in range(len(names))
    ]
    fits = []
    for ci, xc in enumerate(x_by_class):
        if len(xc) == 0:
            raise InsufficientSamplesError(
                f"class {names[ci]!r} has no samples; drop it from the class list"
            )
        fits.append(_fit_class(xc, cfg, f"class {names[ci]!r}", g_by_class[ci]))
    pooled = _fit_class(samples.betas, _single(cfg), "pooled")
    ll_c, ll_p = _heldout(x_by_class, cfg, names, g_by_class)
    k = max(len(f.weights) for f in fits)
    c = len(names)
    means, covs, weights = np.zeros((c, k, s)), np.tile(np.eye(s), (c, k, 1, 1)), np.zeros((c, k))
    for ci, f in enumerate(fits):
        kk = len(f.weights)
        means[ci, :kk], covs[ci, :kk], weights[ci, :kk] = f.means, f.covs, f.weights
    rows = [
        ClassReport(
            names[ci],
            int(counts[ci]),
            f.n_used,
            f.shrinkage,
            f.floored,
            _condition(f),
            float(ll_c[ci]),
            float(ll_p[ci]),
        )  # fmt: skip
        for ci, f in enumerate(fits)
    ]
    pooled_row = ClassReport("pooled", int(counts.sum()), pooled.n_used, pooled.shrinkage,
                             pooled.floored, _condition(pooled))  # fmt: skip
    report = BuildReport(rows, pooled_row, s, cfg)
    prov = json.dumps(
        {
            "builder": "priors.build.fit_shape_prior", "source": samples.source,
            "samples": int(len(samples.labels)), "config": asdict(cfg), "note": provenance,
        }
    )  # fmt: skip
    rec = PriorRecord(
        "shape", means, covs, weights, names, [f"beta_{i}" for i in range(s)],
        model_name=model_name if model_name is not None else samples.model_name,
        model_kind="", model_fingerprint=model_fingerprint, counts=counts.astype(np.int64),
        pooled_mean=pooled.means[0], pooled_cov=pooled.covs[0], provenance=prov, licence=licence,
        extras={
            "n_used": np.array([r.n_used for r in rows]),
            "shrinkage": np.array([r.shrinkage for r in rows]),
            "condition": np.array([r.condition for r in rows]),
            "heldout_ll": ll_c, "heldout_ll_pooled": ll_p,
        },
    )  # fmt: skip
    return rec, report

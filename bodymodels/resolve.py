"""Finding body-model files: explicit path → environment variable → user folder → built-in.

Environment variables:
    ``DEMR_SMPL_MODEL``: path to an official SMPL file (``.pkl``/``.npz``) or a folder with one.
    ``DEMR_SMAL_MODEL``: path to an official SMAL file or a folder with one.
    ``DEMR_MODELS_DIR``: the user models folder (default ``$XDG_DATA_HOME/demr/models``, i.e.
        ``~/.local/share/demr/models``), searched for the official file names below.
"""

from __future__ import annotations

import logging
import os
from functools import lru_cache
from importlib import resources
from pathlib import Path

from bodymodels.data import BodyModelData
from bodymodels.loaders import load_model_file

__all__ = [
    "load_model",
    "resolve_model_path",
    "user_models_dir",
    "ModelNotFoundError",
    "BUILTIN_MODELS",
    "MODEL_SPECS",
]

log = logging.getLogger(__name__)

BUILTIN_MODELS = {"builtin_human": "demr_human.npz", "builtin_quadruped": "demr_quadruped.npz"}

# spec -> (env var, official file names in search order, built-in fallback or None, help)
MODEL_SPECS: dict[str, tuple[str, tuple[str, ...], str | None, str]] = {
    "human": ("DEMR_SMPL_MODEL", (), "builtin_human", ""),
    "quadruped": ("DEMR_SMAL_MODEL", (), "builtin_quadruped", ""),
    "smpl": (
        "DEMR_SMPL_MODEL",
        ("SMPL_NEUTRAL.pkl", "SMPL_NEUTRAL.npz", "basicmodel_neutral_lbs_10_207_0_v1.1.0.pkl",
         "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl", "basicmodel_m_lbs_10_207_0_v1.1.0.pkl",
         "basicModel_m_lbs_10_207_0_v1.0.0.pkl", "basicmodel_f_lbs_10_207_0_v1.1.0.pkl",
         "basicModel_f_lbs_10_207_0_v1.0.0.pkl", "SMPL_MALE.pkl", "SMPL_FEMALE.pkl"),
        None,
        "register and download SMPL at https://smpl.is.tue.mpg.de (Downloads: 'SMPL for Python')",
    ),
    "smal": (
        "DEMR_SMAL_MODEL",
        ("my_smpl_00781_4_all.pkl", "smal_CVPR2017.pkl"),
        None,
        "register and download SMAL at https://smal.is.tue.mpg.de (smal_CVPR2017.pkl), or the "
        "35-joint SMALST model my_smpl_00781_4_all.pkl distributed with SMALST/WLDO",
    ),
}  # fmt: skip
# "human"/"quadruped" search the same official names as "smpl"/"smal" before the fallback.
MODEL_SPECS["human"] = (*MODEL_SPECS["smpl"][:2], "builtin_human", MODEL_SPECS["smpl"][3])
MODEL_SPECS["quadruped"] = (*MODEL_SPECS["smal"][:2], "builtin_quadruped", MODEL_SPECS["smal"][3])


class ModelNotFoundError(FileNotFoundError):
    """An official model was asked for and none was found; the message says how to get one."""


def user_models_dir() -> Path:
    """The user models folder: ``$DEMR_MODELS_DIR`` or ``$XDG_DATA_HOME/demr/models``."""
    if os.environ.get("DEMR_MODELS_DIR"):
        return Path(os.environ["DEMR_MODELS_DIR"]).expanduser()
    xdg = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(xdg) / "demr" / "models"


def _builtin_path(name: str) -> Path:
    return Path(str(resources.files("bodymodels") / "data" / BUILTIN_MODELS[name]))


def _search_folder(folder: Path, names: tuple[str, ...]) -> Path | None:
    for sub in ("", "smpl", "smal", "SMPL", "SMAL"):
        for n in names:
            p = folder / sub / n
            if p.is_file():
                return p
    return None


def _how_to(spec: str) -> str:
    env, names, _, help_text = MODEL_SPECS[spec]
    return (
        f"To use the official model: {help_text}; then point DeMR at it in one of these ways: "
        f"(1) pass the file path (e.g. --model /path/{names[0]}), (2) set {env}=/path/to/file "
        f"or a folder holding it, (3) copy it into the user models folder {user_models_dir()} "
        f"(set DEMR_MODELS_DIR to move that folder). Searched file names: {', '.join(names)}."
    )


def resolve_model_path(spec: str) -> Path:
    """Resolve a model spec to a file, in the fixed order.

    Args:
        spec: a file path; ``"smpl"``/``"smal"`` (official model required); ``"human"`` /
            ``"quadruped"`` (official if found, else built-in); ``"builtin_human"`` /
            ``"builtin_quadruped"``.

    Raises:
        ModelNotFoundError: an explicitly requested file or official model is missing.
    """
    if spec in BUILTIN_MODELS:
        return _builtin_path(spec)
    if spec not in MODEL_SPECS:
        p = Path(spec).expanduser()
        if p.is_file():
            return p
        kind = "smal" if "smal" in p.name.lower() else "smpl"
        raise ModelNotFoundError(f"model file {p} does not exist. {_how_to(kind)}")
    env, names, fallback, _ = MODEL_SPECS[spec]
    if os.environ.get(env):
        p = Path(os.environ[env]).expanduser()
        found = p if p.is_file() else (_search_folder(p, names) if p.is_dir() else None)
        if found is None:
            raise ModelNotFoundError(
                f"{env}={os.environ[env]} names no readable model file. "
                f"{_how_to('smpl' if 'SMPL' in env else 'smal')}"
            )
        return found
    found = _search_folder(user_models_dir(), names)
    if found is not None:
        return found
    if fallback is None:
        raise ModelNotFoundError(f"no official {spec.upper()} model found. {_how_to(spec)}")
    return _builtin_path(fallback)


@lru_cache(maxsize=16)
def _load_cached(path: str, mtime: float) -> BodyModelData:
    return load_model_file(path)


def load_model(spec: str = "human") -> BodyModelData:
    """Resolve ``spec`` (see :func:`resolve_model_path`) and load the model record (cached)."""
    path = resolve_model_path(spec)
    if not path.is_file():
        raise ModelNotFoundError(
            f"built-in model file {path} is missing from the installation; reinstall demr"
        )
    log.debug("model %r -> %s", spec, path)
    return _load_cached(str(path), path.stat().st_mtime)

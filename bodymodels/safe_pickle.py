"""Restricted unpickling of SMPL/SMAL model files.

Pickles are code: a pickle can name any importable callable. The official SMPL/SMAL files
were written by Python 2 with chumpy objects inside; DeMR reads them without chumpy and
without executing anything but a short allow-list:

- numpy array/dtype/scalar reconstruction (old ``numpy.core`` and new ``numpy._core`` names),
- scipy.sparse CSC/CSR/COO matrices (any of their historical module paths),
- Python builtins ``object``, ``set``, ``frozenset``, ``list``, ``dict``, ``tuple``, ``slice``
  and ``copy_reg/copyreg._reconstructor`` (only for allowed classes),
- chumpy classes, replaced by :class:`ChumpyStandIn`, which keeps the pickled state and is
  converted to its ``x`` array after loading.

Anything else raises :class:`UnsafePickleError` naming the refused global.
"""

from __future__ import annotations

import copyreg
import pickle
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["UnsafePickleError", "ChumpyStandIn", "load_pickle"]


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside the allow-list."""


class ChumpyStandIn:
    """Inert replacement for a chumpy object: records its class name and pickled state."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._chumpy_class = type(self).__name__
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def to_array(self) -> np.ndarray:
        """The array value of a plain ``chumpy.Ch`` (its ``x`` field)."""
        if isinstance(self.state, dict) and "x" in self.state:
            return np.asarray(_convert(self.state["x"]))
        raise UnsafePickleError(
            f"chumpy object of class {self._chumpy_class!r} has no stored value 'x'; only plain "
            "chumpy.Ch values can be read without chumpy (re-save the file with numpy arrays)"
        )


def _chumpy_class(name: str) -> type:
    return type(name, (ChumpyStandIn,), {})


def _safe_reconstructor(cls: type, base: type, state: Any) -> Any:
    """Replacement for ``copyreg._reconstructor`` limited to allowed classes."""
    if isinstance(cls, type) and issubclass(cls, ChumpyStandIn):
        return cls()
    allowed = _RestrictedUnpickler.allowed_classes()
    if cls in (set, frozenset, list, dict, tuple) or (cls in allowed and base is object):
        return copyreg._reconstructor(cls, base, state)  # type: ignore[attr-defined]
    raise UnsafePickleError(f"copyreg reconstruction of {cls!r} is not allowed")


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` restricted to the text encodings pickle itself uses."""
    if encoding not in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        raise UnsafePickleError(f"pickle asks for codec {encoding!r}")
    return text.encode(encoding)


def _numpy_globals() -> dict[tuple[str, str], Any]:
    from numpy.lib import format as _fmt  # noqa: F401  (ensures numpy fully imported)

    reconstruct = np.ndarray.__reduce__(np.zeros(1))[0]  # numpy's _reconstruct
    try:
        from numpy._core.multiarray import scalar as np_scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import scalar as np_scalar  # type: ignore[no-redef]
    out: dict[tuple[str, str], Any] = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(mod, "_reconstruct")] = reconstruct
        out[(mod, "scalar")] = np_scalar
    for mod in ("numpy", "numpy.core.numeric", "numpy._core.numeric"):
        out[(mod, "ndarray")] = np.ndarray
        out[(mod, "dtype")] = np.dtype
    return out


def _sparse_globals() -> dict[tuple[str, str], Any]:
    import scipy.sparse as sp

    out: dict[tuple[str, str], Any] = {}
    for kind in ("csc", "csr", "coo"):
        cls = getattr(sp, f"{kind}_matrix")
        for mod in ("scipy.sparse", f"scipy.sparse.{kind}", f"scipy.sparse._{kind}"):
            out[(mod, f"{kind}_matrix")] = cls
    return out


_BUILTINS = {
    name: getattr(__import__("builtins"), name)
    for name in ("object", "set", "frozenset", "list", "dict", "tuple", "slice")
}


class _RestrictedUnpickler(pickle.Unpickler):
    _allowed: dict[tuple[str, str], Any] | None = None

    @classmethod
    def allowed_globals(cls) -> dict[tuple[str, str], Any]:
        if cls._allowed is None:
            cls._allowed = {**_numpy_globals(), **_sparse_globals()}
        return cls._allowed

    @classmethod
    def allowed_classes(cls) -> set[type]:
        return {v for v in cls.allowed_globals().values() if isinstance(v, type)}

    def find_class(self, module: str, name: str) -> Any:
        if module.split(".")[0] == "chumpy":
            return _chumpy_class(name)
        if module in ("__builtin__", "builtins") and name in _BUILTINS:
            return _BUILTINS[name]
        if module == "_codecs" and name == "encode":  # bytes in Python 3 protocol-2 pickles
            return _latin1_encode
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return _safe_reconstructor
        try:
            return self.allowed_globals()[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refusing to load global {module}.{name}: body-model pickles may only contain "
                "numpy arrays, scipy.sparse matrices and chumpy values"
            ) from None


def _convert(obj: Any) -> Any:
    """Replace chumpy stand-ins by numpy arrays, recursively through containers."""
    if isinstance(obj, ChumpyStandIn):
        return obj.to_array()
    if isinstance(obj, dict):
        return {k: _convert(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_convert(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_convert(v) for v in obj)
    return obj


def load_pickle(path: str | Path) -> Any:
    """Load a SMPL/SMAL-style pickle safely.

    Args:
        path: the ``.pkl`` file.

    Returns:
        The unpickled object with every chumpy value replaced by a numpy array.

    Raises:
        FileNotFoundError: no such file.
        UnsafePickleError: the pickle names a global outside the allow-list.
        ValueError: the file is truncated or not a pickle (the message names the file).
    """
    path = Path(path)
    with path.open("rb") as fh:
        try:
            obj = _RestrictedUnpickler(fh, encoding="latin1").load()
        except UnsafePickleError as exc:
            raise UnsafePickleError(f"{path}: {exc}") from None
        except (EOFError, pickle.UnpicklingError, ValueError, TypeError, IndexError) as exc:
            raise ValueError(
                f"{path}: not a readable pickle (truncated or corrupt?): {exc}"
            ) from exc
    return _convert(obj)

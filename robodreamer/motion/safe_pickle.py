"""Load pickled motion files without running their code: :func:`safe_load_pickle`.

``pickle.load`` calls whatever global a file names (``os.system``, ``builtins.open``,
any class with a ``__reduce__``), so a motion file from the internet could run code on
load. :class:`RestrictedUnpickler` admits only the globals needed to rebuild plain
containers, numbers, strings and numpy arrays; any other global raises
:class:`MotionFormatError` naming it, before anything is called. Dicts, lists, tuples,
strings, bytes, ints, floats, bools and None need no global at all.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

from robodreamer.motion.clip import MotionFormatError

# (module, name) pairs that rebuild numpy arrays / scalars / dtypes and plain containers.
# numpy 2 pickles name ``numpy._core``; files written with numpy 1 name ``numpy.core``.
_ALLOWED_GLOBALS: dict[tuple[str, str], object] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("__builtin__", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("__builtin__", "complex"): complex,
}
_np_core = np._core if hasattr(np, "_core") else np.core  # numpy >= 2 / numpy 1
for _mod in ("numpy.core", "numpy._core"):
    _ALLOWED_GLOBALS[(f"{_mod}.multiarray", "_reconstruct")] = _np_core.multiarray._reconstruct
    _ALLOWED_GLOBALS[(f"{_mod}.multiarray", "scalar")] = _np_core.multiarray.scalar
    _ALLOWED_GLOBALS[(f"{_mod}.numeric", "_frombuffer")] = _np_core.numeric._frombuffer


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    """Protocol-2 pickles store bytes as ``_codecs.encode(str, 'latin1')``; only text codecs admitted."""
    if not isinstance(obj, str) or encoding not in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        raise pickle.UnpicklingError(f"refused _codecs.encode({type(obj).__name__}, {encoding!r})")
    return obj.encode(encoding, errors)


_ALLOWED_GLOBALS[("_codecs", "encode")] = _codecs_encode


class _Refused(pickle.UnpicklingError):
    """A global outside the allow-list (carries its dotted name)."""

    def __init__(self, name: str):
        super().__init__(name)
        self.name = name


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler whose ``find_class`` only returns the allow-listed numpy/container globals."""

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise _Refused(f"{module}.{name}") from None

    def persistent_load(self, pid):
        raise _Refused(f"persistent id {pid!r}")


def safe_load_pickle(path: str | Path):
    """Unpickle ``path`` admitting only plain containers, numbers, strings and numpy arrays.

    Raises:
        MotionFormatError: the file names any other global (the message names it; nothing
            was called), or is not a readable pickle.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except _Refused as exc:
        raise MotionFormatError(
            f"{path}: refused to load pickle global '{exc.name}' (only plain containers, numbers, strings and "
            "numpy arrays are allowed; nothing was executed)"
        ) from None
    except (
        pickle.UnpicklingError,
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
        MemoryError,
        OSError,
    ) as exc:
        raise MotionFormatError(f"{path}: not a readable pickle: {type(exc).__name__}: {exc}") from None

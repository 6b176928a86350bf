"""Checkpoints that let a killed run continue: modules, optimiser, config, step, RNG.

One file per save (``torch.save`` of a dict). Every file holds only what
``torch.load(weights_only=True)`` accepts (tensors, plain containers, numbers, strings): the
config is stored as a plain dict (``dataclasses.asdict``) and rebuilt on load, the RNG states
as tensors. Every load goes through :func:`safe_load`, which refuses a file that needs any
other global with one line naming the global and the file, so loading a checkpoint someone
else made never runs code. A save writes a temp file, fsyncs it and ``os.replace``-s it over
the target, so a run killed during a save keeps its previous complete ``latest.pt``.

Checkpoints written before the safe format (numpy RNG state pickled as an ndarray) are
converted once, knowingly, by ``robodreamer convert-checkpoint OLD NEW --trust``
(:func:`convert_checkpoint`).
"""

from __future__ import annotations

import collections
import dataclasses
import os
import pickle
import random
import re
import sys
from pathlib import Path

import numpy as np
import torch

# The only classes a checkpoint may need beyond torch's weights_only defaults: none. Admit one
# here, and only here, if a payload ever has to hold it (torch.serialization.add_safe_globals).
SAFE_GLOBALS: list = []
if SAFE_GLOBALS:
    torch.serialization.add_safe_globals(SAFE_GLOBALS)


class UnsafeCheckpointError(ValueError):
    """A checkpoint needs a global that ``weights_only=True`` loading does not admit."""


def safe_load(path: str | Path) -> object:
    """``torch.load(path, weights_only=True)`` on the CPU, with one-line errors.

    Raises:
        FileNotFoundError: no file at ``path``.
        UnsafeCheckpointError: the file needs a global outside the allowlist (it is not loaded).
        ValueError: the file is not a readable torch file (truncated, or something else).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        names = _refused_globals(path) or re.findall(r"GLOBAL (\S+) was not an allowed global", str(exc))
        if names:
            what = f"the global{'s' if len(names) > 1 else ''} {', '.join(names)}"
        else:
            what = "a construct that weights_only loading refuses"
        raise UnsafeCheckpointError(
            f"refused to load {path}: it needs {what}, which a RoboDreamer checkpoint never holds (loading it could run "
            "code); if you trust its author, convert it once: robodreamer convert-checkpoint OLD NEW --trust"
        ) from None
    except (RuntimeError, EOFError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path} is not a readable checkpoint (truncated or not a torch file): {first}") from None


def _refused_globals(path: Path) -> list[str]:
    """The globals of ``path`` outside the allowlist, read from its pickle without running it."""
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # a file torch cannot scan: the caller falls back to the load error's text
        return []


def rng_state() -> dict:
    """The torch, numpy and Python RNG states, as tensors and numbers."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, words, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(name),
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": int(version), "state": torch.tensor(words, dtype=torch.int64), "gauss_next": gauss_next},
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        (n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    p = state["python"]
    random.setstate((p["version"], tuple(int(w) for w in p["state"].tolist()), p["gauss_next"]))


def atomic_save(payload: dict, path: str | Path) -> Path:
    """``torch.save`` to ``path.tmp``, fsync, then ``os.replace`` onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def save_checkpoint(
    path: str | Path,
    *,
    modules: dict[str, torch.nn.Module],
    optimizer: torch.optim.Optimizer | None,
    config,
    step: int,
    extra: dict | None = None,
) -> Path:
    """Write ``path`` atomically (and return it). ``config`` may be a dataclass or a dict."""
    payload = {
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "config": dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config),
        "step": int(step),
        "rng": rng_state(),
        "extra": extra or {},
    }
    return atomic_save(payload, path)


def load_payload(path: str | Path) -> dict:
    """The payload dict of a RoboDreamer checkpoint, loaded with ``weights_only=True``."""
    payload = safe_load(path)
    if not isinstance(payload, dict) or "modules" not in payload or "config" not in payload:
        raise ValueError(f"{path} is not a RoboDreamer checkpoint (expected a dict with 'modules' and 'config')")
    return payload


def load_checkpoint(
    path: str | Path,
    *,
    modules: dict[str, torch.nn.Module] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    restore_rng: bool = True,
) -> dict:
    """Load ``path`` into ``modules`` / ``optimizer`` (when given) and return the payload."""
    path = Path(path)
    payload = load_payload(path)
    for k, m in (modules or {}).items():
        load_module_state(m, payload, k, path)
    if optimizer is not None and payload.get("optimizer") is not None:
        optimizer.load_state_dict(payload["optimizer"])
    if restore_rng:
        set_rng_state(payload["rng"])
    return payload


def load_module_state(module: torch.nn.Module, payload: dict, name: str, path: str | Path) -> None:
    """Load ``payload["modules"][name]`` into ``module``; a missing or mismatching state is a
    one-line ValueError."""
    states = payload["modules"]
    if not isinstance(states, dict) or name not in states:
        raise ValueError(
            f"checkpoint {path} has no module '{name}' (has {sorted(states) if isinstance(states, dict) else []})"
        )
    try:
        module.load_state_dict(states[name])
    except (RuntimeError, TypeError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"checkpoint {path}: module '{name}' does not fit its config: {first}") from None


def config_from_dict(cls, raw: dict, path: str | Path):
    """Rebuild the config dataclass ``cls`` from its stored ``dataclasses.asdict`` form
    (nested dataclass fields included); an unknown field is a one-line ValueError."""
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: the stored config is a {type(raw).__name__}, expected a dict")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ValueError(f"{path}: the stored {cls.__name__} has fields this version does not know: {unknown}")
    values = {}
    for k, v in raw.items():
        default = names[k].default_factory if names[k].default_factory is not dataclasses.MISSING else None
        nested = default() if default is not None else None
        values[k] = config_from_dict(type(nested), v, path) if dataclasses.is_dataclass(nested) else v
    return cls(**values)


def checkpoint_kind(payload: dict) -> str:
    """``"teacher"`` or ``"student"`` for a loaded checkpoint payload (by its config's fields)."""
    kind = payload.get("extra", {}).get("kind")
    if kind in ("teacher", "student"):
        return kind
    cfg = payload.get("config", {})
    if "ppo" in cfg:
        return "teacher"
    if "masking" in cfg:
        return "student"
    raise ValueError("checkpoint holds neither a teacher nor a student config")


def _plain(value, where: str):
    """``value`` with numpy arrays as tensors and numpy scalars as numbers; anything that is not
    a tensor, plain container, number, string or None is a ValueError naming ``where``."""
    if isinstance(value, (torch.Tensor, bool, int, float, str, type(None))):
        return value
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        out = {k: _plain(v, f"{where}/{k}") for k, v in value.items()}
        return collections.OrderedDict(out) if isinstance(value, collections.OrderedDict) else out
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v, f"{where}/{i}") for i, v in enumerate(value))
    raise ValueError(f"cannot convert {where}: a {type(value).__module__}.{type(value).__qualname__} has no safe form")


def convert_checkpoint(old: str | Path, new: str | Path) -> Path:
    """Rewrite a checkpoint of the old format (loaded with ``weights_only=False``: this runs
    any code ``old`` holds, so call it only on a file you trust) in the safe format at ``new``;
    returns ``new``, which then loads with ``weights_only=True``."""
    old, new = Path(old), Path(new)
    if not old.is_file():
        raise FileNotFoundError(f"no checkpoint at {old}")
    if new.resolve() == old.resolve():
        raise ValueError(f"write the converted checkpoint to a new path, not over {old}")
    print(f"convert-checkpoint: warning: loading {old} with weights_only=False runs any code it holds", file=sys.stderr)
    payload = torch.load(old, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or "modules" not in payload or "config" not in payload:
        raise ValueError(f"{old} is not a RoboDreamer checkpoint (expected a dict with 'modules' and 'config')")
    out = {k: _plain(v, k) for k, v in payload.items() if k != "rng"}
    out["config"] = (
        dataclasses.asdict(payload["config"]) if dataclasses.is_dataclass(payload["config"]) else out["config"]
    )
    rng = payload.get("rng")
    if isinstance(rng, dict) and isinstance(rng.get("numpy"), dict):  # already the tensor form
        out["rng"] = _plain(rng, "rng")
    elif rng is not None:  # old format: numpy's state tuple with an ndarray, Python's as a tuple
        name, keys, pos, has_gauss, cached = rng["numpy"]
        version, words, gauss_next = rng["python"]
        out["rng"] = {
            "torch": rng["torch"],
            "numpy": {
                "name": str(name),
                "keys": torch.from_numpy(np.asarray(keys).astype(np.int64)),
                "pos": int(pos),
                "has_gauss": int(has_gauss),
                "cached_gaussian": float(cached),
            },
            "python": {
                "version": int(version),
                "state": torch.tensor(words, dtype=torch.int64),
                "gauss_next": gauss_next,
            },
        }
    atomic_save(out, new)
    load_payload(new)  # the result must load safely
    return new

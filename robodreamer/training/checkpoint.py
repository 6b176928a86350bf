"""Checkpoints that let a killed run continue exactly: modules, optimiser, config, step, RNG.

One file per save (``torch.save`` of a dict); ``latest.pt`` is replaced atomically so a
crash during a save never leaves a broken "latest".
"""

from __future__ import annotations

import dataclasses
import os
import random
from pathlib import Path

import numpy as np
import torch


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: str | Path, *, modules: dict[str, torch.nn.Module], optimizer: torch.optim.Optimizer | None,
                    config, step: int, extra: dict | None = None) -> Path:
    """Write ``path`` (and return it). ``config`` may be a dataclass or a dict."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "config": dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config),
        "step": int(step),
        "rng": rng_state(),
        "extra": extra or {},
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, *, modules: dict[str, torch.nn.Module] | None = None,
                    optimizer: torch.optim.Optimizer | None = None, restore_rng: bool = True) -> dict:
    """Load ``path`` into ``modules`` / ``optimizer`` (when given) and return the payload."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    for k, m in (modules or {}).items():
        if k not in payload["modules"]:
            raise KeyError(f"checkpoint {path} has no module '{k}' (has {sorted(payload['modules'])})")
        m.load_state_dict(payload["modules"][k])
    if optimizer is not None and payload.get("optimizer") is not None:
        optimizer.load_state_dict(payload["optimizer"])
    if restore_rng:
        set_rng_state(payload["rng"])
    return payload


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


def load_policy(path: str | Path):
    """Any policy checkpoint (``teacher.pt``, ``student.pt``, ``latest.pt``) -> ``(policy, cfg, kind)``.

    ``policy`` is the TemporalPolicy in eval mode with gradients off; ``kind`` is "teacher"
    (440-d clean privileged tokens) or "student" (154-d policy tokens).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or "modules" not in payload or "config" not in payload:
        raise ValueError(f"{path} is not a RoboDreamer checkpoint (expected a dict with 'modules' and 'config')")
    kind = checkpoint_kind(payload)
    if kind == "teacher":
        from robodreamer.training.teacher import load_teacher as load
    else:
        from robodreamer.training.student import load_student as load
    policy, cfg = load(path)
    return policy, cfg, kind

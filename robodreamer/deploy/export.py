"""Export a trained TemporalPolicy (student or teacher) to ONNX or TorchScript for deployment.

:func:`export_policy` loads a checkpoint (``robodreamer.training.policies.load_policy``)
and writes one self-contained model: the observation normaliser (``RunningNorm``), the
zeroing of hidden slots, the learnable [M] token and the action head are all inside it,
so the deploy side feeds raw observation tokens and gets raw actions.

Two modes:

``"windowed"`` (any backbone), inputs / outputs (``B`` is dynamic, ``h`` = ``history``):

- ``window`` ``(B, h, D)`` float32: the last ``h`` raw observation tokens, oldest first
  (``D`` = 154 for a student, 160 for one with the state estimate, 440 for a teacher: clean
  policy obs ++ privileged obs);
- ``valid`` ``(B, h)`` float32: 1.0 for real slots, 0.0 for slots before the episode
  start (those must be *leading*: after ``k`` steps exactly ``min(k + 1, h)`` trailing
  slots are valid);
- ``mask`` ``(B, h)`` float32: 1.0 where the slot is replaced by [M] (dropped observation,
  or a future slot for chunking / refinement), 0.0 otherwise. Values of hidden slots are
  ignored (they may be anything, NaN included).
- output ``actions`` ``(B, h, 29)`` float32: the action mean at every window position;
  position ``-1`` is ``a_t`` for plain inference, the inference modes pick others
  (``robodreamer.deploy.runner``).

Float 0/1 was chosen over bool for ``valid`` / ``mask`` because every ONNX runtime binding
handles float32 tensors; the model thresholds them at 0.5.

``"recurrent"`` (Mamba backbone only): one O(1) step with the recurrent state carried by
the caller. Inputs ``obs`` ``(B, D)``, ``masked`` ``(B,)`` float32 (1.0: feed [M] instead of
``obs``), then per Mamba layer ``i`` ``conv_state_{i}`` ``(B, d_inner, d_conv - 1)`` and
``ssm_state_{i}`` ``(B, d_inner, d_state)`` float32 (zeros at an episode start); outputs
``action`` ``(B, 29)`` and ``new_conv_state_{i}`` / ``new_ssm_state_{i}``. It equals the
windowed model's last position over the first ``h`` steps of an episode when no slot's
mask changes while in the window (see ``RecurrentMambaPolicy``).

The Mamba scan is exported through its ``"reference"`` path (pure PyTorch, a line-by-line
port of mamba_ssm's ``selective_scan_ref``), never the fused C++ kernel. ONNX uses the
``torch.export``-based exporter (``torch.onnx.export(..., dynamo=True)``, needs
``onnxscript``); the legacy TorchScript-based exporter fails on ``aten::rms_norm`` (no
ONNX symbolic up to opset 20 in torch 2.13). TorchScript uses ``torch.jit.trace``.

Metadata (:func:`policy_metadata`): written as a JSON sidecar ``out_path + ".json"`` and
embedded in the model (ONNX ``metadata_props`` key ``"robodreamer"``; TorchScript extra
file ``"robodreamer.json"``). :func:`read_metadata` reads either.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import logging
import math
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from robodreamer.assets import g1_constants as C
from robodreamer.envs.mdp.observations import (
    POLICY_OBS_DIM,
    POLICY_OBS_TERMS,
    PRIVILEGED_OBS_DIM,
    PRIVILEGED_OBS_TERMS,
    STATE_ESTIMATE_DIM,
    STATE_ESTIMATE_TERMS,
)

__all__ = [
    "export_policy",
    "policy_metadata",
    "read_metadata",
    "FORMATS",
    "MODES",
    "METADATA_KEY",
    "TORCHSCRIPT_EXTRA_FILE",
    "CONTROL_RATE_HZ",
    "PRIVILEGED_OBS_TERMS",
]

FORMATS = ("onnx", "torchscript")
MODES = ("windowed", "recurrent")
METADATA_KEY = "robodreamer"
TORCHSCRIPT_EXTRA_FILE = "robodreamer.json"
METADATA_VERSION = 1
CONTROL_RATE_HZ = 50.0
#: the scan used inside exported graphs (pure PyTorch)
EXPORT_SCAN = "reference"


# ----------------------------------------------------------------------------------------
# export wrappers
# ----------------------------------------------------------------------------------------


def _export_copy(policy: nn.Module, branch_free: bool) -> nn.Module:
    """A frozen copy of ``policy`` whose Mamba backbone (if any) uses the pure-PyTorch scan.

    ``branch_free`` (ONNX): ``TemporalPolicy.tokens`` has a fast path for unclipped
    normalisers that branches on the batch size (it folds the normaliser into the projection
    for big batches); ``torch.export`` would turn that branch into a guard on the dynamic batch
    (batch <= 16 for h = 8). An infinite clip is the identity and selects the path without
    that branch; both paths give the same tokens (hidden slots are replaced either way).
    ``torch.jit.trace`` (TorchScript) records whichever branch the example batch takes, which
    is equally valid for every batch size, so it keeps the policy as it is (its other path uses
    a tensor-and-bool op that the tracer cannot record).
    """
    p = copy.deepcopy(policy).eval().requires_grad_(False)
    if hasattr(p.backbone, "scan"):
        p.backbone.scan = EXPORT_SCAN
    if branch_free and p.obs_norm.clip is None:
        p.obs_norm.clip = math.inf
    return p


class WindowedExport(nn.Module):
    """(window (B, h, D), valid (B, h), mask (B, h)) float32 -> actions (B, h, 29)."""

    def __init__(self, policy: nn.Module, branch_free: bool = True):
        super().__init__()
        self.policy = _export_copy(policy, branch_free)

    def forward(self, window: torch.Tensor, valid: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.policy(window, valid > 0.5, mask > 0.5)[0]


class RecurrentExport(nn.Module):
    """(obs (B, D), masked (B,), conv_state_0, ssm_state_0, ...) -> (action (B, 29), new states ...)."""

    def __init__(self, policy: nn.Module, branch_free: bool = True):
        super().__init__()
        if not hasattr(policy.backbone, "step"):
            raise ValueError(f"recurrent export needs a Mamba backbone, this policy has {policy.backbone_name!r}")
        self.policy = _export_copy(policy, branch_free)
        self.n_layers = len(self.policy.backbone.mamba.layers)

    def forward(self, obs: torch.Tensor, masked: torch.Tensor, *states: torch.Tensor):
        from robodreamer.modules.mamba import MambaLayerState

        if len(states) != 2 * self.n_layers:
            raise ValueError(f"expected {2 * self.n_layers} state tensors, got {len(states)}")
        state = tuple(MambaLayerState(states[2 * i], states[2 * i + 1]) for i in range(self.n_layers))
        tok = self.policy.embed(obs, masked > 0.5)
        feat, new = self.policy.backbone.mamba.step(tok, state, scan=EXPORT_SCAN)
        out = [self.policy.action_head(feat) + self.policy.reference_prior(obs, None, masked > 0.5)]
        for s in new:
            out += [s.conv_state, s.ssm_state]
        return tuple(out)


def recurrent_state_spec(policy: nn.Module) -> list[dict]:
    """Name and per-sample shape of every recurrent state tensor (Mamba backbone)."""
    spec = []
    for i, layer in enumerate(policy.backbone.mamba.layers):
        m = layer.mixer
        spec.append({"name": f"conv_state_{i}", "shape": [m.d_inner, m.d_conv - 1]})
        spec.append({"name": f"ssm_state_{i}", "shape": [m.d_inner, m.d_state]})
    return spec


# ----------------------------------------------------------------------------------------
# metadata
# ----------------------------------------------------------------------------------------


def _floats(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


def policy_metadata(policy: nn.Module, cfg, kind: str, mode: str, fmt: str, checkpoint: str | None = None) -> dict:
    """Everything the deploy side needs besides the weights (JSON-serialisable)."""
    h = int(cfg.history)
    D = int(policy.obs_dim)
    if kind == "student":
        terms = list(POLICY_OBS_TERMS)
        if D == POLICY_OBS_DIM + STATE_ESTIMATE_DIM:  # a student with the state estimate (StudentConfig.state_estimate)
            terms += [(name, dim) for name, dim, _ in STATE_ESTIMATE_TERMS]
    else:
        terms = list(POLICY_OBS_TERMS) + list(PRIVILEGED_OBS_TERMS)
    meta = {
        "format_version": METADATA_VERSION,
        "format": fmt,
        "mode": mode,
        "kind": kind,
        "backbone": policy.backbone_name,
        "history": h,
        "obs_dim": D,
        "action_dim": int(policy.action_dim),
        "d_model": int(policy.d_model),
        "mask_scope": policy.mask_scope,
        "control_rate_hz": CONTROL_RATE_HZ,
        "control_dt": 1.0 / CONTROL_RATE_HZ,
        "clip": getattr(cfg, "clip", None),
        "checkpoint": checkpoint,
        "observation": {
            "token": f"student: the {D}-d policy observation (noisy on the robot, as in training)"
            if kind == "student"
            else "teacher: clean 154-d policy observation ++ 286-d privileged observation",
            "terms": [{"name": n, "dim": d} for n, d in terms],
            "window_order": "oldest first; the last slot is the current observation",
        },
        "joint_names": list(C.JOINT_NAMES),
        "default_joint_pos": _floats(C.DEFAULT_JOINT_POS),
        "action_scale": _floats(C.ACTION_SCALE),
        "kp": _floats(C.KP),
        "kd": _floats(C.KD),
        "effort_limit": _floats(C.EFFORT_LIMIT),
        "action_convention": "joint_target[j] = default_joint_pos[j] + action_scale[j] * action[j] (rad, joint_names "
        "order), tracked by a PD loop tau = kp (target - q) - kd dq clamped to effort_limit; the "
        "raw action is not clipped and is what the 'actions' observation term repeats next step",
    }
    if mode == "windowed":
        meta["inputs"] = [
            {"name": "window", "shape": ["B", h, D], "dtype": "float32", "meaning": "raw observation tokens"},
            {
                "name": "valid",
                "shape": ["B", h],
                "dtype": "float32",
                "meaning": "1 = real slot, 0 = before the episode start (leading slots only)",
            },
            {"name": "mask", "shape": ["B", h], "dtype": "float32", "meaning": "1 = slot replaced by [M]"},
        ]
        meta["outputs"] = [
            {
                "name": "actions",
                "shape": ["B", h, int(policy.action_dim)],
                "dtype": "float32",
                "meaning": "action mean per window position; [-1] = a_t",
            }
        ]
    else:
        spec = recurrent_state_spec(policy)
        meta["state"] = spec
        meta["inputs"] = [
            {"name": "obs", "shape": ["B", D], "dtype": "float32", "meaning": "current raw observation token"},
            {"name": "masked", "shape": ["B"], "dtype": "float32", "meaning": "1 = feed [M] instead of obs"},
        ] + [
            {
                "name": s["name"],
                "shape": ["B", *s["shape"]],
                "dtype": "float32",
                "meaning": "recurrent state (zeros at an episode start)",
            }
            for s in spec
        ]
        meta["outputs"] = [
            {"name": "action", "shape": ["B", int(policy.action_dim)], "dtype": "float32", "meaning": "a_t"}
        ] + [
            {
                "name": "new_" + s["name"],
                "shape": ["B", *s["shape"]],
                "dtype": "float32",
                "meaning": "state to feed at the next step",
            }
            for s in spec
        ]
    return meta


def jit_load(path: str | Path, **kwargs):
    """``torch.jit.load`` on CPU without its deprecation warning (TorchScript still loads fine
    in torch 2.13; the warning points at ``torch.export``, which has no self-contained runtime
    file format for C++ deployment yet)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.load(str(path), map_location="cpu", **kwargs)


def read_metadata(path: str | Path) -> dict:
    """The metadata of an exported model: its JSON sidecar if present, else the embedded copy."""
    path = Path(path)
    side = Path(str(path) + ".json")
    if side.is_file():
        return json.loads(side.read_text())
    if not path.is_file():
        raise FileNotFoundError(f"no exported model at {path}")
    if path.suffix == ".onnx":
        import onnx

        model = onnx.load(str(path), load_external_data=False)
        for p in model.metadata_props:
            if p.key == METADATA_KEY:
                return json.loads(p.value)
        raise ValueError(f"{path} has no '{METADATA_KEY}' metadata")
    extra = {TORCHSCRIPT_EXTRA_FILE: ""}
    jit_load(path, _extra_files=extra)
    if not extra[TORCHSCRIPT_EXTRA_FILE]:
        raise ValueError(f"{path} has no '{TORCHSCRIPT_EXTRA_FILE}' extra file")
    return json.loads(extra[TORCHSCRIPT_EXTRA_FILE])


# ----------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------


def _example_inputs(policy: nn.Module, h: int, mode: str, batch: int = 2):
    g = torch.Generator().manual_seed(0)
    D = policy.obs_dim
    if mode == "windowed":
        window = torch.randn(batch, h, D, generator=g)
        valid = torch.ones(batch, h)
        valid[0, : h // 2] = 0.0
        mask = torch.zeros(batch, h)
        mask[:, -1] = 1.0
        return (window, valid, mask), ["window", "valid", "mask"], ["actions"]
    obs = torch.randn(batch, D, generator=g)
    masked = torch.zeros(batch)
    spec = recurrent_state_spec(policy)
    states = tuple(torch.zeros(batch, *s["shape"]) for s in spec)
    names = ["obs", "masked"] + [s["name"] for s in spec]
    return (obs, masked, *states), names, ["action"] + ["new_" + s["name"] for s in spec]


def export_policy(
    checkpoint: str | Path, out_path: str | Path, format: str = "onnx", mode: str = "windowed", verbose: bool = False
) -> dict:
    """Export the policy of ``checkpoint`` to ``out_path``; returns the metadata written.

    Args:
        checkpoint: a ``teacher.pt`` / ``student.pt`` / ``latest.pt`` checkpoint.
        out_path: the model file (conventionally ``.onnx`` or ``.pt``); its metadata goes to
            ``out_path + ".json"`` too.
        format: ``"onnx"`` or ``"torchscript"``.
        mode: ``"windowed"`` (any backbone) or ``"recurrent"`` (Mamba only).
        verbose: show the exporter's progress output.

    Raises:
        FileNotFoundError: no checkpoint file.
        ValueError: unknown format / mode, recurrent mode on a non-Mamba policy, or a file that
            is not a RoboDreamer checkpoint.
    """
    if format not in FORMATS:
        raise ValueError(f"unknown export format {format!r}; choose one of {FORMATS}")
    if mode not in MODES:
        raise ValueError(f"unknown export mode {mode!r}; choose one of {MODES}")
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint}")
    from robodreamer.training.policies import load_policy

    policy, cfg, kind = load_policy(checkpoint)
    if mode == "recurrent" and not hasattr(policy.backbone, "step"):
        raise ValueError(
            f"recurrent export needs a Mamba backbone; {checkpoint} has backbone {policy.backbone_name!r} "
            "(export it with mode='windowed')"
        )
    if kind == "teacher" and getattr(cfg, "reference_preview", ()):
        raise ValueError(
            f"{checkpoint} is a teacher whose token previews the reference {cfg.reference_preview} policy steps ahead "
            "(TeacherConfig.reference_preview); the deployment interface has no such input: export a student instead"
        )
    expected = (
        (POLICY_OBS_DIM, POLICY_OBS_DIM + STATE_ESTIMATE_DIM)
        if kind == "student"
        else (POLICY_OBS_DIM + PRIVILEGED_OBS_DIM,)
    )
    if policy.obs_dim not in expected:
        raise ValueError(f"{kind} checkpoint with obs_dim {policy.obs_dim}, expected one of {expected}")
    cls = WindowedExport if mode == "windowed" else RecurrentExport
    module = cls(policy, branch_free=format == "onnx")
    module.eval()
    meta = policy_metadata(policy, cfg, kind, mode, format, checkpoint=str(checkpoint))
    example, in_names, out_names = _example_inputs(policy, int(cfg.history), mode)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(meta, indent=1)
    quiet = contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())
    with torch.no_grad(), warnings.catch_warnings(), quiet, _quiet_logger("torch.onnx", not verbose):
        if not verbose:
            warnings.simplefilter("ignore")
        if format == "onnx":
            _export_onnx(module, example, in_names, out_names, out_path, text)
        else:
            traced = torch.jit.trace(module, example, check_trace=False)
            torch.jit.save(traced, str(out_path), _extra_files={TORCHSCRIPT_EXTRA_FILE: text})
    Path(str(out_path) + ".json").write_text(text)
    return meta


@contextlib.contextmanager
def _quiet_logger(name: str, enabled: bool):
    """Raise logger ``name`` to ERROR for the duration (the ONNX exporter logs optional-package notes)."""
    logger = logging.getLogger(name)
    old = logger.level
    if enabled:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(old)


def _export_onnx(module, example, in_names, out_names, out_path: Path, text: str) -> None:
    try:
        import onnx
        import onnxscript  # noqa: F401  (needed by the dynamo exporter)
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("ONNX export needs the 'export' extra: pip install -e .[export]") from exc
    batch = torch.export.Dim("batch")
    dynamic = {name: {0: batch} for name in in_names}
    if isinstance(module, RecurrentExport):  # forward(obs, masked, *states): varargs take a tuple of specs
        dynamic = {"obs": {0: batch}, "masked": {0: batch}, "states": tuple({0: batch} for _ in in_names[2:])}
    torch.onnx.export(
        module,
        example,
        str(out_path),
        dynamo=True,
        input_names=in_names,
        output_names=out_names,
        dynamic_shapes=dynamic,
        external_data=False,
        optimize=True,
        verbose=False,
        report=False,
    )
    model = onnx.load(str(out_path))
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, text
    onnx.save(model, str(out_path))

"""The two stages' policies: how each is built from its config, what the teacher reads, and how
either is rebuilt from a checkpoint.

- :func:`make_teacher_policy` / :func:`make_student_policy`: the TemporalPolicy of a
  ``TeacherConfig`` (440-d clean policy + privileged tokens) / ``StudentConfig`` (154-d policy
  tokens, 160-d with the state estimate; :func:`student_obs_dim`); :func:`teacher_in_keys`: the window keys the teacher reads.
- :func:`teacher_from_payload` / :func:`student_from_payload`: the frozen policy and its config
  from a loaded checkpoint payload; :func:`load_teacher` / :func:`load_student` from a file;
  :func:`load_policy`: either, by the checkpoint's kind.

Every load goes through ``robodreamer.training.checkpoint`` (``weights_only=True``).
"""

from __future__ import annotations

from pathlib import Path

from robodreamer import keys
from robodreamer.training.checkpoint import checkpoint_kind, config_from_dict, load_module_state, load_payload
from robodreamer.training.config import StudentConfig, TeacherConfig, backbone_kwargs

#: the teacher's token: the 154-d policy observation and the 286-d privileged observation (without a
#: reference preview: ``TeacherConfig.reference_preview`` adds 3 values per offset)
TEACHER_OBS_DIM = 154 + 286


def make_teacher_policy(cfg: TeacherConfig):
    """The teacher TemporalPolicy of ``cfg``; its ``reference_preview`` attribute names the preview
    offsets its token holds (the envs that feed it must emit them)."""
    from robodreamer.envs.mdp.observations import teacher_obs_dim
    from robodreamer.modules import TemporalPolicy

    policy = TemporalPolicy(
        teacher_obs_dim(cfg.reference_preview),
        backbone=cfg.backbone,
        role="teacher",
        window=cfg.history,
        d_model=cfg.d_model,
        init_log_std=cfg.init_log_std,
        backbone_kwargs=backbone_kwargs(cfg),
        reference_action=cfg.reference_action,
    )
    policy.reference_preview = tuple(cfg.reference_preview)
    return policy


def student_obs_dim(cfg: StudentConfig) -> int:
    """The student's token size: the 154-d policy observation, plus the 6-d state estimate
    with ``cfg.state_estimate``."""
    from robodreamer.envs.mdp.observations import POLICY_OBS_DIM, STATE_ESTIMATE_DIM

    return POLICY_OBS_DIM + (STATE_ESTIMATE_DIM if cfg.state_estimate else 0)


def make_student_policy(cfg: StudentConfig):
    """The student TemporalPolicy of ``cfg``; its observation head predicts the next clean token
    (state estimate included)."""
    from robodreamer.modules import TemporalPolicy

    dim = student_obs_dim(cfg)
    return TemporalPolicy(
        dim,
        pred_obs_dim=dim,
        backbone=cfg.backbone,
        role="student",
        window=cfg.history,
        mask_scope=cfg.mask_scope,
        d_model=cfg.d_model,
        backbone_kwargs=backbone_kwargs(cfg),
    )


def teacher_in_keys() -> list:
    return [keys.TEACHER_WINDOW, keys.TEACHER_WINDOW_VALID]


def _frozen_policy_from_payload(config_cls, make_policy, payload: dict, path: str | Path):
    """The policy ``make_policy`` builds from the payload's ``config_cls`` config, with the
    payload's ``"policy"`` weights, in eval mode and frozen; and that config."""
    cfg = config_from_dict(config_cls, payload["config"], path)
    policy = make_policy(cfg)
    load_module_state(policy, payload, "policy", path)
    policy.eval().requires_grad_(False)
    return policy, cfg


def teacher_from_payload(payload: dict, path: str | Path):
    """The frozen teacher TemporalPolicy and its config from a loaded checkpoint payload."""
    return _frozen_policy_from_payload(TeacherConfig, make_teacher_policy, payload, path)


def student_from_payload(payload: dict, path: str | Path):
    """The student TemporalPolicy (eval mode) and its config from a loaded checkpoint payload."""
    return _frozen_policy_from_payload(StudentConfig, make_student_policy, payload, path)


def load_teacher(path: str | Path):
    """The frozen teacher TemporalPolicy of a ``teacher.pt`` (or ``latest.pt``) checkpoint, and its
    config; loads with ``weights_only=True``."""
    return teacher_from_payload(load_payload(path), path)


def load_student(path: str | Path):
    """The student TemporalPolicy of a ``student.pt`` / ``latest.pt`` checkpoint (eval mode) and its
    config; loads with ``weights_only=True``."""
    return student_from_payload(load_payload(path), path)


def load_policy(path: str | Path):
    """Any policy checkpoint (``teacher.pt``, ``student.pt``, ``latest.pt``) -> ``(policy, cfg, kind)``.

    ``policy`` is the TemporalPolicy in eval mode with gradients off; ``kind`` is "teacher"
    (440-d clean privileged tokens) or "student" (154-d policy tokens). Loads with
    ``weights_only=True`` (``robodreamer.training.checkpoint.safe_load``).
    """
    payload = load_payload(path)
    kind = checkpoint_kind(payload)
    build = teacher_from_payload if kind == "teacher" else student_from_payload
    policy, cfg = build(payload, path)
    return policy, cfg, kind

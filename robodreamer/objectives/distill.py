"""Stage II objective: DAgger distillation under masking + lambda * consistency (docs/method.md §4).

``L = mean_{valid (n, j)} ||pi_S(O_masked)_j - a_T(t_j)||^2 / A + lambda * L_cons``

- ``pi_S(O_masked)_j``: the student's action mean at window position ``j``
  (``action_sequence``), recomputed on the stored masked, noisy window.
- ``a_T(t_j)``: the frozen teacher's deterministic action at the time of slot ``j``. The
  teacher labels one step at a time (``teacher_action``), so supervising every position
  needs the labels of the past ``h`` steps: :class:`~robodreamer.collectors.dagger.TeacherRelabel`
  keeps them in ``teacher_action_window`` (``(*B, h, 29)``, slot ``j`` = the label of
  ``policy_window`` slot ``j``) with its validity mask, carried between steps by
  :class:`~robodreamer.collectors.dagger.TeacherLabelHistory` on the env. Positions whose
  label slot is invalid (before the episode start) are ignored; masked slots *are*
  supervised (inferring them is the point of the masking).
- ``positions="last"`` supervises only the last position with ``teacher_action`` (no label
  window needed).
- The squared error is averaged over the action dims (MSE), and over the valid positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from robodreamer import keys
from robodreamer.modules.precision import check_update_precision, loss_autocast
from robodreamer.objectives.consistency import ConsistencyLoss, lambda_cons_property, masked_mean, zero_consistency

__all__ = ["DistillationLoss", "TEACHER_ACTION_WINDOW", "TEACHER_ACTION_WINDOW_VALID"]

#: (*B, h, 29) teacher labels aligned with the policy window (written by TeacherRelabel) and validity
TEACHER_ACTION_WINDOW = keys.TEACHER_ACTION_WINDOW
TEACHER_ACTION_WINDOW_VALID = keys.TEACHER_ACTION_WINDOW_VALID

_POSITIONS = ("all", "last")


class DistillationLoss(LossModule):
    """Per-position action MSE to the teacher's labels + ``lambda_cons * L_cons``.

    Args:
        student_network: module that writes ``action_sequence`` ``(*B, L, A)`` and
            ``pred_next_obs`` ``(*B, L, 154)`` from the stored student inputs (policy
            window, validity, mask). It is run once per call, on a shallow copy of the
            input without the stored outputs.
        lambda_cons: weight of the consistency term (1.0); 0 skips it.
        positions: ``"all"`` (every valid window position, label window needed) or
            ``"last"``.
        consistency: a :class:`ConsistencyLoss` to take keys / reduction from (its
            ``coeff`` is set to ``lambda_cons``); default: clean target =
            ``teacher_window[..., :154]`` (trailing ``L`` slots), next =
            ``("next", "teacher_obs")``.

        update_precision: ``"float32"`` or ``"bfloat16"`` (the forward under a bf16 autocast:
            bf16 matmuls in the student's body, its heads and the losses in fp32;
            ``robodreamer.modules.precision``).

    Keys (``set_keys``): ``action_sequence``, ``label_window``, ``label_valid``, ``label``
    (``teacher_action``, for ``positions="last"``).

    Output: ``loss_distill``, ``loss_consistency`` (weighted) and the unweighted
    ``consistency``.
    """

    @dataclass
    class _AcceptedKeys:
        action_sequence: NestedKey = keys.ACTION_SEQUENCE
        label_window: NestedKey = TEACHER_ACTION_WINDOW
        label_valid: NestedKey = TEACHER_ACTION_WINDOW_VALID
        label: NestedKey = keys.TEACHER_ACTION

    default_keys = _AcceptedKeys

    def __init__(
        self,
        student_network: TensorDictModuleBase,
        *,
        lambda_cons: float = 1.0,
        positions: str = "all",
        consistency: ConsistencyLoss | None = None,
        update_precision: str = "float32",
    ):
        super().__init__()
        self.update_precision = check_update_precision(update_precision)
        if positions not in _POSITIONS:
            raise ValueError(f"positions must be one of {_POSITIONS}, got {positions!r}")
        self.student_network = student_network
        self.positions = positions
        if consistency is None:
            consistency = ConsistencyLoss()
        if consistency.module is not None:
            raise ValueError(
                "DistillationLoss: the consistency prediction comes from student_network; "
                "pass a ConsistencyLoss without a module"
            )
        consistency.coeff = float(lambda_cons)
        self.consistency = consistency

    lambda_cons = lambda_cons_property

    @property
    def in_keys(self):
        k = self.tensor_keys
        ks = list(self.student_network.in_keys)
        ks += [k.label_window, k.label_valid] if self.positions == "all" else [k.label]
        if self.consistency.coeff != 0.0:
            ks += [
                key for key in self.consistency.in_keys if key != self.consistency.tensor_keys.pred and key not in ks
            ]
        return ks

    @property
    def out_keys(self):
        return ["loss_distill", "loss_consistency", "consistency"]

    def _labels(self, tensordict: TensorDictBase, L: int) -> tuple[torch.Tensor, torch.Tensor]:
        k = self.tensor_keys
        if self.positions == "last":
            label = tensordict.get(k.label, None)
            if label is None:
                raise KeyError(f"DistillationLoss: {k.label!r} not in the batch")
            return label, torch.ones(label.shape[:-1], dtype=torch.bool, device=label.device)
        win, valid = tensordict.get(k.label_window, None), tensordict.get(k.label_valid, None)
        if win is None or valid is None:
            raise KeyError(
                f"DistillationLoss: {k.label_window!r} / {k.label_valid!r} not in the batch; collect with "
                "TeacherRelabel + TeacherLabelHistory (robodreamer.collectors.dagger), or use positions='last'"
            )
        if win.shape[-2] < L:
            raise ValueError(f"label window has {win.shape[-2]} slots, the student window {L}")
        return win[..., -L:, :], valid[..., -L:].to(torch.bool)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with loss_autocast(self.update_precision, tensordict):
            return self._forward(tensordict)

    def _forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        pred_key = self.consistency.tensor_keys.pred
        out = self.student_network(tensordict.exclude(k.action_sequence, pred_key))
        seq = out.get(k.action_sequence, None)
        if seq is None:
            raise KeyError(f"DistillationLoss: the student did not write {k.action_sequence!r}")
        labels, weight = self._labels(tensordict, seq.shape[-2])
        if self.positions == "last":
            seq = seq[..., -1, :]
        err = (seq - labels.detach().to(seq.dtype)).pow(2).mean(-1)
        if err.shape != weight.shape:
            raise ValueError(f"student actions {tuple(seq.shape)} and labels {tuple(labels.shape)} do not match")
        td_out = TensorDict({"loss_distill": masked_mean(err, weight)})
        coeff = self.consistency.coeff
        if coeff == 0.0:
            return zero_consistency(td_out, seq.device)
        pred = out.get(pred_key, None)
        if pred is None:
            raise KeyError(f"DistillationLoss: the student did not write {pred_key!r} (needed for lambda_cons > 0)")
        value = self.consistency.value(tensordict, pred)
        td_out.set("loss_consistency", coeff * value)
        td_out.set("consistency", value.detach())
        return td_out

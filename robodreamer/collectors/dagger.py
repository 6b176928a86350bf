"""DAgger collection (docs/method.md §4 stage II).

The collector policy is ``TensorDictSequential(student, TeacherRelabel(teacher, beta))``
(:func:`make_dagger_policy`): the student acts, the frozen teacher labels every step with
its deterministic action on its own (clean, privileged) inputs, and with probability
``beta`` the teacher's action is executed instead. It runs under TorchRL's ``Collector``
and ``MultiSyncCollector`` like any policy; ``update_policy_weights_()`` ships the
student's new weights (and the current ``beta``, a buffer) to the workers.

Per-position labels: the distillation loss supervises every window position, so it needs
the teacher's labels of the last ``h`` steps. :class:`TeacherLabelHistory` (an env
transform) carries a label window ``teacher_action_window`` ``(*B, h, A)`` + validity
from step to step and clears it at resets; :class:`TeacherRelabel` shifts it and appends
the new label every step. After the policy ran, slot ``j`` of ``teacher_action_window``
holds the teacher's label for the time of slot ``j`` of the policy window (the last slot
is ``teacher_action``), and its validity equals the policy window's validity.

Keys written by the policy: ``teacher_action`` (*B, A), ``beta_mask`` (*B, 1) bool, the
(possibly swapped) ``action``, and the advanced label window when present.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from robodreamer import keys
from robodreamer.assets import g1_constants as C
from robodreamer.objectives.distill import TEACHER_ACTION_WINDOW, TEACHER_ACTION_WINDOW_VALID

__all__ = [
    "TeacherRelabel",
    "TeacherLabelHistory",
    "make_dagger_policy",
    "BetaSchedule",
    "make_dagger_transforms",
    "TEACHER_ACTION_WINDOW",
    "TEACHER_ACTION_WINDOW_VALID",
]

_LABEL_WINDOW_MODES = ("auto", True, False)


class TeacherRelabel(TensorDictModuleBase):
    """Label every step with the frozen teacher's action; optionally execute it (beta).

    The teacher is put in eval mode with ``requires_grad=False`` (and kept in eval mode
    by :meth:`train`), and is run under ``torch.no_grad`` and deterministic exploration
    on ``td.select(*teacher.in_keys)``, so it never sees or overwrites the student's
    entries.

    Args:
        teacher_module: the teacher policy (e.g. a ``ProbabilisticActor``; deterministic
            exploration gives its mean). It writes ``teacher_action_key``.
        beta: probability, per env and step, of executing the teacher's action. Stored
            in a buffer (``beta_value``), so weight sync carries it to collector workers;
            set it with ``relabel.beta = x``.
        action_key: the executed action (written by the student before this module).
        label_key: where the label goes (``teacher_action``).
        seed: seeds a private generator for the beta draws (pickled with the module;
            every copy of a seeded module, e.g. in each collector worker, draws the same
            stream). ``None``: torch's global generator.
        teacher_action_key: the key the teacher writes its action to (default
            ``action_key``).
        beta_mask_key: where the swap mask goes (``beta_mask``, ``(*B, 1)`` bool).
        label_window: ``"auto"`` (advance the label window when the input has it), True
            (require it) or False (never).
        label_window_key, label_valid_key: the label window keys.
    """

    def __init__(
        self,
        teacher_module: TensorDictModuleBase,
        beta: float = 0.0,
        action_key=keys.ACTION,
        label_key=keys.TEACHER_ACTION,
        seed: int | None = None,
        *,
        teacher_action_key=None,
        beta_mask_key=keys.BETA_MASK,
        label_window: bool | str = "auto",
        label_window_key=TEACHER_ACTION_WINDOW,
        label_valid_key=TEACHER_ACTION_WINDOW_VALID,
    ):
        super().__init__()
        if label_window not in _LABEL_WINDOW_MODES:
            raise ValueError(f"label_window must be 'auto', True or False, got {label_window!r}")
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
        self.teacher = teacher_module
        self.teacher.eval()
        self.teacher.requires_grad_(False)
        self.register_buffer("beta_value", torch.zeros(()))
        self.beta = beta
        self.action_key = action_key
        self.label_key = label_key
        self.teacher_action_key = action_key if teacher_action_key is None else teacher_action_key
        self.beta_mask_key = beta_mask_key
        self.label_window = label_window
        self.label_window_key = label_window_key
        self.label_valid_key = label_valid_key
        self.seed = seed
        self._generator: torch.Generator | None = None
        in_keys = list(teacher_module.in_keys)
        if action_key not in in_keys:
            in_keys.append(action_key)
        out_keys = [label_key, action_key, beta_mask_key]
        if label_window is True:
            in_keys += [label_window_key, label_valid_key]
            out_keys += [label_window_key, label_valid_key]
        self.in_keys = in_keys
        self.out_keys = out_keys

    # ------------------------------------------------------------------ beta
    @property
    def beta(self) -> float:
        return float(self.beta_value)

    @beta.setter
    def beta(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {value}")
        with torch.no_grad():
            self.beta_value.fill_(value)

    def _rand(self, shape, device) -> torch.Tensor:
        if self.seed is not None and self._generator is None:
            self._generator = torch.Generator(device="cpu")
            self._generator.manual_seed(self.seed)
        return torch.rand(tuple(shape), generator=self._generator).to(device)

    # ------------------------------------------------------------------ module
    def train(self, mode: bool = True):
        super().train(mode)
        self.teacher.eval()
        return self

    @torch.no_grad()
    def label(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The teacher's deterministic action on ``tensordict`` (nothing is written to it)."""
        sub = tensordict.select(*self.teacher.in_keys)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.teacher(sub)
        label = out.get(self.teacher_action_key, None)
        if label is None:
            raise KeyError(f"TeacherRelabel: the teacher did not write {self.teacher_action_key!r}")
        return label

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        label = self.label(tensordict)
        tensordict.set(self.label_key, label)
        action = tensordict.get(self.action_key, None)
        if action is None:
            raise KeyError(f"TeacherRelabel: no {self.action_key!r} in the input; put the student before it")
        batch = tensordict.batch_size
        swap = self._rand(batch, action.device) < self.beta_value.to(action.device)
        expand = swap.reshape(*batch, *([1] * (action.ndim - len(batch))))
        tensordict.set(self.action_key, torch.where(expand, label.to(action.dtype), action))
        tensordict.set(self.beta_mask_key, swap.unsqueeze(-1))
        if self.label_window is not False:
            self._advance_window(tensordict, label)
        return tensordict

    def _advance_window(self, tensordict: TensorDictBase, label: torch.Tensor) -> None:
        win = tensordict.get(self.label_window_key, None)
        valid = tensordict.get(self.label_valid_key, None)
        if win is None or valid is None:
            if self.label_window is True:
                raise KeyError(
                    f"TeacherRelabel: {self.label_window_key!r} / {self.label_valid_key!r} not in the input; "
                    "add TeacherLabelHistory to the env's transforms"
                )
            return
        win = torch.cat([win[..., 1:, :], label.unsqueeze(-2).to(win.dtype)], dim=-2)
        valid = torch.cat([valid[..., 1:], valid.new_ones((*valid.shape[:-1], 1))], dim=-1)
        tensordict.set(self.label_window_key, win)
        tensordict.set(self.label_valid_key, valid)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(beta={self.beta:g}, label_key={self.label_key!r}, "
            f"action_key={self.action_key!r}, label_window={self.label_window!r}, seed={self.seed})"
        )


def make_dagger_policy(
    student_module: TensorDictModuleBase,
    teacher_module: TensorDictModuleBase,
    beta: float = 0.0,
    **relabel_kwargs,
) -> TensorDictSequential:
    """``TensorDictSequential(student, TeacherRelabel(teacher, beta, **relabel_kwargs))``.

    The relabel module is the sequential's last entry (``policy[-1]``; ``policy[-1].beta =
    x`` changes beta). Pass only the student to the loss.
    """
    return TensorDictSequential(student_module, TeacherRelabel(teacher_module, beta, **relabel_kwargs))


class TeacherLabelHistory(Transform):
    """Env transform carrying the teacher's label window from one step to the next.

    - reset: the reset envs get a zero window, all slots invalid (the other envs keep
      theirs: the keys are state keys, like the windows of ``robodreamer.envs.transforms``).
    - step: ``("next", window_key) = window_key`` of the input, i.e. the window as
      :class:`TeacherRelabel` left it after labelling the step (it shifts the window and
      appends the new label itself; this transform only carries it and clears it).

    With the policy in between, slot ``j`` of the window = label of policy-window slot
    ``j``, and the validity equals the policy window's validity (both ``min(k+1, h)``
    trailing slots ``k`` steps after a reset), provided both have ``h`` slots.
    Partial steps (``"_step"``) are not handled: the relabel module advances every row.

    Args:
        window: number of slots ``h`` (match the policy window).
        label_dim: label size (29 joints).
        window_key, valid_key: the keys (``teacher_action_window`` / ``..._valid``).
    """

    def __init__(
        self,
        window: int = 35,
        label_dim: int = C.NUM_JOINTS,
        window_key=TEACHER_ACTION_WINDOW,
        valid_key=TEACHER_ACTION_WINDOW_VALID,
    ):
        if not isinstance(window, int) or isinstance(window, bool) or window < 1:
            raise ValueError(f"window must be an int >= 1, got {window!r}")
        super().__init__(in_keys=[], out_keys=[window_key, valid_key])
        self.window = window
        self.label_dim = int(label_dim)
        self.window_key = window_key
        self.valid_key = valid_key

    def _specs(self, shape: torch.Size, device) -> dict:
        return {
            self.window_key: Unbounded(shape=(*shape, self.window, self.label_dim), dtype=torch.float32, device=device),
            self.valid_key: Categorical(2, shape=(*shape, self.window), dtype=torch.bool, device=device),
        }

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, spec in self._specs(observation_spec.shape, observation_spec.device).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = input_spec.clone()
        state = input_spec.get("full_state_spec", None)
        if state is None:
            state = Composite(shape=input_spec.shape, device=input_spec.device)
        for key, spec in self._specs(input_spec.shape, input_spec.device).items():
            state[key] = spec
        input_spec["full_state_spec"] = state
        return input_spec

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch, device = tensordict_reset.batch_size, tensordict_reset.device
        win = torch.zeros((*batch, self.window, self.label_dim), dtype=torch.float32, device=device)
        valid = torch.zeros((*batch, self.window), dtype=torch.bool, device=device)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        old_win = None if tensordict is None else tensordict.get(self.window_key, None)
        old_valid = None if tensordict is None else tensordict.get(self.valid_key, None)
        if reset is not None and old_win is not None and old_valid is not None:
            r = reset.reshape(*batch, -1).any(-1)
            win = torch.where(r.reshape(*batch, 1, 1), win, old_win)
            valid = torch.where(r.reshape(*batch, 1), valid, old_valid)
        tensordict_reset.set(self.window_key, win)
        tensordict_reset.set(self.valid_key, valid)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        win, valid = tensordict.get(self.window_key, None), tensordict.get(self.valid_key, None)
        if win is None or valid is None:
            raise KeyError(
                f"{type(self).__name__}: the input of env.step has no {self.window_key!r} / {self.valid_key!r}; "
                "call env.reset() first and pass its output (or step_mdp's) to env.step"
            )
        next_tensordict.set(self.window_key, win)
        next_tensordict.set(self.valid_key, valid)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(f"{type(self).__name__} is an online (env) transform")

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(window={self.window}, label_dim={self.label_dim}, window_key={self.window_key!r})"
        )


def make_dagger_transforms(
    window: int = 35,
    teacher_window: int | None = None,
    max_prob: float = 0.5,
    max_len: int = 5,
    seed: int | None = None,
    masking: bool = True,
) -> Compose:
    """The env transforms of a DAgger stage, in order.

    1. ``HistoryWindow("policy" -> "policy_window", window)`` (the student's tokens; noisy
       when the env runs with ``observation_noise=True``);
    2. ``ContinuousMasking`` on it (``max_prob`` = c, ``max_len`` = m_max, AND-ed with the
       validity; ``enabled=masking``);
    3. ``HistoryWindow("teacher_obs" -> "teacher_window", teacher_window or window)``
       (clean, privileged; the teacher's input and the consistency target);
    4. :class:`TeacherLabelHistory` (``window`` slots, like the policy window).
    """
    from robodreamer.envs.transforms import ContinuousMasking, HistoryWindow

    return Compose(
        HistoryWindow(keys.POLICY_OBS, keys.POLICY_WINDOW, window),
        ContinuousMasking(
            keys.POLICY_WINDOW,
            keys.POLICY_WINDOW_MASK,
            max_prob=max_prob,
            max_len=max_len,
            enabled=masking,
            seed=seed,
            valid_key=keys.POLICY_WINDOW_VALID,
        ),
        HistoryWindow(keys.TEACHER_OBS, keys.TEACHER_WINDOW, window if teacher_window is None else teacher_window),
        TeacherLabelHistory(window),
    )


class BetaSchedule:
    """Decaying DAgger mixing probability: ``value(iteration)`` in ``[0, 1]``.

    Kinds (``N = num_iterations``, ``b0 = beta0``, ``b1 = beta_final``):

    - ``"linear"``: ``b0 + (b1 - b0) * min(i / N, 1)``.
    - ``"exponential"``: ``b1 + (b0 - b1) * decay**i`` for ``i < N``, then ``b1``;
      default ``decay = 0.01 ** (1 / N)`` (1 % of the gap left at ``N``).
    - ``"step"``: ``b0`` for ``i < N``, then ``b1``.
    - ``"constant"``: ``b0``.
    """

    KINDS = ("linear", "exponential", "step", "constant")

    def __init__(
        self,
        beta0: float = 1.0,
        num_iterations: int = 100,
        kind: str = "exponential",
        beta_final: float = 0.0,
        decay: float | None = None,
    ):
        if kind not in self.KINDS:
            raise ValueError(f"kind must be one of {self.KINDS}, got {kind!r}")
        for name, v in (("beta0", beta0), ("beta_final", beta_final)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if num_iterations < 1:
            raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
        if decay is None:
            decay = 0.01 ** (1.0 / num_iterations)
        if not 0.0 < decay <= 1.0:
            raise ValueError(f"decay must be in (0, 1], got {decay}")
        self.beta0, self.beta_final = float(beta0), float(beta_final)
        self.num_iterations, self.kind, self.decay = int(num_iterations), kind, float(decay)

    def value(self, iteration: int) -> float:
        i = max(0, int(iteration))
        b0, b1, n = self.beta0, self.beta_final, self.num_iterations
        if self.kind == "constant":
            return b0
        if self.kind == "linear":
            return b0 + (b1 - b0) * min(i / n, 1.0)
        if i >= n:
            return b1
        if self.kind == "step":
            return b0
        return b1 + (b0 - b1) * math.pow(self.decay, i)

    __call__ = value

    def __repr__(self) -> str:
        return (
            f"BetaSchedule(kind={self.kind!r}, beta0={self.beta0}, beta_final={self.beta_final}, "
            f"num_iterations={self.num_iterations}, decay={self.decay:.4g})"
        )

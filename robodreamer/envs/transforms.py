"""TorchRL transforms for masked-history policies.

Every transform here keeps its per-env state *in the tensordict* (the pattern
of TorchRL's own ``CatFrames``; ``docs/transforms.md``): the transform object itself holds only its
configuration and a private random generator. This makes them picklable, lets
them sit inside or outside a :class:`~torchrl.envs.ParallelEnv`, and puts the
exact window / mask the policy saw into the collected batch (so PPO can
recompute log-probabilities from stored data).

Transforms (usual order in a :class:`~torchrl.envs.Compose`)::

    [StateEstimate ->] ObservationNoise -> HistoryWindow -> ContinuousMasking (training)
                                                         -> SensorBlackout    (evaluation)

(``StateEstimate`` only for a student that reads the state estimate.)

Reset semantics shared by all of them: the keys a transform reads back at the
next step (windows, validity, masks, rho, blackout records) are declared in the
observation spec *and* in the state spec, as ``TensorDictPrimer`` does for
recurrent states. ``TransformedEnv._reset`` passes only the reset keys and the
state keys to a transform's ``_reset``, so each ``_reset`` sees the old values,
writes fresh ones for the rows flagged by ``"_reset"`` and keeps the other rows
itself (``where(_reset, fresh, old)``); with no ``"_reset"`` or no old value
every row is fresh. ``EnvBase.reset`` then merges with the same rule. Declaring
the state spec is what makes a transform *inside* a ``ParallelEnv`` worker whose
env is batched work when the reset is driven from outside the worker (e.g. a
``TransformedEnv`` around the ``ParallelEnv``): without it the worker-side merge
pads the missing old values with zeros for the non-reset rows of that worker,
and the worker then rolls those zeros at its next step. Checked in
``tests/test_transforms.py`` for batch dims (B,), (B1, B2) and (W, B), in
``SerialEnv`` and ``ParallelEnv``, with ``env.rollout`` and ``Collector``. The
cost: a ``ParallelEnv`` copies these keys from the main process into its shared
buffers at every step (they are env inputs).

Seeding: with ``seed=int`` a random transform owns a private CPU
``torch.Generator`` seeded from ``(seed, transform class)``, so two transforms with
the same ``seed`` but different classes draw different streams; the generator
state is pickled with the transform. With ``seed=None`` (default) it draws from
torch's global generator, i.e. it is reproducible under ``torch.manual_seed``.
``TransformedEnv.set_seed`` does *not* reach transforms in TorchRL 0.15, so call
``transform.set_seed(s)`` yourself when you want to reseed. ParallelEnv workers:
``ParallelEnv.set_seed(s)`` runs ``torch.manual_seed`` inside each worker with a
distinct seed (s, then the env's next seeds), so transforms built with
``seed=None`` *inside* the workers get distinct, reproducible streams per
worker. Transforms built with the same ``int`` seed in several workers (or in
the sub-envs of a ``SerialEnv``, which share one process and never call
``torch.manual_seed``) draw identical streams: give each worker its own seed
through ``create_env_kwargs``, or place the transform outside the batched env
(one generator for the whole ``(W, B)`` batch).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Transform

from robodreamer import keys
from robodreamer.envs.mdp.observations import state_estimate_half_widths, state_estimate_of_privileged

__all__ = [
    "HistoryWindow",
    "ContinuousMasking",
    "ObservationNoise",
    "SensorBlackout",
    "StateEstimate",
    "G1_POLICY_NOISE_TERMS",
    "g1_policy_noise_ranges",
]

_MASK64 = (1 << 63) - 1


def _mix_seed(seed: int, salt: int) -> int:
    """Deterministic 63-bit mix of a user seed and a per-class salt."""
    x = (int(seed) * 6364136223846793005 + salt * 1442695040888963407 + 0x9E3779B97F4A7C15) & _MASK64
    x ^= x >> 29
    x = (x * 0xBF58476D1CE4E5B9) & _MASK64
    x ^= x >> 32
    return x


def _suffix(key, suffix: str):
    """``key + suffix`` for str keys, last element suffixed for tuple keys."""
    if isinstance(key, tuple):
        return (*key[:-1], key[-1] + suffix)
    return key + suffix


def _partial_where(td: TensorDictBase, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """Keep ``old`` for envs that did not step (``"_step"`` partial-step mask), if any."""
    step_mask = td.get("_step", None)
    if step_mask is None or old is None:
        return new
    step_mask = step_mask.reshape(td.batch_size)
    if bool(step_mask.all()):
        return new
    step_mask = step_mask.reshape(*td.batch_size, *([1] * (new.ndim - td.batch_dims)))
    return torch.where(step_mask, new, old)


def _reset_mask(tensordict: TensorDictBase | None, batch: torch.Size) -> torch.Tensor | None:
    """The ``"_reset"`` mask reshaped to the batch, ``None`` when absent (= reset all)."""
    if tensordict is None:
        return None
    reset = tensordict.get("_reset", None)
    if reset is None:
        return None
    reset = reset.reshape(*batch, -1).any(-1)
    return None if bool(reset.all()) else reset


def _merge_reset(reset: torch.Tensor | None, fresh: torch.Tensor, old: torch.Tensor | None) -> torch.Tensor:
    """``where(_reset, fresh, old)`` (like TensorDictPrimer); ``fresh`` when no mask / no old value."""
    if reset is None or old is None:
        return fresh
    return torch.where(reset.reshape(*reset.shape, *([1] * (fresh.ndim - reset.ndim))), fresh, old)


class _StatefulTransform(Transform):
    """Transform whose per-env state lives in the tensordict.

    The keys ``_state_entries`` returns are declared in the observation spec *and* in
    the state spec (as :class:`~torchrl.envs.TensorDictPrimer` does for recurrent
    states). Being state keys, they are (i) kept in the tensordict that
    ``TransformedEnv._reset`` hands to ``_reset``, so a partial reset can keep the old
    rows itself, and (ii) copied into the shared buffers of a ``ParallelEnv`` at every
    step. Without (ii) a transform inside a ParallelEnv worker whose env has a batch
    would read zeros for the non-reset rows after a reset driven from outside the
    worker (the worker-side reset merge pads missing keys with 0).
    """

    def _state_entries(self, observation_spec: Composite) -> dict:
        raise NotImplementedError

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, spec in self._state_entries(observation_spec).items():
            observation_spec[key] = spec
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            f"{type(self).__name__} is an online (env) transform; for offline windows use a "
            "SliceSampler on a replay buffer."
        )

    def transform_state_spec(self, state_spec: Composite | None) -> Composite:
        parent = self.parent
        if parent is None:
            return state_spec
        obs_spec = parent.full_observation_spec
        if state_spec is None:
            state_spec = Composite(shape=obs_spec.shape, device=obs_spec.device)
        for key, spec in self._state_entries(obs_spec).items():
            state_spec[key] = spec
        return state_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = input_spec.clone()
        input_spec["full_state_spec"] = self.transform_state_spec(input_spec.get("full_state_spec", None))
        return input_spec


class _Seeded:
    """Mixin: a private, reproducible random generator (see module docstring)."""

    _salt = 0

    def _init_seed(self, seed: int | None) -> None:
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
        self.seed = seed
        self._generator: torch.Generator | None = None

    def set_seed(self, seed: int | None) -> int | None:
        """(Re)seed the private generator; returns the next seed (``seed + 1``), like ``EnvBase.set_seed``.

        ``set_seed(None)`` switches to torch's global generator.
        """
        self._init_seed(seed)
        return None if seed is None else seed + 1

    def _gen(self) -> torch.Generator | None:
        """The private generator (``seed`` given) or ``None`` = torch's global generator."""
        if self.seed is None:
            return None
        if self._generator is None:
            g = torch.Generator(device="cpu")
            g.manual_seed(_mix_seed(self.seed, self._salt))
            self._generator = g
        return self._generator

    def _rand(self, shape, device) -> torch.Tensor:
        return torch.rand(tuple(shape), generator=self._gen()).to(device)

    def _randint(self, low: int, high: int, shape, device) -> torch.Tensor:
        return torch.randint(low, high, tuple(shape), generator=self._gen()).to(device)


# --------------------------------------------------------------------------------------
# HistoryWindow
# --------------------------------------------------------------------------------------
class HistoryWindow(_StatefulTransform):
    """Sliding window of the last ``window`` observations plus a validity mask.

    Writes

    - ``out_key``: ``(*B, h, *E)`` for an ``in_key`` of shape ``(*B, *E)``; oldest slot
      first, the last slot (``[..., -1, :]``) is the current observation. Slots before
      the episode start hold zeros.
    - ``valid_key`` (default ``out_key + "_valid"``): ``(*B, h)`` bool, ``False`` for the
      slots before the episode start; after ``k`` steps since the reset exactly
      ``min(k + 1, h)`` trailing slots are valid.

    The window is the state: ``_step`` reads the time-``t`` window from the root
    tensordict, drops the oldest slot and appends the new observation from ``"next"``;
    ``_reset`` writes a fresh window (zeros + the reset observation) for every row and
    TorchRL's ``_reset``-mask merge keeps the rows of envs that were not reset.
    Online only: ``forward`` (replay-buffer use) raises.

    Args:
        in_key: observation to window (any event shape; usually a vector).
        out_key: key of the window.
        window: number of slots ``h`` (>= 1).
        valid_key: key of the validity mask, default ``out_key + "_valid"``.
    """

    def __init__(
        self,
        in_key=keys.POLICY_OBS,
        out_key=keys.POLICY_WINDOW,
        window: int = 35,
        valid_key=None,
    ):
        if not isinstance(window, int) or isinstance(window, bool) or window < 1:
            raise ValueError(f"window must be an int >= 1, got {window!r}")
        if valid_key is None:
            valid_key = _suffix(out_key, "_valid")
        super().__init__(in_keys=[in_key], out_keys=[out_key, valid_key])
        self.window = window

    @property
    def in_key(self):
        return self.in_keys[0]

    @property
    def out_key(self):
        return self.out_keys[0]

    @property
    def valid_key(self):
        return self.out_keys[1]

    def _fresh(self, obs: torch.Tensor, nb: int) -> tuple[torch.Tensor, torch.Tensor]:
        batch = obs.shape[:nb]
        win = obs.new_zeros((*batch, self.window, *obs.shape[nb:]))
        win.select(nb, self.window - 1).copy_(obs)
        valid = torch.zeros((*batch, self.window), dtype=torch.bool, device=obs.device)
        valid[..., -1] = True
        return win, valid

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = tensordict_reset.get(self.in_key, None)
        if obs is None:
            raise KeyError(f"{type(self).__name__}: '{self.in_key}' missing from the reset output")
        win, valid = self._fresh(obs, tensordict_reset.batch_dims)
        reset = _reset_mask(tensordict, tensordict_reset.batch_size)
        tensordict_reset.set(self.out_key, _merge_reset(reset, win, tensordict.get(self.out_key, None)))
        tensordict_reset.set(self.valid_key, _merge_reset(reset, valid, tensordict.get(self.valid_key, None)))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs = next_tensordict.get(self.in_key)
        nb = next_tensordict.batch_dims
        prev = tensordict.get(self.out_key, None)
        prev_valid = tensordict.get(self.valid_key, None)
        if prev is None or prev_valid is None:
            raise KeyError(
                f"{type(self).__name__}: the input of env.step has no '{self.out_key}' / "
                f"'{self.valid_key}'; call env.reset() first and pass its output (or the output "
                "of step_mdp) to env.step."
            )
        h = self.window
        win = torch.cat([prev.narrow(nb, 1, h - 1), obs.unsqueeze(nb)], dim=nb)
        valid = torch.cat([prev_valid[..., 1:], prev_valid.new_ones((*prev_valid.shape[:-1], 1))], dim=-1)
        next_tensordict.set(self.out_key, _partial_where(tensordict, win, prev))
        next_tensordict.set(self.valid_key, _partial_where(tensordict, valid, prev_valid))
        return next_tensordict

    def _state_entries(self, observation_spec: Composite) -> dict:
        in_spec = observation_spec[self.in_key]
        nb = len(observation_spec.shape)
        batch = in_spec.shape[:nb]
        return {
            self.out_key: Unbounded(
                shape=(*batch, self.window, *in_spec.shape[nb:]), dtype=in_spec.dtype, device=in_spec.device
            ),
            self.valid_key: Categorical(2, shape=(*batch, self.window), dtype=torch.bool, device=in_spec.device),
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(in_key={self.in_key!r}, out_key={self.out_key!r}, "
            f"window={self.window}, valid_key={self.valid_key!r})"
        )


# --------------------------------------------------------------------------------------
# ContinuousMasking
# --------------------------------------------------------------------------------------
class ContinuousMasking(_Seeded, _StatefulTransform):
    """Random trailing masks for training (docs/method.md §4).

    Per env and per episode a rate ``rho ~ U(0, max_prob)`` is drawn at the reset of
    that env and kept for the whole episode. At every observation (the reset
    observation included) the env is *activated* with probability ``rho``; an
    activated env masks the trailing ``m ~ U{1..max_len}`` slots of its window, a
    fresh ``m`` per activation. Masks do not persist: each step's mask is drawn anew.

    Writes

    - ``mask_key``: ``(*B, h)`` bool, ``True`` = the slot is replaced by the [M] token.
      Either all ``False`` or exactly the trailing ``m`` slots.
    - ``rho_key`` (default ``mask_key + "_rho"``): ``(*B, 1)`` float, the episode's rate
      (carried from step to step through the tensordict, so it survives ParallelEnv).

    The transform only writes the mask; what a masked slot hides (the whole token, or
    only the sensed terms with ``mask_scope="proprio"``) is decided by the policy.
    If ``valid_key`` is given the mask is AND-ed with it (no masks on padding slots).

    ``enabled=False`` (the attribute can be switched at any time) writes all-False
    masks; random numbers are still drawn so that toggling it does not shift the
    stream. Place it after :class:`HistoryWindow` (it reads ``window_key`` for ``h``).

    Args:
        window_key: the window written by :class:`HistoryWindow`.
        mask_key: where to write the mask.
        max_prob: ``c`` in ``rho ~ U(0, c)``, in ``[0, 1]``.
        max_len: ``m_max``, ``1 <= max_len <= h`` (checked against the window spec).
        enabled: masking on/off.
        seed: see the module docstring.
        valid_key: optional validity mask to AND with.
        rho_key: override for the rate key.
    """

    _salt = 1

    def __init__(
        self,
        window_key=keys.POLICY_WINDOW,
        mask_key=keys.POLICY_WINDOW_MASK,
        max_prob: float = 0.5,
        max_len: int = 5,
        enabled: bool = True,
        seed: int | None = None,
        valid_key=None,
        rho_key=None,
    ):
        max_prob = float(max_prob)
        if not 0.0 <= max_prob <= 1.0:
            raise ValueError(f"max_prob must be in [0, 1], got {max_prob}")
        if not isinstance(max_len, int) or isinstance(max_len, bool) or max_len < 1:
            raise ValueError(f"max_len must be an int >= 1, got {max_len!r}")
        if rho_key is None:
            rho_key = _suffix(mask_key, "_rho")
        in_keys = [window_key] + ([valid_key] if valid_key is not None else [])
        super().__init__(in_keys=in_keys, out_keys=[mask_key, rho_key])
        self.window_key = window_key
        self.valid_key = valid_key
        self.max_prob = max_prob
        self.max_len = max_len
        self.enabled = bool(enabled)
        self._init_seed(seed)

    @property
    def mask_key(self):
        return self.out_keys[0]

    @property
    def rho_key(self):
        return self.out_keys[1]

    def _window_len(self, td: TensorDictBase) -> int:
        win = td.get(self.window_key, None)
        if win is None:
            raise KeyError(f"{type(self).__name__}: '{self.window_key}' not found; put HistoryWindow before it.")
        h = win.shape[td.batch_dims]
        if self.max_len > h:
            raise ValueError(f"max_len={self.max_len} exceeds the window length h={h}")
        return h

    def _draw_mask(self, td: TensorDictBase, rho: torch.Tensor, h: int) -> torch.Tensor:
        batch, device = td.batch_size, rho.device
        u = self._rand(batch, device)
        m = self._randint(1, self.max_len + 1, batch, device)
        active = u < rho.reshape(batch)
        if not self.enabled:
            active = torch.zeros_like(active)
        slots = torch.arange(h, device=device)
        mask = active.unsqueeze(-1) & (slots >= (h - m).unsqueeze(-1))
        if self.valid_key is not None:
            mask = mask & td.get(self.valid_key)
        return mask

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        h = self._window_len(tensordict_reset)
        win = tensordict_reset.get(self.window_key)
        reset = _reset_mask(tensordict, tensordict_reset.batch_size)
        rho = self._rand((*tensordict_reset.batch_size, 1), win.device) * self.max_prob
        rho = _merge_reset(reset, rho, tensordict.get(self.rho_key, None))
        mask = self._draw_mask(tensordict_reset, rho, h)
        tensordict_reset.set(self.rho_key, rho)
        tensordict_reset.set(self.mask_key, _merge_reset(reset, mask, tensordict.get(self.mask_key, None)))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        h = self._window_len(next_tensordict)
        rho = tensordict.get(self.rho_key, None)
        if rho is None:
            raise KeyError(f"{type(self).__name__}: '{self.rho_key}' missing from the input of env.step")
        mask = self._draw_mask(next_tensordict, rho, h)
        next_tensordict.set(self.rho_key, rho.clone())
        next_tensordict.set(self.mask_key, _partial_where(tensordict, mask, tensordict.get(self.mask_key, None)))
        return next_tensordict

    def _state_entries(self, observation_spec: Composite) -> dict:
        win_spec = observation_spec[self.window_key]
        nb = len(observation_spec.shape)
        batch, h, device = win_spec.shape[:nb], win_spec.shape[nb], win_spec.device
        if self.max_len > h:
            raise ValueError(f"max_len={self.max_len} exceeds the window length h={h}")
        return {
            self.mask_key: Categorical(2, shape=(*batch, h), dtype=torch.bool, device=device),
            self.rho_key: Bounded(0.0, 1.0, shape=(*batch, 1), dtype=torch.float32, device=device),
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(window_key={self.window_key!r}, mask_key={self.mask_key!r}, "
            f"max_prob={self.max_prob}, max_len={self.max_len}, enabled={self.enabled}, seed={self.seed})"
        )


# --------------------------------------------------------------------------------------
# ObservationNoise
# --------------------------------------------------------------------------------------
# (term, dim, half-width) of the 154-d G1 policy observation, in order (docs/task_spec.md §3,
# "No-State-Estimation" actor group).
G1_POLICY_NOISE_TERMS: tuple[tuple[str, int, float], ...] = (
    ("command", 58, 0.0),
    ("motion_anchor_ori_b", 6, 0.05),
    ("base_ang_vel", 3, 0.2),
    ("joint_pos", 29, 0.01),
    ("joint_vel", 29, 0.5),
    ("actions", 29, 0.0),
)


def g1_policy_noise_ranges() -> torch.Tensor:
    """Per-dim half-widths ``(154,)`` of the actor noise of the 154-d G1 policy observation."""
    return torch.cat([torch.full((dim,), hw, dtype=torch.float32) for _, dim, hw in G1_POLICY_NOISE_TERMS])


class ObservationNoise(_Seeded, Transform):
    """Uniform additive noise ``U(-r, r)`` per observation dimension.

    Applied to the reset observation and to every step's observation; written to
    ``out_key`` (default ``in_key``, i.e. in place). With a separate ``out_key`` the
    clean observation stays available (e.g. for a teacher) and the window transform
    reads ``out_key``. The output spec is ``Unbounded`` (noise may leave the bounds).

    Args:
        in_key: vector observation ``(*B, D)``.
        ranges: a per-dim tensor / sequence of floats of length ``D``, or a list of
            ``(where, half_width)`` with ``where`` a ``slice``, a ``(start, stop)`` pair
            or an int index; dims not listed get no noise; overlapping entries raise.
        out_key: output key, default ``in_key``.
        enabled: switchable at any time; when ``False`` the observation is copied
            unchanged (no random numbers are drawn).
        seed: see the module docstring.
    """

    _salt = 2

    def __init__(
        self, in_key=keys.POLICY_OBS, ranges=None, out_key=None, enabled: bool = True, seed: int | None = None
    ):
        if ranges is None:
            raise ValueError("ranges is required (e.g. g1_policy_noise_ranges())")
        if out_key is None:
            out_key = in_key
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self._dense: torch.Tensor | None = None
        self._entries = None
        if isinstance(ranges, torch.Tensor) or (
            isinstance(ranges, Sequence) and len(ranges) > 0 and all(isinstance(r, (int, float)) for r in ranges)
        ):
            dense = torch.as_tensor(ranges, dtype=torch.float32)
            if dense.ndim != 1:
                raise ValueError(f"a per-dim ranges tensor must be 1-D, got shape {tuple(dense.shape)}")
            if (dense < 0).any() or not torch.isfinite(dense).all():
                raise ValueError("half-widths must be finite and >= 0")
            self._dense = dense
        else:
            entries = []
            for entry in ranges:
                if not (isinstance(entry, (tuple, list)) and len(entry) == 2):
                    raise ValueError(f"ranges entries must be (slice | (start, stop) | int, half_width), got {entry!r}")
                where, hw = entry
                if isinstance(where, (tuple, list)):
                    where = slice(int(where[0]), int(where[1]))
                elif isinstance(where, int):
                    where = slice(where, where + 1)
                elif not isinstance(where, slice):
                    raise ValueError(f"bad index {where!r} in ranges")
                hw = float(hw)
                if hw < 0 or hw != hw or hw == float("inf"):
                    raise ValueError(f"half-widths must be finite and >= 0, got {hw}")
                entries.append((where, hw))
            self._entries = entries
        self.enabled = bool(enabled)
        self._init_seed(seed)

    @property
    def in_key(self):
        return self.in_keys[0]

    @property
    def out_key(self):
        return self.out_keys[0]

    def half_widths(self, dim: int) -> torch.Tensor:
        """The ``(dim,)`` per-dim half-width tensor for an observation of size ``dim``."""
        if self._dense is not None:
            if self._dense.numel() != dim:
                raise ValueError(f"ranges has {self._dense.numel()} dims, observation has {dim}")
            return self._dense
        hw = torch.zeros(dim, dtype=torch.float32)
        covered = torch.zeros(dim, dtype=torch.bool)
        for where, value in self._entries:
            start, stop, step = where.indices(dim)
            if where.stop is not None and where.stop > dim:
                raise ValueError(f"range {where} exceeds the observation size {dim}")
            idx = torch.arange(start, stop, step)
            if covered[idx].any():
                raise ValueError(f"overlapping ranges at {where}")
            covered[idx] = True
            hw[idx] = value
        return hw

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return obs.clone()
        hw = self.half_widths(obs.shape[-1]).to(device=obs.device, dtype=obs.dtype)
        u = self._rand(obs.shape, obs.device).to(obs.dtype)
        return obs + (2.0 * u - 1.0) * hw

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_key]
        self.half_widths(in_spec.shape[-1])  # validates the size
        observation_spec[self.out_key] = Unbounded(shape=in_spec.shape, dtype=in_spec.dtype, device=in_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(in_key={self.in_key!r}, out_key={self.out_key!r}, "
            f"enabled={self.enabled}, seed={self.seed})"
        )


# --------------------------------------------------------------------------------------
# StateEstimate
# --------------------------------------------------------------------------------------
class StateEstimate(_Seeded, Transform):
    """Append a state estimate to the actor observation: ``policy_key`` ``(*B, D)`` -> ``(*B, D + 6)``.

    The six values are the two terms that mjlab's state-estimation actor reads and the
    No-State-Estimation actor (the 154-d policy observation) goes without
    (``envs.mdp.observations.STATE_ESTIMATE_TERMS``): the reference anchor position in the robot
    anchor frame (3, m) and the pelvis linear velocity in the pelvis frame (3, m/s). They are read
    from the clean privileged observation and get mjlab's uniform actor noise, U(+-0.25 m) and
    U(+-0.5 m/s), when ``noise`` is on. Without them a policy cannot see where the reference's torso
    is relative to its own, and can only dead-reckon a clip's travel.

    Applied to the reset observation and to every step's; place it before the ``HistoryWindow`` of
    ``policy_key``. The first ``D`` values are left as they are.

    Args:
        policy_key: the actor observation, extended in place.
        privileged_key: the 286-d privileged observation it is read from (never changed).
        noise: add the actor noise (the students train and are evaluated with it).
        seed: see the module docstring.
    """

    _salt = 5

    def __init__(
        self,
        policy_key=keys.POLICY_OBS,
        privileged_key=keys.PRIVILEGED_OBS,
        noise: bool = True,
        seed: int | None = None,
    ):
        super().__init__(in_keys=[policy_key, privileged_key], out_keys=[policy_key])
        self.noise = bool(noise)
        self.register_buffer("half_widths", state_estimate_half_widths())
        self._init_seed(seed)

    @property
    def policy_key(self):
        return self.out_keys[0]

    @property
    def privileged_key(self):
        return self.in_keys[1]

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs = next_tensordict.get(self.policy_key)
        estimate = state_estimate_of_privileged(next_tensordict.get(self.privileged_key)).to(obs.dtype)
        if self.noise:
            u = self._rand(estimate.shape, estimate.device).to(obs.dtype)
            estimate = estimate + (2.0 * u - 1.0) * self.half_widths.to(device=obs.device, dtype=obs.dtype)
        next_tensordict.set(self.policy_key, torch.cat([obs, estimate], dim=-1))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    forward = _call

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.policy_key]
        extra = self.half_widths.numel()
        observation_spec[self.policy_key] = Unbounded(
            shape=(*spec.shape[:-1], spec.shape[-1] + extra), dtype=spec.dtype, device=spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(policy_key={self.policy_key!r}, privileged_key={self.privileged_key!r}, "
            f"noise={self.noise}, seed={self.seed})"
        )


# --------------------------------------------------------------------------------------
# SensorBlackout
# --------------------------------------------------------------------------------------
class SensorBlackout(_Seeded, _StatefulTransform):
    """Evaluation blackouts: the observation stream drops for ``m`` consecutive steps.

    Exact semantics, per env, with ``s`` = number of env steps since its reset (the
    reset observation has ``s = 0``):

    - A blackout that starts at step ``s`` with length ``m`` drops the observations
      ``s, s+1, ..., s+m-1``.
    - Random starts: at every observation at which the env is not already in a blackout
      (the reset observation included), a blackout starts with probability ``prob``;
      ``m`` is ``length`` (int) or ``U{min..max}`` for ``length=(min, max)``. A new one
      may start right after the previous one ends.
    - Scripted starts: ``schedule`` is a list of start steps ``s`` (length drawn as
      above) or of ``(s, m)`` pairs, the same for every env and relative to each env's
      reset. A scripted start inside a running blackout extends it to
      ``max(remaining, m)``.
    - A dropped observation stays masked while it shifts through the window, until it
      leaves the window ``h`` steps later; the record of dropped slots is data in the
      tensordict (``dropped_key``, ``(*B, h)`` bool, aligned with the window). A reset
      clears it (blackouts do not cross episodes).
    - The mask written to ``mask_key`` is ``mask OR dropped`` if ``mask_key`` was
      already written for this observation by an earlier transform (e.g.
      :class:`ContinuousMasking`), else ``dropped``.
    - The window itself still holds the real values; the policy must not read masked
      slots (the TemporalPolicy zeroes them and substitutes [M]).

    Extra keys (all ``(*B, 1)`` int64 unless said): ``mask_key + "_dropped"`` (the
    record, ``(*B, h)`` bool), ``mask_key + "_blackout_left"`` (observations still to
    drop after the current one), ``mask_key + "_blackout_step"`` (``s``).

    ``enabled=False`` drops nothing (and leaves an existing mask untouched); random
    numbers are still drawn each step.
    """

    _salt = 3

    def __init__(
        self,
        window_key=keys.POLICY_WINDOW,
        mask_key=keys.POLICY_WINDOW_MASK,
        prob: float = 0.0,
        length: int | tuple[int, int] = 5,
        enabled: bool = True,
        seed: int | None = None,
        schedule: Sequence[int | tuple[int, int]] | None = None,
    ):
        prob = float(prob)
        if not 0.0 <= prob <= 1.0:
            raise ValueError(f"prob must be in [0, 1], got {prob}")
        if isinstance(length, int) and not isinstance(length, bool):
            lo, hi = length, length
        else:
            lo, hi = (int(v) for v in length)
        if not 1 <= lo <= hi:
            raise ValueError(f"length must be an int >= 1 or (min, max) with 1 <= min <= max, got {length!r}")
        starts: dict[int, int | None] = {}
        for item in schedule or ():
            if isinstance(item, (tuple, list)):
                s, m = int(item[0]), int(item[1])
                if m < 1:
                    raise ValueError(f"scripted blackout length must be >= 1, got {item!r}")
            else:
                s, m = int(item), None
            if s < 0:
                raise ValueError(f"scripted start steps must be >= 0, got {item!r}")
            starts[s] = m
        super().__init__(
            in_keys=[window_key],
            out_keys=[
                mask_key,
                _suffix(mask_key, "_dropped"),
                _suffix(mask_key, "_blackout_left"),
                _suffix(mask_key, "_blackout_step"),
            ],
        )
        self.window_key = window_key
        self.prob = prob
        self.length = (lo, hi)
        self.schedule = dict(sorted(starts.items()))
        self.enabled = bool(enabled)
        self._init_seed(seed)

    @property
    def mask_key(self):
        return self.out_keys[0]

    @property
    def dropped_key(self):
        return self.out_keys[1]

    @property
    def left_key(self):
        return self.out_keys[2]

    @property
    def step_key(self):
        return self.out_keys[3]

    def _advance(self, td_out: TensorDictBase, dropped, left, step):
        """Shared reset/step logic. ``dropped (*B,h)``, ``left (*B,)``, ``step (*B,)`` after increment."""
        batch, device = td_out.batch_size, dropped.device
        u = self._rand(batch, device)
        m = self._randint(self.length[0], self.length[1] + 1, batch, device)
        in_blackout = left > 0
        start = (~in_blackout) & (u < self.prob)
        new_left = torch.where(in_blackout, left - 1, torch.zeros_like(left))
        new_left = torch.where(start, m - 1, new_left)
        drop_now = in_blackout | start
        if self.schedule:
            for s, ms in self.schedule.items():
                hit = step == s
                if not bool(hit.any()):
                    continue
                length = m if ms is None else torch.full_like(m, ms)
                new_left = torch.where(hit, torch.maximum(new_left, length - 1), new_left)
                drop_now = drop_now | hit
        if not self.enabled:
            drop_now = torch.zeros_like(drop_now)
            new_left = torch.zeros_like(new_left)
        dropped = torch.cat([dropped[..., 1:], drop_now.unsqueeze(-1)], dim=-1)
        mask = td_out.get(self.mask_key, None)
        mask = dropped.clone() if mask is None else (mask | dropped)
        return mask, dropped, new_left, step

    def _window_len(self, td: TensorDictBase) -> tuple[int, torch.device]:
        win = td.get(self.window_key, None)
        if win is None:
            raise KeyError(f"{type(self).__name__}: '{self.window_key}' not found; put HistoryWindow before it.")
        return win.shape[td.batch_dims], win.device

    def _write(self, td_out, mask, dropped, left, step):
        td_out.set(self.mask_key, mask)
        td_out.set(self.dropped_key, dropped)
        td_out.set(self.left_key, left.unsqueeze(-1))
        td_out.set(self.step_key, step.unsqueeze(-1))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        h, device = self._window_len(tensordict_reset)
        batch = tensordict_reset.batch_size
        dropped = torch.zeros((*batch, h), dtype=torch.bool, device=device)
        zeros = torch.zeros(batch, dtype=torch.int64, device=device)
        mask, dropped, left, step = self._advance(tensordict_reset, dropped, zeros, zeros)
        reset = _reset_mask(tensordict, batch)
        if reset is not None:
            olds = [tensordict.get(k, None) for k in (self.mask_key, self.dropped_key, self.left_key, self.step_key)]
            mask = _merge_reset(reset, mask, olds[0])
            dropped = _merge_reset(reset, dropped, olds[1])
            left = _merge_reset(reset, left.unsqueeze(-1), olds[2]).squeeze(-1)
            step = _merge_reset(reset, step.unsqueeze(-1), olds[3]).squeeze(-1)
        self._write(tensordict_reset, mask, dropped, left, step)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._window_len(next_tensordict)
        prev = [tensordict.get(k, None) for k in (self.dropped_key, self.left_key, self.step_key)]
        if any(p is None for p in prev):
            raise KeyError(f"{type(self).__name__}: blackout record missing from the input of env.step")
        dropped, left, step = prev
        old_mask = tensordict.get(self.mask_key, None)
        mask, dropped_n, left_n, step_n = self._advance(
            next_tensordict, dropped, left.squeeze(-1), step.squeeze(-1) + 1
        )
        mask = _partial_where(tensordict, mask, old_mask)
        dropped_n = _partial_where(tensordict, dropped_n, dropped)
        left_n = _partial_where(tensordict, left_n.unsqueeze(-1), left).squeeze(-1)
        step_n = _partial_where(tensordict, step_n.unsqueeze(-1), step).squeeze(-1)
        self._write(next_tensordict, mask, dropped_n, left_n, step_n)
        return next_tensordict

    def _state_entries(self, observation_spec: Composite) -> dict:
        win_spec = observation_spec[self.window_key]
        nb = len(observation_spec.shape)
        batch, h, device = win_spec.shape[:nb], win_spec.shape[nb], win_spec.device
        flags = functools.partial(Categorical, 2, shape=(*batch, h), dtype=torch.bool, device=device)
        return {
            self.mask_key: flags(),
            self.dropped_key: flags(),
            self.left_key: Unbounded(shape=(*batch, 1), dtype=torch.int64, device=device),
            self.step_key: Unbounded(shape=(*batch, 1), dtype=torch.int64, device=device),
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(window_key={self.window_key!r}, mask_key={self.mask_key!r}, "
            f"prob={self.prob}, length={self.length}, schedule={list(self.schedule.items())}, "
            f"enabled={self.enabled}, seed={self.seed})"
        )

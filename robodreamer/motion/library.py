"""A set of 50 Hz clips as torch tensors, with batched frame lookup: :class:`MotionLibrary`.

All clips are concatenated along the frame axis into one float32 tensor per quantity;
clip c occupies rows ``starts[c] : starts[c] + lengths[c]``. :meth:`MotionLibrary.get_frames`
turns (clip, frame) pairs into row indices and does one ``index_select`` per tensor, so
its cost does not depend on the number of clips and has no Python loop over envs.

Memory is proportional to the total number of frames: 448 float32 per frame (1.8 kB),
held once (on a CPU library, ``clips`` are numpy views into the concatenated tensors).

A clip *spec* (what ``--clip`` and ``G1TrackingEnv(motion=...)`` accept) is resolved by
:func:`resolve_motion_spec`: a built-in name, a motion file, a folder (every motion file
inside, recursively), a glob, an index file (``motions.json`` written by
``convert-motion``, with per-clip weights) or a comma-separated list of any of these.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from robodreamer.motion.clip import CANONICAL_FPS, CLIP_ARRAYS, MotionClip, MotionFormatError
from robodreamer.motion.io import load_motion


@dataclass
class MotionFrames:
    """Reference frames for a batch of N (clip, frame) pairs (float32 torch tensors).

    Attributes:
        joint_pos: (N, 29) rad.     joint_vel: (N, 29) rad/s.
        body_pos_w: (N, 30, 3) m.   body_quat_w: (N, 30, 4) wxyz.
        body_lin_vel_w: (N, 30, 3) m/s (body origins, world).
        body_ang_vel_w: (N, 30, 3) rad/s (world).
    Body 0 is the pelvis (the free-joint root); see the ``root_*`` properties.
    """

    joint_pos: torch.Tensor
    joint_vel: torch.Tensor
    body_pos_w: torch.Tensor
    body_quat_w: torch.Tensor
    body_lin_vel_w: torch.Tensor
    body_ang_vel_w: torch.Tensor

    @property
    def root_pos_w(self) -> torch.Tensor:
        """(N, 3) pelvis position, m."""
        return self.body_pos_w[:, 0]

    @property
    def root_quat_w(self) -> torch.Tensor:
        """(N, 4) pelvis orientation, wxyz."""
        return self.body_quat_w[:, 0]

    @property
    def root_lin_vel_w(self) -> torch.Tensor:
        """(N, 3) pelvis linear velocity, world, m/s."""
        return self.body_lin_vel_w[:, 0]

    @property
    def root_ang_vel_w(self) -> torch.Tensor:
        """(N, 3) pelvis angular velocity, world, rad/s (MuJoCo qvel wants it in the body frame)."""
        return self.body_ang_vel_w[:, 0]

    def as_dict(self) -> dict[str, torch.Tensor]:
        """The six tensors by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


ClipSource = MotionClip | str | Path


class MotionLibrary:
    """Clips for the tracking env.

    Args:
        clips_or_folder: a clip spec (see :func:`resolve_motion_spec`: built-in name, file,
            folder, glob, index file, comma list), a :class:`MotionClip`, or a sequence of
            any of these.
        weights: per-clip sampling weights (C,), non-negative, not all zero; None = the
            index files' ``weight`` entries where given, else uniform. Normalised to sum to 1.
        device: torch device of the stored tensors.

    Attributes:
        num_clips: C.
        names: clip names (C,).
        lengths: (C,) LongTensor, frames per clip.
        starts: (C,) LongTensor, first row of each clip in the concatenated tensors.
        weights: (C,) FloatTensor, normalised sampling weights.
        fps: 50.0 (every clip must be at 50 Hz).
        clips: the :class:`MotionClip` objects (numpy, for inspection; on a CPU library
            views into the concatenated tensors, so nothing is stored twice).
        sources: where each clip came from (file path or ``builtin:NAME`` / ``clip:NAME``).
        total_frames: sum of ``lengths``.

    Raises:
        MotionFormatError: a clip is malformed or not at 50 Hz, or a folder holds no clips.
        ValueError: bad weights.
    """

    def __init__(
        self,
        clips_or_folder: ClipSource | Sequence[ClipSource],
        weights: Sequence[float] | np.ndarray | torch.Tensor | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        entries = _collect(clips_or_folder)
        if not entries:
            raise MotionFormatError(f"MotionLibrary: no motion clips given ({clips_or_folder!r})")
        # clips whose length an index states are loaded one at a time straight into the
        # concatenated tensors (peak ~1x the frames); the others are loaded first
        for e in entries:
            if e.clip is None and e.frames is None:
                e.clip = _load_item(e.item, e.name)
        if weights is None and any(e.weight is not None for e in entries):
            weights = [1.0 if e.weight is None else e.weight for e in entries]
        self.device = torch.device(device)
        self.sources: tuple[str, ...] = tuple(e.source for e in entries)
        self.names: tuple[str, ...] = tuple(e.clip.name if e.clip is not None else e.name for e in entries)
        self.num_clips = len(entries)
        self.fps = CANONICAL_FPS
        lengths = np.array([e.clip.num_frames if e.clip is not None else e.frames for e in entries], dtype=np.int64)
        self.lengths = torch.as_tensor(lengths, device=self.device)
        starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
        self.starts = torch.as_tensor(starts, device=self.device)
        self.total_frames = int(lengths.sum())
        self.weights = _normalised_weights(weights, self.num_clips).to(self.device)
        big = {
            key: torch.empty((self.total_frames, *trailing), dtype=torch.float32)
            for key, trailing in CLIP_ARRAYS.items()
        }
        rows = {key: t.numpy() for key, t in big.items()}
        clips = []
        for e, s0, n in zip(entries, starts.tolist(), lengths.tolist()):
            clip = e.clip if e.clip is not None else _load_item(e.item, e.name)
            e.clip = None  # drop the per-clip arrays once copied
            if e.source.startswith("clip:"):  # built in code: files and built-ins were validated on load
                clip.validate()
            if abs(float(clip.fps) - CANONICAL_FPS) > 1e-9:
                raise MotionFormatError(
                    f"motion '{clip.name}': fps is {clip.fps:g}, the library needs {CANONICAL_FPS:g} Hz clips "
                    "(convert with clip_from_qpos or load_motion, which resample)"
                )
            if clip.num_frames != n:
                raise MotionFormatError(
                    f"{e.source}: the index says {n} frames, the file holds {clip.num_frames}; "
                    "rerun convert-motion to refresh motions.json"
                )
            views = {}
            for key, r in rows.items():
                r[s0 : s0 + n] = getattr(clip, key)
                if self.device.type == "cpu":
                    view = r[s0 : s0 + n]
                    view.flags.writeable = False  # the library's own rows
                    views[key] = view
            # a CPU library's clips are read-only views of its rows (shallow copies otherwise:
            # the cached built-ins stay untouched)
            clips.append(dataclasses.replace(clip, **views))
            del clip
        self._data: dict[str, torch.Tensor] = {key: t.to(self.device) for key, t in big.items()}
        self.clips: tuple[MotionClip, ...] = tuple(clips)
        del clips, entries
        if self.total_frames >= 10_000:  # over ~3 min of motion: hand the freed per-clip arrays back to the OS
            _release_freed_heap()

    @property
    def nbytes(self) -> int:
        """Bytes held by the concatenated frame tensors."""
        return sum(t.numel() * t.element_size() for t in self._data.values())

    # ------------------------------------------------------------------ queries

    def __len__(self) -> int:
        return self.num_clips

    def __repr__(self) -> str:
        return (
            f"MotionLibrary({self.num_clips} clips, {self.total_frames} frames at {self.fps:g} Hz, "
            f"device={self.device}, names={list(self.names)[:5]}{'...' if self.num_clips > 5 else ''})"
        )

    def clip_index(self, name: str) -> int:
        """Index of the clip called ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no clip named {name!r}; clips: {list(self.names)}") from None

    def sample_clips(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw n clip indices with replacement according to ``weights``.

        Returns:
            (n,) LongTensor on the library device.
        """
        gen_device = generator.device if generator is not None else self.weights.device
        w = self.weights.to(gen_device)
        ids = torch.multinomial(w, int(n), replacement=True, generator=generator)
        return ids.to(self.device)

    def sample_frames(self, clip_ids: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Uniform frame index in [0, length - 1] of each given clip; (N,) LongTensor."""
        clip_ids = clip_ids.to(self.device)
        gen_device = generator.device if generator is not None else self.device
        u = torch.rand(clip_ids.shape, generator=generator, device=gen_device).to(self.device)
        lengths = self.lengths[clip_ids]
        return torch.minimum((u * lengths).long(), lengths - 1)

    def get_frames(self, clip_ids: torch.Tensor, frame_ids: torch.Tensor) -> MotionFrames:
        """Reference data of frame ``frame_ids[i]`` of clip ``clip_ids[i]`` for every i.

        Args:
            clip_ids: (N,) integer tensor, values in [0, num_clips).
            frame_ids: (N,) integer tensor; clamped into [0, length - 1] of its clip.

        Returns:
            :class:`MotionFrames` of (N, ...) float32 tensors on the library device.
        """
        rows = self.frame_rows(
            torch.as_tensor(clip_ids, device=self.device).long(), torch.as_tensor(frame_ids, device=self.device).long()
        )
        return MotionFrames(**{k: v.index_select(0, rows) for k, v in self._data.items()})

    def frame_rows(self, clip_ids: torch.Tensor, frame_ids: torch.Tensor) -> torch.Tensor:
        """(N,) rows of :meth:`all_frames` that hold frame ``frame_ids[i]`` of clip ``clip_ids[i]``
        (long tensors on the library device), frames clamped into [0, length - 1] of their clip."""
        return self.starts[clip_ids] + torch.minimum(frame_ids.clamp_min(0), self.lengths[clip_ids] - 1)

    def all_frames(self) -> MotionFrames:
        """Every frame of every clip, clip after clip, as the stored tensors themselves (T_total, ...):
        clip c's frame f is row ``starts[c] + f``."""
        return MotionFrames(**self._data)

    def clip_tensors(self, clip_id: int) -> MotionFrames:
        """All frames of one clip as views into the stored tensors (T, ...)."""
        s, n = int(self.starts[clip_id]), int(self.lengths[clip_id])
        return MotionFrames(**{k: v[s : s + n] for k, v in self._data.items()})

    def to(self, device: str | torch.device) -> MotionLibrary:
        """A copy of the library on another device (clips shared)."""
        lib = MotionLibrary(list(self.clips), self.weights.cpu(), device)
        lib.sources = self.sources
        return lib


class MotionSource(NamedTuple):
    """One clip a spec names: ``item`` (file path or built-in name), ``name`` (from an
    index or a folder; None: the file stem / built-in name), ``weight`` and ``frames`` (from
    an index; None when not stated)."""

    item: Path | str
    name: str | None
    weight: float | None
    frames: int | None = None


@dataclass
class _Entry:
    clip: MotionClip | None
    item: Path | str | None
    name: str | None
    weight: float | None
    frames: int | None
    source: str


def resolve_motion_spec(spec: str | Path) -> list[MotionSource]:
    """What a clip spec names: one :class:`MotionSource` per clip (nothing is loaded).

    ``spec`` is tried in this order: an existing folder (every motion file inside,
    recursively, sorted; names = relative paths without extension), an existing ``.json``
    index file (its clips, files relative to the index, with their weights), an existing
    motion file, a built-in clip name, a glob, a comma-separated list of specs.

    Raises:
        MotionFormatError: nothing matches (the message lists what was tried).
    """
    from robodreamer.motion.builtin import BUILTIN_CLIPS
    from robodreamer.motion.dataset import expand_inputs, is_glob, read_index

    text = str(spec).strip()
    path = Path(text)
    if path.is_dir() or (is_glob(text) and not path.exists()):
        return [MotionSource(f, name, None) for f, name in expand_inputs(text)]
    if path.is_file() and path.suffix.lower() == ".json":
        data = read_index(path)
        if not data["clips"]:
            raise MotionFormatError(f"{path}: the motion index lists no clips")
        return [
            MotionSource(
                path.parent / e["file"],
                e["name"],
                float(e.get("weight", 1.0)),
                int(e["frames"]) if isinstance(e.get("frames"), int) else None,
            )
            for e in data["clips"]
        ]
    if path.is_file():
        return [MotionSource(path, None, None)]
    if text in BUILTIN_CLIPS:
        return [MotionSource(text, None, None)]
    if "," in text:
        return [item for part in text.split(",") if part.strip() for item in resolve_motion_spec(part)]
    raise MotionFormatError(
        f"{text}: not a motion file, folder, glob, index (.json), comma list or built-in clip "
        f"(built-ins: {', '.join(BUILTIN_CLIPS)})"
    )


def expand_clip_spec(spec: str | Path) -> list[str]:
    """One spec string per clip of ``spec`` (files and built-in names), for per-clip loops
    such as the evaluation suite. Names from an index are not kept (the file stem is used)."""
    return [str(src.item) for src in resolve_motion_spec(spec)]


def expand_clip_items(specs: Sequence[str | Path]) -> list[tuple[str, str]]:
    """``(label, spec)`` per clip of a list of clip specs, for per-clip loops (evaluation).

    The spec of each clip is its file path or built-in name; its label is its index /
    folder name (``sub/walk1``), else the file stem or built-in name, else (when two
    clips would share a label) the full spec.
    """
    items = []
    for spec in specs:
        for src in resolve_motion_spec(spec):
            label = src.name or (src.item if isinstance(src.item, str) else Path(src.item).stem)
            items.append((label, str(src.item)))
    counts: dict[str, int] = {}
    for label, _ in items:
        counts[label] = counts.get(label, 0) + 1
    return [(label if counts[label] == 1 else spec, spec) for label, spec in items]


def clip_spec_label(spec: str | Path) -> str:
    """A short file-name-safe label of a clip spec (run folders of experiments): the built-in
    name, the file stem, the folder name (an index: its folder's), globs and comma lists
    joined with ``+``."""
    import re

    from robodreamer.motion.dataset import is_glob

    text = str(spec).strip()
    path = Path(text)
    if "," in text and not path.exists():
        return "+".join(clip_spec_label(part) for part in text.split(",") if part.strip())
    if is_glob(text) and not path.exists():
        label = "_".join(part for part in path.parts[-2:] if part not in ("/", ""))
        label = label.replace("**", "all").replace("*", "x").replace("?", "x")
    elif path.suffix.lower() == ".json":
        label = path.resolve().parent.name or "index"
    elif path.is_dir():
        label = path.resolve().name
    else:
        label = path.stem if path.suffix else text
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", label) or "clips"


def _collect(src) -> list[_Entry]:
    if isinstance(src, MotionClip):
        return [_Entry(src, None, src.name, None, None, f"clip:{src.name}")]
    if isinstance(src, (str, Path)):
        return [_Entry(None, m.item, m.name, m.weight, m.frames, str(m.item)) for m in resolve_motion_spec(src)]
    if isinstance(src, Iterable):
        return [e for item in src for e in _collect(item)]
    raise TypeError(f"MotionLibrary: expected clips, paths or a folder, got {type(src).__name__}")


def _load_item(item: Path | str, name: str | None) -> MotionClip:
    if isinstance(item, str) and not Path(item).exists():
        from robodreamer.motion.builtin import builtin_clip

        return builtin_clip(item)
    return load_motion(item, name=name)


def _release_freed_heap() -> None:
    """glibc keeps freed medium-sized blocks (the per-clip arrays of a big library) in its
    heap, counted in RSS; ``malloc_trim(0)`` returns them to the OS. A no-op elsewhere."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _normalised_weights(weights, num_clips: int) -> torch.Tensor:
    if weights is None:
        return torch.full((num_clips,), 1.0 / num_clips, dtype=torch.float32)
    w = torch.as_tensor(np.asarray(weights, dtype=np.float64) if not torch.is_tensor(weights) else weights)
    w = w.detach().to(torch.float64).reshape(-1).cpu()
    if w.numel() != num_clips:
        raise ValueError(f"MotionLibrary: {w.numel()} weights for {num_clips} clips")
    if not torch.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"MotionLibrary: weights must be finite, >= 0 and not all zero, got {w.tolist()}")
    return (w / w.sum()).to(torch.float32)

"""Run a policy at a fixed control rate against a :class:`~robodreamer.deploy.interfaces.RobotInterface`.

The runner owns the policy and the observation window; the robot owns the hardware or
simulator (see ``interfaces.py``). One control step (50 Hz, 20 ms budget):

1. read the robot (``read_state``; at an episode start the state ``reset`` returned);
2. append the observation token to the window (oldest slot dropped; before the episode
   start slots are invalid); a read with no new observation (``fresh=False``) becomes a
   valid, **masked** slot: the policy sees its [M] token there, as in training;
3. run the inference mode, get the raw action ``a_t`` (29);
4. write ``q* = default_joint_pos + action_scale * a_t`` (the env's convention,
   ``metadata["action_convention"]``);
5. real-time mode: sleep until the next tick (``time.perf_counter``); a tick whose work
   overran the period starts the next one at once (no catch-up bursts).

Policies (:func:`load_backend`): a PyTorch checkpoint (``teacher.pt`` / ``student.pt``,
fused CPU Mamba kernel), an ONNX model (onnxruntime) or a TorchScript model written by
``robodreamer.deploy.export``.

Inference modes (docs/method.md §5, the semantics of ``robodreamer.modules.inference``, whose
modules run them here for every backend: the exported windowed models are wrapped as the
``policy(window, valid, mask) -> actions`` callable those modules take):

- ``plain``: window of the last h observations -> ``a_t`` (last position);
- ``chunk:K``: every K steps run ``[o_{t-h+K} .. o_t, M x (K-1)]`` and execute the last K
  outputs over the next K steps (``ChunkedPolicy``; K = 1 is plain);
- ``refine``: ``[o_{t-h+2} .. o_t, M]`` -> mean of the outputs at the last three positions
  (``RefinedPolicy``);
- ``recurrent``: Mamba only, one O(1) step per observation with the state carried
  (``RecurrentMambaPolicy`` for checkpoints; the exported recurrent model's state tensors
  are carried the same way by :class:`ExportedRecurrentPolicy`).

Report (:meth:`Runner.run`): step compute time (window update + inference + target
computation), robot I/O time (simulator step and read), loop period, overruns (ticks
whose work exceeded the period) and the tracking metrics averaged over the alive steps
of each episode, then over episodes, as ``evaluate_policy`` does.
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from robodreamer.assets import g1_constants as C
from robodreamer.deploy.interfaces import RobotInterface, RobotState
from robodreamer.modules.inference import ChunkedPolicy, RecurrentMambaPolicy, RefinedPolicy

__all__ = [
    "PolicyBackend",
    "TorchPolicyBackend",
    "OnnxPolicyBackend",
    "TorchScriptPolicyBackend",
    "load_backend",
    "ExportedRecurrentPolicy",
    "parse_mode",
    "Runner",
    "run_policy",
    "format_report",
    "MODES_HELP",
]

MODES_HELP = "plain | chunk:K (K = 1..h) | refine | recurrent (Mamba)"
WINDOW, VALID, MASK = "window", "window_valid", "window_mask"
OBS, OBS_MASK, IS_INIT, ACTION = "obs", "obs_mask", "is_init", "action"
TRACKING_METRICS = ("mpkpe", "mpjpe", "vel", "yaw_vel")


# ----------------------------------------------------------------------------------------
# policy backends
# ----------------------------------------------------------------------------------------


class PolicyBackend:
    """A policy as the runner sees it.

    Attributes: ``kind`` ("student" / "teacher"), ``obs_dim``, ``history``, ``backbone``,
    ``format`` ("pytorch" / "onnx" / "torchscript"), ``export_mode`` ("windowed" /
    "recurrent"; both for a PyTorch checkpoint), ``metadata`` (the export metadata, also
    built for checkpoints).
    """

    kind: str
    obs_dim: int
    history: int
    backbone: str
    format: str
    metadata: dict

    def supports(self, mode: str) -> bool:
        return self.metadata["mode"] == ("recurrent" if mode == "recurrent" else "windowed")

    def windowed(self, window: torch.Tensor, valid: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, h, D) float32, (B, h) bool, (B, h) bool -> action means (B, h, 29)."""
        raise NotImplementedError

    def recurrent_policy(self) -> TensorDictModuleBase:
        """A stateful td -> td module reading OBS, OBS_MASK, IS_INIT and writing ACTION."""
        raise NotImplementedError


class TorchPolicyBackend(PolicyBackend):
    """A TemporalPolicy from a checkpoint, run in PyTorch (fused Mamba kernel where built)."""

    format = "pytorch"

    def __init__(self, policy, cfg, kind: str, source: str | None = None):
        from robodreamer.deploy.export import policy_metadata

        self.policy = policy.eval().requires_grad_(False)
        self.cfg, self.kind = cfg, kind
        self.obs_dim, self.history, self.backbone = int(policy.obs_dim), int(cfg.history), policy.backbone_name
        self.metadata = policy_metadata(policy, cfg, kind, "windowed", "pytorch", checkpoint=source)

    def supports(self, mode: str) -> bool:
        return mode != "recurrent" or hasattr(self.policy.backbone, "step")

    @torch.no_grad()
    def windowed(self, window, valid, mask):
        return self.policy(window, valid, mask)[0]

    def recurrent_policy(self):
        return RecurrentMambaPolicy(self.policy, obs_key=OBS, mask_key=OBS_MASK, is_init_key=IS_INIT, action_key=ACTION)


class _ExportedBackend(PolicyBackend):
    def __init__(self, path: Path, metadata: dict):
        self.path, self.metadata = path, metadata
        self.kind, self.obs_dim, self.history = metadata["kind"], int(metadata["obs_dim"]), int(metadata["history"])
        self.backbone = metadata["backbone"]
        self.state_spec = metadata.get("state", [])

    def init_state(self, batch: int) -> list[np.ndarray]:
        return [np.zeros((batch, *s["shape"]), dtype=np.float32) for s in self.state_spec]

    def step(self, obs: np.ndarray, masked: np.ndarray, state: list[np.ndarray]):
        """obs (B, D), masked (B,) float32, state -> (action (B, 29), new state)."""
        raise NotImplementedError

    def recurrent_policy(self):
        return ExportedRecurrentPolicy(self)


class OnnxPolicyBackend(_ExportedBackend):
    """An exported ONNX model run with onnxruntime (``threads`` intra-op threads)."""

    format = "onnx"

    def __init__(self, path: Path, metadata: dict, threads: int = 1):
        super().__init__(path, metadata)
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover - depends on the installed extras
            raise ImportError("running an ONNX policy needs onnxruntime: pip install -e .[export]") from exc
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        self.input_names = [i.name for i in self.session.get_inputs()]

    def windowed(self, window, valid, mask):
        out = self.session.run(
            None,
            {
                "window": np.ascontiguousarray(window.numpy(), dtype=np.float32),
                "valid": valid.numpy().astype(np.float32),
                "mask": mask.numpy().astype(np.float32),
            },
        )[0]
        return torch.from_numpy(out)

    def step(self, obs, masked, state):
        feed = {"obs": obs.astype(np.float32, copy=False), "masked": masked.astype(np.float32, copy=False)}
        feed.update({name: s for name, s in zip(self.input_names[2:], state)})
        out = self.session.run(None, feed)
        return out[0], list(out[1:])


class TorchScriptPolicyBackend(_ExportedBackend):
    """An exported TorchScript model (``torch.jit.load``)."""

    format = "torchscript"

    def __init__(self, path: Path, metadata: dict):
        super().__init__(path, metadata)
        from robodreamer.deploy.export import jit_load

        self.module = jit_load(path).eval()

    @torch.no_grad()
    def windowed(self, window, valid, mask):
        return self.module(window, valid.float(), mask.float())

    @torch.no_grad()
    def step(self, obs, masked, state):
        out = self.module(
            torch.from_numpy(obs), torch.from_numpy(masked.astype(np.float32)), *[torch.from_numpy(s) for s in state]
        )
        return out[0].numpy(), [o.numpy() for o in out[1:]]


def _is_torchscript(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            return any("/code/" in n or n.endswith("constants.pkl") for n in z.namelist())
    except zipfile.BadZipFile:
        return False


def load_backend(policy, threads: int = 1) -> PolicyBackend:
    """A :class:`PolicyBackend` from a path (``.onnx``, TorchScript, or a training checkpoint),
    a ``(policy, cfg, kind)`` tuple, or a backend (returned as is)."""
    if isinstance(policy, PolicyBackend):
        return policy
    if isinstance(policy, tuple):
        return TorchPolicyBackend(*policy)
    path = Path(policy)
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}")
    from robodreamer.deploy.export import read_metadata

    if path.suffix == ".onnx":
        return OnnxPolicyBackend(path, read_metadata(path), threads=threads)
    if _is_torchscript(path):
        return TorchScriptPolicyBackend(path, read_metadata(path))
    from robodreamer.training.policies import load_policy

    pol, cfg, kind = load_policy(path)
    return TorchPolicyBackend(pol, cfg, kind, source=str(path))


class ExportedRecurrentPolicy(TensorDictModuleBase):
    """Recurrent mode for an exported recurrent model: carries its state tensors per episode.

    Reads OBS (B, D), OBS_MASK (B, 1) bool and IS_INIT (B, 1) bool; zeroes the state of envs
    whose IS_INIT is set (and on the first call / a new batch size); writes ACTION (B, 29).
    """

    def __init__(self, backend: _ExportedBackend):
        super().__init__()
        self.backend = backend
        self.in_keys, self.out_keys = [OBS, OBS_MASK, IS_INIT], [ACTION]
        self.reset_state()

    def reset_state(self) -> None:
        self._state = None

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(OBS).numpy().astype(np.float32)
        B = obs.shape[0]
        masked = td.get(OBS_MASK).reshape(B, -1)[:, -1].numpy().astype(np.float32)
        init = td.get(IS_INIT).reshape(B, -1).any(-1).numpy()
        if self._state is None or self._state[0].shape[0] != B:
            self._state = self.backend.init_state(B)
        elif init.any():
            keep = (~init).astype(np.float32)
            self._state = [s * keep.reshape(B, *([1] * (s.ndim - 1))) for s in self._state]
        action, self._state = self.backend.step(obs, masked, self._state)
        td.set(ACTION, torch.from_numpy(np.asarray(action, dtype=np.float32)))
        return td


# ----------------------------------------------------------------------------------------
# modes
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Mode:
    name: str  # plain | chunk | refine | recurrent
    chunk: int = 1

    def __str__(self) -> str:
        return f"chunk:{self.chunk}" if self.name == "chunk" else self.name


def parse_mode(text: str, history: int | None = None) -> Mode:
    """``"plain"``, ``"chunk:K"``, ``"refine"`` or ``"recurrent"`` -> :class:`Mode` (checked against ``history``)."""
    text = str(text).strip()
    if text in ("plain", "refine", "recurrent"):
        if text == "refine" and history is not None and history < 3:
            raise ValueError(f"refine needs a history of at least 3, the policy has {history}")
        return Mode(text)
    if text.startswith("chunk:"):
        try:
            k = int(text.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"bad chunk mode {text!r}: expected chunk:K with an integer K") from None
        if k < 1 or (history is not None and k > history):
            raise ValueError(f"chunk size K={k} must be in 1..{history if history is not None else 'h'}")
        return Mode("chunk", k)
    raise ValueError(f"unknown inference mode {text!r}; choose one of {MODES_HELP}")


def make_controller(backend: PolicyBackend, mode: Mode) -> TensorDictModuleBase:
    """The inference-mode module for ``backend`` (td -> td writing ACTION)."""
    if not backend.supports(mode.name):
        if mode.name == "recurrent":
            raise ValueError(
                f"recurrent mode needs a Mamba policy exported with mode='recurrent' (or its checkpoint); "
                f"got a {backend.format} {backend.metadata.get('mode', 'windowed')} {backend.backbone} policy"
            )
        raise ValueError(
            f"mode {mode} needs a windowed policy; this {backend.format} export is recurrent "
            "(use --mode recurrent, or export with --mode windowed)"
        )
    if mode.name == "recurrent":
        return backend.recurrent_policy()
    fn = backend.windowed  # (window, valid, mask) -> actions: the contract the inference modules take
    if mode.name == "refine":
        return RefinedPolicy(fn, window_key=WINDOW, valid_key=VALID, mask_key=MASK, action_key=ACTION)
    return ChunkedPolicy(
        fn,
        chunk_size=mode.chunk,
        window_key=WINDOW,
        valid_key=VALID,
        mask_key=MASK,
        action_key=ACTION,
        is_init_key=IS_INIT,
    )


# ----------------------------------------------------------------------------------------
# runner
# ----------------------------------------------------------------------------------------


@dataclass
class StepRecord:
    """What happened at one control step (``Runner(record=True)``)."""

    step: int
    fresh: bool
    window_mask: np.ndarray  # (h,) bool, the mask the policy was given
    window_valid: np.ndarray  # (h,) bool
    action: np.ndarray  # (29,) raw action executed
    state: RobotState  # the state read at the start of the step


@dataclass
class EpisodeResult:
    steps: int
    terminated: bool
    truncated: bool
    metrics: dict[str, float]  # per-step means over the episode (SI units)
    compute_s: list[float] = field(default_factory=list)
    io_s: list[float] = field(default_factory=list)
    period_s: list[float] = field(default_factory=list)
    dropped: int = 0
    records: list[StepRecord] = field(default_factory=list)
    final_state: RobotState | None = None  # the state read after the last step


def _stats_ms(values) -> dict[str, float]:
    if len(values) == 0:
        return {"mean": float("nan"), "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    a = 1000.0 * np.asarray(values, dtype=np.float64)
    return {
        "mean": float(a.mean()),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


class Runner:
    """Run ``policy`` on ``robot`` in inference ``mode`` at the control rate.

    Args:
        policy: path / ``(policy, cfg, kind)`` / :class:`PolicyBackend` (see :func:`load_backend`).
        robot: a :class:`RobotInterface`.
        mode: ``"plain"``, ``"chunk:K"``, ``"refine"`` or ``"recurrent"``.
        realtime: pace the loop to ``control_dt`` with ``time.perf_counter`` + sleep; ``False``
            runs as fast as possible (simulation only).
        control_dt: loop period (default: the robot's, 0.02 s).
        threads: inference threads (torch during each episode, restored afterwards; onnxruntime
            sessions); 1 is fastest for these small models at batch 1 and leaves the other core
            to the simulator. ``None``: leave torch's setting alone.
        record: keep a :class:`StepRecord` per step in each :class:`EpisodeResult`.
    """

    def __init__(
        self,
        policy,
        robot: RobotInterface,
        mode: str = "plain",
        realtime: bool = True,
        control_dt: float | None = None,
        threads: int | None = 1,
        record: bool = False,
    ):
        self.threads = None if threads is None else int(threads)
        self.backend = load_backend(policy, threads=threads or 1)
        self.robot = robot
        self.mode = parse_mode(mode, self.backend.history)
        self.controller = make_controller(self.backend, self.mode)
        self.realtime = bool(realtime)
        self.control_dt = float(control_dt if control_dt is not None else robot.control_dt)
        self.record = record
        meta = self.backend.metadata
        self.default_joint_pos = np.asarray(meta["default_joint_pos"], dtype=np.float64)
        self.action_scale = np.asarray(meta["action_scale"], dtype=np.float64)
        if meta["joint_names"] != list(C.JOINT_NAMES):
            raise ValueError("the policy's joint order differs from robodreamer.assets.g1_constants.JOINT_NAMES")

    def targets(self, action: np.ndarray) -> np.ndarray:
        """Raw action (29,) -> joint position targets (rad)."""
        return self.default_joint_pos + self.action_scale * np.asarray(action, dtype=np.float64)

    def run_episode(self, seconds: float) -> EpisodeResult:
        """One episode of at most ``seconds`` (torch runs with ``threads`` threads meanwhile)."""
        prev = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        try:
            return self._run_episode(seconds)
        finally:
            torch.set_num_threads(prev)

    def _run_episode(self, seconds: float) -> EpisodeResult:
        h, D, kind = self.backend.history, self.backend.obs_dim, self.backend.kind
        max_steps = max(1, int(math.ceil(seconds / self.control_dt - 1e-9)))
        window = torch.zeros(1, h, D)
        valid = torch.zeros(1, h, dtype=torch.bool)
        mask = torch.zeros(1, h, dtype=torch.bool)
        if hasattr(self.controller, "reset_state"):
            self.controller.reset_state()
        sums = {k: 0.0 for k in TRACKING_METRICS}
        res = EpisodeResult(steps=0, terminated=False, truncated=False, metrics={})
        state = self.robot.reset()
        perf = time.perf_counter
        t_prev = None
        deadline = perf()
        for k in range(max_steps + 1):
            t0 = perf()
            if t_prev is not None:
                res.period_s.append(t0 - t_prev)
            t_prev = t0
            if k > 0:
                state = self.robot.read_state()
                for name in TRACKING_METRICS:
                    sums[name] += state.metrics.get(name, float("nan"))
                res.dropped += int(not state.fresh)
                if state.done or k == max_steps:
                    res.terminated, res.truncated = state.terminated, state.truncated or not state.done
                    res.final_state = state
                    break
            t1 = perf()
            # --- the window: drop the oldest slot, append the current observation (or [M])
            tok = state.token(kind, D)
            window = torch.roll(window, -1, dims=1)
            valid = torch.roll(valid, -1, dims=1)
            mask = torch.roll(mask, -1, dims=1)
            if tok is None:
                window[0, -1] = 0.0
                mask[0, -1] = True
            else:
                window[0, -1] = torch.from_numpy(np.asarray(tok, dtype=np.float32))
                mask[0, -1] = False
            valid[0, -1] = True
            td = TensorDict(
                {
                    WINDOW: window,
                    VALID: valid,
                    MASK: mask,
                    OBS: window[:, -1],
                    OBS_MASK: mask[:, -1:],
                    IS_INIT: torch.tensor([[k == 0]]),
                },
                batch_size=[1],
            )
            action = self.controller(td).get(ACTION)[0].numpy().astype(np.float64)
            q_target = self.targets(action)
            t2 = perf()
            self.robot.write_targets(q_target)
            t3 = perf()
            res.compute_s.append(t2 - t1)
            res.io_s.append((t1 - t0) + (t3 - t2))
            res.steps += 1
            if self.record:
                res.records.append(
                    StepRecord(k, state.fresh, mask[0].numpy().copy(), valid[0].numpy().copy(), action.copy(), state)
                )
            if self.realtime:
                deadline += self.control_dt
                now = perf()
                if now < deadline:
                    time.sleep(deadline - now)
                else:  # overran: start the next tick now, do not try to catch up
                    deadline = now
        n = max(res.steps, 1)
        res.metrics = {name: sums[name] / n for name in TRACKING_METRICS}
        return res

    def run(self, seconds: float = 10.0, episodes: int = 1, total_seconds: float | None = None) -> dict:
        """Run ``episodes`` episodes of at most ``seconds`` each, and more until ``total_seconds``
        of control time have run (timing measurements with policies that fall early); returns
        the report dict."""
        if episodes < 1:
            raise ValueError("episodes must be >= 1")
        self.episodes = []
        while len(self.episodes) < episodes or (
            total_seconds is not None and sum(e.steps for e in self.episodes) * self.control_dt < total_seconds - 1e-9
        ):
            self.episodes.append(self.run_episode(seconds))
        return self.report(seconds)

    def report(self, seconds: float) -> dict:
        eps = self.episodes
        compute = [x for e in eps for x in e.compute_s]
        io = [x for e in eps for x in e.io_s]
        work = [c + i for e in eps for c, i in zip(e.compute_s, e.io_s)]
        period = [x for e in eps for x in e.period_s]
        budget = self.control_dt
        per_ep = [
            {
                "steps": e.steps,
                "seconds": e.steps * budget,
                "fell": e.terminated,
                "success": e.truncated and not e.terminated,
                "mpkpe_mm": 1000 * e.metrics["mpkpe"],
                "mpjpe": 1000 * e.metrics["mpjpe"],
                "vel": e.metrics["vel"],
                "yaw_vel": e.metrics["yaw_vel"],
                "dropped": e.dropped,
            }
            for e in eps
        ]

        def agg(key):
            v = np.asarray([p[key] for p in per_ep], dtype=np.float64)
            std = float(v.std(ddof=1)) if len(v) > 1 else 0.0
            return float(v.mean()), std

        tracking = {}
        for key in ("mpkpe_mm", "mpjpe", "vel", "yaw_vel", "steps"):
            m, s = agg(key)
            name = "episode_length" if key == "steps" else key
            tracking[name], tracking[name + "_std"] = m, s
        tracking["episode_length_s"] = tracking["episode_length"] * budget
        tracking["fell"] = float(np.mean([p["fell"] for p in per_ep]))
        tracking["success"] = float(np.mean([p["success"] for p in per_ep]))
        robot = {k: getattr(self.robot, k) for k in ("latency_ms", "jitter_ms", "dropout") if hasattr(self.robot, k)}
        robot["dropped_fraction"] = sum(p["dropped"] for p in per_ep) / max(1, sum(p["steps"] for p in per_ep))
        return {
            "policy": self.backend.metadata.get("checkpoint")
            if self.backend.format == "pytorch"
            else str(self.backend.path),
            "format": self.backend.format,
            "kind": self.backend.kind,
            "backbone": self.backend.backbone,
            "history": self.backend.history,
            "mode": str(self.mode),
            "realtime": self.realtime,
            "episodes": len(eps),
            "seconds_per_episode": seconds,
            "robot": robot,
            "timing": {
                "budget_ms": 1000 * budget,
                "steps": len(compute),
                "compute_ms": _stats_ms(compute),
                "robot_io_ms": _stats_ms(io),
                "work_ms": _stats_ms(work),
                "period_ms": _stats_ms(period),
                "overruns": int(sum(w > budget for w in work)),
                "load_avg": _loadavg(),
            },
            "tracking": tracking,
            "per_episode": per_ep,
        }


def _loadavg() -> list[float] | None:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


def run_policy(
    policy,
    robot: RobotInterface | None = None,
    mode: str = "plain",
    seconds: float = 10.0,
    episodes: int = 1,
    realtime: bool = True,
    threads: int | None = 1,
    **robot_kwargs,
) -> dict:
    """Load ``policy``, run it on ``robot`` (default: a :class:`MujocoRobot` built from
    ``robot_kwargs``, on the policy's training clip) and return the report dict."""
    backend = load_backend(policy, threads=threads or 1)
    own = robot is None
    if own:
        from robodreamer.deploy.interfaces import MujocoRobot

        robot_kwargs.setdefault("clip", backend.metadata.get("clip") or "arm_wave")
        robot_kwargs.setdefault("episode_s", seconds)
        robot = MujocoRobot(**robot_kwargs)
    try:
        return Runner(backend, robot, mode=mode, realtime=realtime, threads=threads).run(seconds, episodes)
    finally:
        if own:
            robot.close()


def format_report(rep: dict) -> str:
    """A short text table of a :meth:`Runner.run` report."""
    t, m, r = rep["timing"], rep["tracking"], rep["robot"]
    c, p, w = t["compute_ms"], t["period_ms"], t["work_ms"]
    lines = [
        f"policy {rep['policy']} ({rep['format']}, {rep['kind']}, {rep['backbone']}, h={rep['history']}), mode {rep['mode']}, "
        f"{'real-time' if rep['realtime'] else 'as fast as possible'}, {rep['episodes']} episode(s) <= "
        f"{rep['seconds_per_episode']:g} s",
        "robot: " + ", ".join(f"{k} {v:.3g}" for k, v in r.items()),
        f"{'timing (ms)':<22}{'mean':>8}{'p50':>8}{'p99':>8}{'max':>8}",
        f"{'  step compute':<22}{c['mean']:8.3f}{c['p50']:8.3f}{c['p99']:8.3f}{c['max']:8.3f}",
        f"{'  compute + robot io':<22}{w['mean']:8.3f}{w['p50']:8.3f}{w['p99']:8.3f}{w['max']:8.3f}",
        f"{'  loop period':<22}{p['mean']:8.3f}{p['p50']:8.3f}{p['p99']:8.3f}{p['max']:8.3f}",
        f"  budget {t['budget_ms']:.0f} ms, overruns {t['overruns']} of {t['steps']} steps, load {t['load_avg']}",
        f"tracking: E_mpkpe {m['mpkpe_mm']:.1f} +- {m['mpkpe_mm_std']:.1f} mm, E_mpjpe {m['mpjpe']:.1f} +- {m['mpjpe_std']:.1f} "
        f"(rad x 1000), E_vel {m['vel']:.3f} m/s, E_yaw-vel {m['yaw_vel']:.3f} rad/s",
        f"episode length {m['episode_length']:.1f} +- {m['episode_length_std']:.1f} steps ({m['episode_length_s']:.2f} s), "
        f"fell {m['fell']:.2f}, success {m['success']:.2f}",
    ]
    return "\n".join(lines)


def save_report(rep: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(rep, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))

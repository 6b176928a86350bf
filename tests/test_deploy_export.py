"""Export to ONNX / TorchScript: the exported models compute what the PyTorch policy computes.

Each ONNX export takes a few seconds (torch.export + ONNX translation), so every model is
exported once per module (``_exported``) and shared by the tests that need it.
"""

import importlib
import json
import math

import numpy as np
import pytest
import torch

from robodreamer.assets import g1_constants as C
from robodreamer.deploy.export import METADATA_KEY, export_policy, jit_load, read_metadata
from robodreamer.deploy.interfaces import ReplayRobot, RobotState
from robodreamer.deploy.runner import Runner, load_backend
from robodreamer.training.checkpoint import save_checkpoint
from robodreamer.training.config import StudentConfig, TeacherConfig
from robodreamer.training.policies import load_policy, make_student_policy, make_teacher_policy


def _missing(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ImportError:
        return True
    return False


ONNX_MISSING = [m for m in ("onnx", "onnxruntime", "onnxscript") if _missing(m)]
needs_onnx = pytest.mark.skipif(
    bool(ONNX_MISSING), reason=f"{', '.join(ONNX_MISSING)} not installed: pip install 'robodreamer[export]'"
)
FORMATS = [pytest.param("onnx", marks=needs_onnx), "torchscript"]  # TorchScript needs no extra: it always runs
ort = None if "onnxruntime" in ONNX_MISSING else importlib.import_module("onnxruntime")
H = 8


def _randomise(policy, seed):
    """Non-trivial normaliser statistics, [M] token and an O(1) action head (the default
    head starts at 0.01 x its init, which would make every comparison trivially small)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        D = policy.obs_dim
        policy.obs_norm.mean.copy_(torch.randn(D, generator=g) * 2.0)
        policy.obs_norm.var.copy_(torch.rand(D, generator=g) * 3.0 + 0.2)
        policy.obs_norm.count.fill_(1000)
        policy.mask_token.copy_(torch.randn(policy.d_model, generator=g))
        policy.action_head.weight.copy_(torch.randn(policy.action_head.weight.shape, generator=g) * 0.3)
        policy.action_head.bias.copy_(torch.randn(policy.action_dim, generator=g) * 0.1)
    return policy


def _save(path, kind, backbone="mamba", seed=0):
    torch.manual_seed(seed)
    if kind == "student":
        cfg = StudentConfig(history=H, backbone=backbone)
        policy = make_student_policy(cfg)
    else:
        cfg = TeacherConfig(history=H, backbone=backbone)
        policy = make_teacher_policy(cfg)
    _randomise(policy, seed)
    save_checkpoint(path, modules={"policy": policy}, optimizer=None, config=cfg, step=0, extra={"kind": kind})
    return path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    return {
        "student_mamba": _save(d / "student_mamba.pt", "student", "mamba", 1),
        "student_mlp": _save(d / "student_mlp.pt", "student", "mlp", 2),
        "teacher_mamba": _save(d / "teacher_mamba.pt", "teacher", "mamba", 3),
        "student_gru": _save(d / "student_gru.pt", "student", "gru", 4),
        "student_lstm": _save(d / "student_lstm.pt", "student", "lstm", 5),
        "student_transformer": _save(d / "student_transformer.pt", "student", "transformer", 6),
    }


@pytest.fixture(scope="module")
def exported(ckpts, tmp_path_factory):
    """exported(name, fmt, mode) -> path, exporting on first use."""
    d = tmp_path_factory.mktemp("export")
    cache = {}

    def get(name, fmt, mode="windowed"):
        key = (name, fmt, mode)
        if key not in cache:
            out = d / f"{name}.{mode}.{'onnx' if fmt == 'onnx' else 'ts'}"
            export_policy(ckpts[name], out, format=fmt, mode=mode)
            cache[key] = out
        return cache[key]

    return get


def _windows(D, B=4, seed=0):
    """Random raw windows with leading-invalid slots, masked slots (trailing and interior) and
    NaN in every hidden slot (the export must not let it through)."""
    g = torch.Generator().manual_seed(seed)
    window = torch.randn(B, H, D, generator=g) * 3.0
    valid = torch.ones(B, H, dtype=torch.bool)
    mask = torch.zeros(B, H, dtype=torch.bool)
    rows = {
        0: ("valid", slice(0, 5)),
        2: ("valid", slice(0, H - 1)),  # 3 steps / 1 step into an episode
        1: ("mask", slice(H - 2, H)),
        3: ("mask", slice(2, 3)),
    }  # trailing (chunking-like) / interior (dropout)
    for r, (what, sl) in rows.items():
        if r < B:
            (valid if what == "valid" else mask)[r, sl] = what == "mask"
    mask[0, -1] = True
    hidden = ~valid | mask
    window[hidden] = float("nan")
    return window, valid, mask


def _reference(ckpt, window, valid, mask):
    policy, _, _ = load_policy(ckpt)
    with torch.no_grad():
        return policy(window, valid, mask)[0].numpy()


def _run_windowed(path, fmt, window, valid, mask):
    if fmt == "onnx":
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return sess.run(None, {"window": window.numpy(), "valid": valid.float().numpy(), "mask": mask.float().numpy()})[
            0
        ]
    module = jit_load(path)
    with torch.no_grad():
        return module(window, valid.float(), mask.float()).numpy()


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    "name", ["student_mamba", "student_mlp", "teacher_mamba", "student_gru", "student_lstm", "student_transformer"]
)
def test_windowed_export_matches_pytorch(ckpts, exported, name, fmt):
    path = exported(name, fmt)
    D = 154 if name.startswith("student") else 440
    window, valid, mask = _windows(D, seed=len(name))
    ref = _reference(ckpts[name], window, valid, mask)
    assert np.isfinite(ref).all() and np.abs(ref).max() > 0.1  # a meaningful comparison
    out = _run_windowed(path, fmt, window, valid, mask)
    assert out.shape == (4, H, 29)
    np.testing.assert_allclose(out, ref, atol=1e-5, rtol=1e-5)
    # the batch dimension is dynamic
    for B in (1, 7):
        w, v, m = _windows(D, B=B, seed=B)
        np.testing.assert_allclose(
            _run_windowed(path, fmt, w, v, m), _reference(ckpts[name], w, v, m), atol=1e-5, rtol=1e-5
        )


@needs_onnx
def test_masks_and_validity_change_the_exported_output(exported):
    """The [M] token and the validity mask are really inside the ONNX graph."""
    path = exported("student_mamba", "onnx")
    window, valid, mask = _windows(154, seed=5)
    window = torch.nan_to_num(window, nan=0.5)
    base = _run_windowed(path, "onnx", window, valid, torch.zeros_like(mask))
    masked = _run_windowed(path, "onnx", window, valid, mask)
    assert np.abs(masked[0, -1] - base[0, -1]).max() > 1e-3  # row 0's last slot is masked
    all_valid = _run_windowed(path, "onnx", window, torch.ones_like(valid), torch.zeros_like(mask))
    assert np.abs(all_valid[2, -1] - base[2, -1]).max() > 1e-3  # row 2 had only its last slot valid


@pytest.mark.parametrize("fmt", FORMATS)
def test_recurrent_export_carries_state_like_pytorch(ckpts, exported, fmt):
    path = exported("student_mamba", fmt, "recurrent")
    meta = read_metadata(path)
    assert [s["name"] for s in meta["state"]] == ["conv_state_0", "ssm_state_0", "conv_state_1", "ssm_state_1"]
    policy, _, _ = load_policy(ckpts["student_mamba"])
    B, T = 3, 2 * H + 3  # longer than the window: the recurrence keeps its whole memory
    g = torch.Generator().manual_seed(7)
    obs = torch.randn(T, B, 154, generator=g) * 2.0
    masked = torch.rand(T, B, generator=g) < 0.3
    state = policy.init_state(B)
    exp_state = [np.zeros((B, *s["shape"]), dtype=np.float32) for s in meta["state"]]
    sess = ort.InferenceSession(str(path)) if fmt == "onnx" else None
    module = jit_load(path) if fmt == "torchscript" else None
    outs, refs = [], []
    for t in range(T):
        with torch.no_grad():
            a, _, state = policy.step(obs[t], state, masked[t])
        if sess is not None:
            feed = {"obs": obs[t].numpy(), "masked": masked[t].float().numpy()}
            feed.update({s["name"]: x for s, x in zip(meta["state"], exp_state)})
            res = sess.run(None, feed)
        else:
            with torch.no_grad():
                res = [r.numpy() for r in module(obs[t], masked[t].float(), *[torch.from_numpy(x) for x in exp_state])]
        out, exp_state = res[0], list(res[1:])
        outs.append(out)
        refs.append(a.numpy())
    np.testing.assert_allclose(np.stack(outs), np.stack(refs), atol=1e-5, rtol=1e-5)
    flat_ref = np.concatenate([x.reshape(B, -1) for s in state for x in s], axis=1)
    flat_out = np.concatenate([x.reshape(B, -1) for x in exp_state], axis=1)
    np.testing.assert_allclose(flat_out, flat_ref, atol=1e-5, rtol=1e-5)


@needs_onnx
def test_metadata_sidecar_and_embedded(ckpts, exported):
    import onnx

    path = exported("student_mamba", "onnx")
    side = json.loads((path.parent / (path.name + ".json")).read_text())
    model = onnx.load(str(path))
    embedded = json.loads({p.key: p.value for p in model.metadata_props}[METADATA_KEY])
    assert side == embedded
    assert side["joint_names"] == list(C.JOINT_NAMES)
    np.testing.assert_allclose(side["default_joint_pos"], C.DEFAULT_JOINT_POS)
    np.testing.assert_allclose(side["action_scale"], C.ACTION_SCALE)
    np.testing.assert_allclose(side["kp"], C.KP)
    np.testing.assert_allclose(side["kd"], C.KD)
    assert side["history"] == H and side["obs_dim"] == 154 and side["control_rate_hz"] == 50.0
    assert (side["mode"], side["kind"], side["backbone"], side["format"]) == ("windowed", "student", "mamba", "onnx")
    assert "default_joint_pos[j] + action_scale[j] * action[j]" in side["action_convention"]
    assert [i["name"] for i in side["inputs"]] == ["window", "valid", "mask"]
    assert sum(t["dim"] for t in side["observation"]["terms"]) == 154
    # TorchScript: the same metadata in the extra file; the teacher's token layout adds up to 440
    ts = exported("teacher_mamba", "torchscript")
    (ts.parent / (ts.name + ".json")).unlink()  # force the embedded copy
    meta = read_metadata(ts)
    assert meta["kind"] == "teacher" and meta["obs_dim"] == 440 and meta["format"] == "torchscript"
    assert sum(t["dim"] for t in meta["observation"]["terms"]) == 440


@needs_onnx
def test_runner_on_exported_models_matches_checkpoint(ckpts, exported):
    """The runner's inference modes give the same actions on an ONNX export as on the checkpoint."""
    g = np.random.default_rng(0)
    states = [
        RobotState(
            timestamp=0.02 * k,
            step=k,
            fresh=bool(k == 0 or g.random() > 0.25),
            policy_obs=g.normal(size=154).astype(np.float32),
        )
        for k in range(3 * H)
    ]
    states = [s if s.fresh else RobotState(timestamp=s.timestamp, step=s.step, fresh=False) for s in states]
    for mode in ("plain", "chunk:3", "refine"):
        actions = {}
        for src in ("ckpt", "onnx"):
            policy = ckpts["student_mamba"] if src == "ckpt" else exported("student_mamba", "onnx")
            runner = Runner(policy, ReplayRobot(states), mode=mode, realtime=False, record=True)
            ep = runner.run_episode(seconds=len(states) * 0.02)
            actions[src] = np.stack([r.action for r in ep.records])
        assert actions["ckpt"].shape == (len(states) - 1, 29)
        np.testing.assert_allclose(actions["onnx"], actions["ckpt"], atol=1e-5, rtol=1e-5)
    ep_actions = []
    for policy in (ckpts["student_mamba"], exported("student_mamba", "onnx", "recurrent")):
        runner = Runner(policy, ReplayRobot(states), mode="recurrent", realtime=False, record=True)
        ep_actions.append(np.stack([r.action for r in runner.run_episode(len(states) * 0.02).records]))
    np.testing.assert_allclose(ep_actions[1], ep_actions[0], atol=1e-5, rtol=1e-5)


def test_bad_export_requests(ckpts, tmp_path):
    with pytest.raises(ValueError, match="Mamba"):
        export_policy(ckpts["student_mlp"], tmp_path / "x.onnx", mode="recurrent")
    with pytest.raises(ValueError, match="format"):
        export_policy(ckpts["student_mamba"], tmp_path / "x.tflite", format="tflite")
    with pytest.raises(ValueError, match="mode"):
        export_policy(ckpts["student_mamba"], tmp_path / "x.onnx", mode="chunked")
    with pytest.raises(FileNotFoundError):
        export_policy(tmp_path / "missing.pt", tmp_path / "x.onnx")
    junk = tmp_path / "junk.pt"
    torch.save([1, 2, 3], junk)
    with pytest.raises(ValueError, match="not a RoboDreamer checkpoint"):
        export_policy(junk, tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()
    with pytest.raises(FileNotFoundError):
        load_backend(tmp_path / "missing.onnx")


def test_exported_recurrent_rejects_windowed_modes(exported):
    path = exported("student_mamba", "torchscript", "recurrent")
    states = [RobotState(timestamp=0.0, step=0, policy_obs=np.zeros(154, np.float32))]
    with pytest.raises(ValueError, match="recurrent"):
        Runner(path, ReplayRobot(states), mode="plain", realtime=False)
    windowed = exported("student_mlp", "torchscript")
    with pytest.raises(ValueError, match="Mamba"):
        Runner(windowed, ReplayRobot(states), mode="recurrent", realtime=False)
    assert math.isclose(read_metadata(windowed)["control_dt"], 0.02)

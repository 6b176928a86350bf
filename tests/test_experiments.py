"""The experiment recipes: variant configs, a smoke-scale run writing its table, bad input."""

from __future__ import annotations

import json

import pytest
import torch

from robodreamer.training.experiments import EXPERIMENTS, SCALES, run_experiment, student_config, teacher_config


def test_every_experiment_has_valid_variants_and_protocols():
    from robodreamer.evaluation.protocols import parse_protocol

    for exp in EXPERIMENTS.values():
        names = [v.name for v in exp.variants]
        assert len(set(names)) == len(names), exp.name
        for p in exp.protocols:
            parse_protocol(p)
        for v in exp.variants:
            for scale in SCALES:
                cfg = student_config(v, scale, "stand")
                for k, val in v.student.items():
                    assert getattr(cfg, k) == val, (exp.name, v.name, k)
    hist = student_config(EXPERIMENTS["history"].variants[-1], "cpu", "stand")
    assert hist.history == 45 and hist.iterations == 40 and hist.max_minutes is None
    layers = teacher_config(EXPERIMENTS["layers"].variants[0], "paper", "stand")
    assert layers.layers == 1 and layers.num_envs == 4096
    assert [v.student["mask_prob"] for v in EXPERIMENTS["mask_prob"].variants] == [0.3, 0.4, 0.5, 0.6]


def test_layers_field_changes_the_backbone_depth():
    from robodreamer.training.policies import make_student_policy

    cfg = student_config(EXPERIMENTS["layers"].variants[2], "smoke", "stand")
    assert len(make_student_policy(cfg).backbone.mamba.layers) == 3


def test_smoke_experiment_trains_evaluates_and_writes_its_table(tmp_path):
    out = tmp_path / "chunking"
    summary = run_experiment("chunking", out, ["stand"], scale="smoke", variants=["k1-3", "k1-3_no_consistency"])
    for v, lam in (("k1-3", 1.0), ("k1-3_no_consistency", 0.0)):
        cfg = torch.load(out / "stand" / v / "student.pt", weights_only=True)["config"]
        assert cfg["mask_len"] == 3 and cfg["lambda_cons"] == lam
    assert (out / "stand" / "teacher" / "teacher.pt").is_file()  # one shared teacher
    data = json.loads((out / "results.json").read_text())
    assert set(data["results"]) == {"k1-3", "k1-3_no_consistency", "teacher"}
    assert set(data["results"]["k1-3"]) == {f"chunk:{k}" for k in range(1, 6)}
    assert data["policies"]["k1-3"]["latency_ms_b1"] > 0
    table = (out / "table.md").read_text()
    assert "| k1-3_no_consistency |" in table and "chunk:5 E_mpkpe (mm)" in table
    assert (out / "chunking_mpkpe.png").read_bytes()[:4] == b"\x89PNG"
    # resumable: a second call trains nothing and reuses the checkpoints
    mtime = (out / "stand" / "k1-3" / "student.pt").stat().st_mtime
    again = run_experiment("chunking", out, ["stand"], scale="smoke", variants=["k1-3"], train_only=True)
    assert (out / "stand" / "k1-3" / "student.pt").stat().st_mtime == mtime
    assert list(again["trained"]) == ["stand/k1-3"]
    assert summary["shared_teacher"]


def test_experiment_bad_input(tmp_path):
    with pytest.raises(ValueError, match="unknown experiment"):
        run_experiment("nope", tmp_path, ["stand"], scale="smoke")
    with pytest.raises(ValueError, match="unknown variants"):
        run_experiment("chunking", tmp_path, ["stand"], scale="smoke", variants=["k9"])
    with pytest.raises(ValueError, match="unknown scale"):
        run_experiment("chunking", tmp_path, ["stand"], scale="huge")

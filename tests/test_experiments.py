"""The experiment recipes: variant configs, a smoke-scale run writing its table, bad input."""

from __future__ import annotations

import json

import pytest
import torch

from robodreamer.training.config import preset
from robodreamer.training.experiments import (
    EXPERIMENTS,
    SCALES,
    Claim,
    claim_verdicts,
    run_experiment,
    student_config,
    teacher_config,
)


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
    assert hist.history == 45
    layers = teacher_config(EXPERIMENTS["layers"].variants[0], "paper", "stand")
    assert layers.layers == 1 and layers.num_envs == 4096
    assert [v.student["mask_prob"] for v in EXPERIMENTS["mask_prob"].variants] == [0.3, 0.4, 0.5, 0.6]


@pytest.mark.parametrize(
    "student,match",
    [({"mask_probability": 0.3}, "unknown config field 'mask_probability'"), ({"mask_prob": 1.5}, r"\[0, 1\]")],
)
def test_a_variant_with_a_bad_student_field_names_itself(student, match):
    """A variant's student fields go through the --set checks: an unknown name and an impossible value
    are one-line errors that name the variant, not a config stored silently."""
    from robodreamer.training.experiments import Variant

    with pytest.raises(ValueError, match=match) as err:
        student_config(Variant("bad", student=student), "cpu", "stand")
    assert str(err.value).startswith("variant 'bad': ")


def test_layers_field_changes_the_backbone_depth():
    from robodreamer.training.policies import make_student_policy

    cfg = student_config(EXPERIMENTS["layers"].variants[2], "smoke", "stand")
    assert len(make_student_policy(cfg).backbone.mamba.layers) == 3


def test_cpu_scale_students_get_the_main_jobs_student_budget():
    """The experiments' students train exactly as long as the main job's (its student preset)."""
    budget = ("max_env_steps", "iterations", "max_minutes", "num_envs", "steps_per_env", "lr", "lr_final")
    budget += ("beta_iterations", "epochs", "minibatches", "history", "policy_average")
    main_job = preset("student", "cpu", clip="arm_wave")
    for exp in ("masking", "backbones", "chunking"):
        for v in EXPERIMENTS[exp].variants:
            cfg = student_config(v, "cpu", "arm_wave")
            for k in budget:
                if k not in v.student:
                    assert getattr(cfg, k) == getattr(main_job, k), (exp, v.name, k)
    assert main_job.max_env_steps == 150 * 64 * 24  # an env-step budget: the same on any machine
    assert SCALES["cpu"]["episodes"] >= 64 and len(SCALES["cpu"]["seeds"]) == 2


def test_smoke_experiment_trains_evaluates_and_writes_its_table(tmp_path):
    out = tmp_path / "chunking"
    summary = run_experiment(
        "chunking", out, ["stand"], scale="smoke", variants=["k1-3", "k1-3_no_consistency"], seeds=[0, 1]
    )
    for v, lam in (("k1-3", 1.0), ("k1-3_no_consistency", 0.0)):
        for seed in (0, 1):
            cfg = torch.load(out / "stand" / v / f"seed{seed}" / "student.pt", weights_only=True)["config"]
            assert (cfg["mask_len"], cfg["lambda_cons"], cfg["seed"]) == (3, lam, seed)
    assert (out / "stand" / "teacher" / "teacher.pt").is_file()  # one shared teacher
    data = json.loads((out / "results.json").read_text())
    assert set(data["results"]) == {"k1-3", "k1-3_no_consistency", "teacher"}
    assert set(data["results"]["k1-3"]) == {f"chunk:{k}" for k in range(1, 6)} | {"refine"}
    assert set(data["results"]["k1-3"]["chunk:2"]["seeds"]) == {"0", "1"}
    assert set(data["results"]["teacher"]["chunk:2"]["seeds"]) == {"0"}  # the teacher's own seed
    pooled = data["results"]["k1-3"]["chunk:2"]["overall"]["num_episodes"]
    assert pooled == 2 * data["results"]["k1-3"]["chunk:2"]["seeds"]["0"]["num_episodes"]
    assert data["policies"]["k1-3"]["latency_ms_b1"] > 0
    assert [c["claim"] for c in data["claims"]] == [EXPERIMENTS["chunking"].claims[1].name]  # the k1-3 pair only
    assert set(data["claims"][0]["pairs"][0]["per_seed"]) == {"0", "1"}
    assert data["student_budget"]["iterations"] == 1
    assert data["trained"]["stand/k1-3/seed1"] == {"iterations": 1, "env_steps": 32}  # 4 envs x 8 steps
    assert data["training_s"]["stand/k1-3/seed1"] > 0  # read back from the student's variant.json
    table = (out / "table.md").read_text()
    assert "| k1-3_no_consistency | 1 | 1 |" in table and "| chunk:5 | refine |" in table
    assert "k1-3@chunk:3 − k1-3_no_consistency@chunk:3" in table
    assert (out / "chunking_mpkpe.png").read_bytes()[:4] == b"\x89PNG"
    # resumable: a second call trains nothing and reuses the checkpoints
    mtime = (out / "stand" / "k1-3" / "seed0" / "student.pt").stat().st_mtime
    again = run_experiment("chunking", out, ["stand"], scale="smoke", variants=["k1-3"], train_only=True, seeds=[0])
    assert (out / "stand" / "k1-3" / "seed0" / "student.pt").stat().st_mtime == mtime
    assert list(again["trained"]) == ["stand/k1-3/seed0"]
    assert summary["shared_teacher"]


def test_a_student_with_the_same_config_and_teacher_is_reused_across_experiments(tmp_path):
    teacher = tmp_path / "chunking" / "stand" / "teacher" / "teacher.pt"
    run_experiment("chunking", tmp_path / "chunking", ["stand"], scale="smoke", variants=["k1-3"], train_only=True)
    first = tmp_path / "chunking" / "stand" / "k1-3" / "seed0" / "student.pt"
    # masking's "masked" at smoke scale is m <= 3 with consistency: the same config as chunking's k1-3
    got = run_experiment(
        "masking",
        tmp_path / "masking",
        ["stand"],
        scale="smoke",
        variants=["masked", "unmasked"],
        teachers={"stand": str(teacher)},
        train_only=True,
    )
    assert got["trained"]["stand/masked/seed0"] == str(first)
    assert json.loads((first.parent / "variant.json").read_text())["training_s"] > 0
    assert not (tmp_path / "masking" / "stand" / "masked" / "seed0" / "student.pt").exists()
    assert got["trained"]["stand/unmasked/seed0"] != str(first)  # a different config trains its own
    # another teacher: no reuse
    other = run_experiment(
        "masking", tmp_path / "masking2", ["stand"], scale="smoke", variants=["masked"], train_only=True
    )
    assert other["trained"]["stand/masked/seed0"] == str(
        tmp_path / "masking2" / "stand" / "masked" / "seed0" / "student.pt"
    )


def _cell(seeds: dict[str, tuple[float, float]]) -> dict:
    reports = {k: {"mpkpe_mm": m, "mpkpe_mm_ci": ci} for k, (m, ci) in seeds.items()}
    return {"seeds": reports, "overall": next(iter(reports.values()))}


def test_claim_verdicts_by_hand():
    results = {
        "a": {
            "mask": _cell({"0": (10.0, 3.0), "1": (12.0, 4.0)}),
            "clean": _cell({"0": (20.0, 1.0), "1": (20.0, 1.0)}),
        },
        "b": {
            "mask": _cell({"0": (20.0, 4.0), "1": (20.0, 3.0)}),
            "clean": _cell({"0": (17.0, 1.0), "1": (18.0, 1.0)}),
        },
        "c": {"mask": _cell({"0": (14.0, 3.0), "1": (30.0, 3.0)})},
    }
    claims = (
        Claim("a beats b", "", (("a@mask", "b@mask"),)),  # d = -10 (w 5), -8 (w 5): holds
        Claim("b beats a", "", (("b@mask", "a@mask"),)),  # the reverse: does not hold
        Claim("a beats c", "", (("a@mask", "c@mask"),)),  # seed 0: -4 ± 4.24 covers 0: not resolved
        Claim("a costs <= 4 mm clean", "", (("a@clean", "b@clean"),), margin_mm=4.0),  # 3-4 ± 1.41, 2-4: no
        Claim("a costs <= 5 mm clean", "", (("a@clean", "b@clean"),), margin_mm=5.0),  # -2 ± 1.41, -3: holds
        Claim("two pairs", "", (("a@mask", "b@mask"), ("a@mask", "c@mask"))),
        Claim("unmeasured", "", (("a@blackout", "b@blackout"),)),  # skipped
    )
    got = {c["claim"]: c for c in claim_verdicts(claims, results)}
    assert [got[n]["verdict"] for n in ("a beats b", "b beats a", "a beats c", "a costs <= 5 mm clean")] == [
        "holds",
        "does not hold",
        "not resolved",
        "holds",
    ]
    assert got["a costs <= 4 mm clean"]["verdict"] == "not resolved"  # seed 0: 3 - 4 + 1.41 > 0
    assert got["two pairs"]["verdict"] == "partly (1 of 2 comparisons hold)"
    assert "unmeasured" not in got
    d0 = got["a beats b"]["pairs"][0]["per_seed"]["0"]
    assert d0["diff_mm"] == pytest.approx(-10.0) and d0["ci_mm"] == pytest.approx(5.0)


def test_experiment_results_file_renders_into_markdown(tmp_path):
    from robodreamer.evaluation.results_tables import results_from_summary, update_markdown

    summary = {
        "experiment": "masking",
        "paper_ref": "p",
        "description": "d.",
        "scale": "cpu",
        "clips": ["arm_wave"],
        "seeds": [0, 1],
        "protocols": ["mask"],
        "shared_teacher": True,
        "eval": {"num_envs": 64},
        "policies": {"masked": {"params": 2.0e5, "latency_ms_b1": 1.5, "mflops_per_forward": 3.0}},
        "results": {
            "masked": {
                "mask": {
                    "overall": {"success_rate": 0.9, "mpkpe_mm": 20.0, "mpkpe_mm_ci": 1.0, "num_episodes": 128},
                    "seeds": {
                        "0": {"success_rate": 1.0, "mpkpe_mm": 19.0, "mpkpe_mm_ci": 1.2, "num_episodes": 64},
                        "1": {"success_rate": 0.8, "mpkpe_mm": 21.0, "mpkpe_mm_ci": 1.4, "num_episodes": 64},
                    },
                    "per_clip": {},
                }
            }
        },
        "claims": [],
        "trained": {"arm_wave/masked/seed1": {"iterations": 150, "env_steps": 230400}},
        "training_s": {"a": 60.0},
        "evaluation_s": 30.0,
        "wall_clock_s": 90.0,
    }
    res = results_from_summary(summary, commit="abc1234", date="2026-12-24", machine="2-core CPU", command="cmd")
    assert res["kind"] == "experiment" and res["episodes"] == 64 and res["wall_clock_min"] == 1.5
    (tmp_path / "exp_masking.json").write_text(json.dumps(res))
    text = update_markdown("x\n<!-- results: exp_masking -->\nold\n<!-- /results -->\n", tmp_path)
    assert "Commit `abc1234`, 2026-12-24, 2-core CPU; training 1.0 min, evaluation 0.5 min: `cmd`" in text
    assert "| masked | 0 | - | 0.20M | 1.50 | 3.0 | 1.00 / 19.0 ± 1.2 |" in text
    assert "| masked | 1 | 150 | 0.20M | 1.50 | 3.0 | 0.80 / 21.0 ± 1.4 |" in text
    assert "old" not in text


def test_experiment_bad_input(tmp_path):
    with pytest.raises(ValueError, match="unknown experiment"):
        run_experiment("nope", tmp_path, ["stand"], scale="smoke")
    with pytest.raises(ValueError, match="unknown variants"):
        run_experiment("chunking", tmp_path, ["stand"], scale="smoke", variants=["k9"])
    with pytest.raises(ValueError, match="unknown scale"):
        run_experiment("chunking", tmp_path, ["stand"], scale="huge")
    with pytest.raises(ValueError, match="seeds must be distinct"):
        run_experiment("chunking", tmp_path, ["stand"], scale="smoke", seeds=[1, 1])


def test_consistency_experiment_trains_a_teacher_without_the_loss_at_every_scale(tmp_path):
    out = tmp_path / "consistency"
    summary = run_experiment("consistency", out, ["stand"], scale="smoke")
    own = torch.load(out / "stand" / "teacher_no_consistency" / "teacher.pt", weights_only=True)["config"]
    shared = torch.load(out / "stand" / "teacher" / "teacher.pt", weights_only=True)["config"]
    assert own["ppo"]["lambda_cons"] == 0.0 and shared["ppo"]["lambda_cons"] == 1.0
    assert (own["iterations"], own["num_envs"]) == (shared["iterations"], shared["num_envs"])  # the same budget
    student = torch.load(out / "stand" / "no_consistency" / "seed0" / "student.pt", weights_only=True)
    assert student["config"]["lambda_cons"] == 0.0
    identity = json.loads((out / "stand" / "no_consistency" / "seed0" / "variant.json").read_text())
    assert identity["teacher"].endswith("teacher_no_consistency/teacher.pt")  # distilled from its own teacher
    assert set(summary["results"]) == {"consistency", "no_consistency", "teacher", "teacher_no_consistency"}
    assert set(summary["teachers"]) == {"teacher", "teacher_no_consistency"}


def test_every_experiment_has_its_recipe_file():
    from pathlib import Path

    recipes = Path(__file__).resolve().parents[1] / "recipes"
    for name in EXPERIMENTS:
        text = (recipes / f"{name}.py").read_text()
        assert f'run("{name}")' in text, name

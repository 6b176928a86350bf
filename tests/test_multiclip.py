"""One policy for many clips: failure-weighted clip sampling across a library, its metrics,
clip specs reaching the env, and a smoke-sized multi-clip teacher + student run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from robodreamer.envs.mdp.sampling import AdaptiveStartSampler, SamplingConfig


def _sampler(mode="adaptive", weights=(0.5, 0.25, 0.25), **kw) -> AdaptiveStartSampler:
    return AdaptiveStartSampler(
        SamplingConfig(mode=mode, **kw),
        torch.tensor([300, 500, 400]),
        fps=50.0,
        clip_weights=torch.tensor(weights),
        names=("a", "b", "hard"),
    )


def _run(s: AdaptiveStartSampler, steps: int, fail_clip: int | None, fail_frame: int, gen) -> None:
    """Each step: 8 episode starts drawn by the sampler; every start on ``fail_clip`` fails at ``fail_frame``."""
    for _ in range(steps):
        ids = s.sample_clips(8, gen)
        if fail_clip is not None:
            hit = ids[ids == fail_clip]
            s.record_failures(hit, torch.full_like(hit, fail_frame))
        s.update()


def test_failures_on_one_clip_raise_its_sampling_mass_and_its_failed_bin():
    s, gen = _sampler(), torch.Generator().manual_seed(0)
    np.testing.assert_allclose(s.clip_probabilities().numpy(), [0.5, 0.25, 0.25])  # nothing failed yet
    _run(s, 300, fail_clip=2, fail_frame=160, gen=gen)
    rates = s.clip_failure_rates()
    assert rates[0] == 0 and rates[1] == 0 and rates[2] == pytest.approx(1.0, rel=1e-4)  # every start failed
    p = s.clip_probabilities()
    # only 'hard' fails: p = u w + (1 - u) * 1 for it, u w for the others (u = 0.3)
    np.testing.assert_allclose(p.numpy(), [0.3 * 0.5, 0.3 * 0.25, 0.3 * 0.25 + 0.7], rtol=1e-5)
    # the draws follow p
    counts = torch.bincount(s.sample_clips(40000, gen), minlength=3).float() / 40000
    np.testing.assert_allclose(counts.numpy(), p.numpy(), atol=0.01)
    # within the clip, the failed segment (frame 160 of 400: bin 3 of 9) is drawn most
    bins = s.probabilities(2)
    assert int(bins.argmax()) == s.bin_of(torch.tensor([2]), torch.tensor([160])).item() == 3
    assert float(bins[3]) > 0.5
    stats = s.stats()
    assert stats["clip_mass/hard"] == pytest.approx(float(p[2])) and stats["clip_fail_rate/hard"] == pytest.approx(
        1.0, rel=1e-4
    )
    assert stats["clip_mass/a"] == pytest.approx(0.15, rel=1e-5) and stats["clip_fail_rate/a"] == 0.0
    assert 0 < stats["clip_entropy"] < 1 and stats["clip_top1_prob"] == pytest.approx(float(p.max()))


def test_clip_weights_use_failure_rates_not_counts():
    s = _sampler(weights=(0.5, 0.5, 0.0))
    # clip 0 is started 4x as often as clip 1, both fail half of their starts
    s._current_starts[:] = torch.tensor([400.0, 100.0, 0.0])
    s.record_failures(torch.zeros(200, dtype=torch.long), torch.zeros(200, dtype=torch.long))
    s.record_failures(torch.ones(50, dtype=torch.long), torch.zeros(50, dtype=torch.long))
    s.update()
    np.testing.assert_allclose(s.clip_failure_rates()[:2].numpy(), [0.5, 0.5], rtol=1e-5)
    np.testing.assert_allclose(s.clip_probabilities().numpy(), [0.5, 0.5, 0.0], atol=1e-6)  # equally hard: unchanged


def test_non_adaptive_modes_keep_the_library_weights():
    for mode, extra in (("uniform", {}), ("start", {}), ("adaptive", {"clip_adaptive": False})):
        s, gen = _sampler(mode=mode, **extra), torch.Generator().manual_seed(1)
        _run(s, 50, fail_clip=2, fail_frame=10, gen=gen)
        np.testing.assert_allclose(s.clip_probabilities().numpy(), [0.5, 0.25, 0.25])
    with pytest.raises(ValueError, match="clip_uniform_ratio"):
        SamplingConfig(clip_uniform_ratio=1.5)


def test_one_clip_draws_are_unchanged():
    """A one-clip library draws exactly as MotionLibrary.sample_clips did (same RNG stream)."""
    from robodreamer.motion import MotionLibrary

    lib = MotionLibrary(["stand"])
    s = AdaptiveStartSampler.for_library(SamplingConfig(), lib)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(s.sample_clips(16, g1), lib.sample_clips(16, g2))
    assert torch.equal(torch.rand(4, generator=g1), torch.rand(4, generator=g2))
    assert "clip_mass/stand" not in s.stats()


def _floating_stand():
    """'stand' whose reference pelvis rises 0.6 m within the first second: the robot cannot follow."""
    from robodreamer.motion import builtin_clip, clip_from_qpos

    q = builtin_clip("stand").qpos()
    t = np.arange(len(q)) / 50.0
    q[:, 2] += 0.6 * np.clip(t, 0.0, 1.0)
    return clip_from_qpos(q, 50.0, "floating")


def test_env_samples_an_artificially_hard_clip_more():
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.modules.baseline_policies import PDReplayPolicy
    from robodreamer.motion import MotionLibrary

    cfg = G1TrackingConfig(num_envs=8, seed=0)
    cfg.events.push.enabled = False  # easy starts: PD replay keeps standing on 'stand'
    cfg.events.reset_noise.enabled = False
    cfg.events.domain_randomization.enabled = False
    cfg.terminations.end_effector = False
    cfg.sampling.alpha = 0.01
    env = G1TrackingEnv(cfg, MotionLibrary(["stand", _floating_stand()]))
    try:
        assert env.sampler.names == ("stand", "floating")
        env.rollout(100, PDReplayPolicy(), break_when_any_done=False)
        rates = env.sampler.clip_failure_rates()
        p = env.sampler.clip_probabilities()
        assert float(rates[1]) > 0.5 and float(rates[0]) < 0.5 * float(rates[1])
        assert float(p[1]) > 0.65  # from 0.5: the hard clip is drawn more
        stats = env.sampler.stats()
        assert stats["clip_mass/floating"] == pytest.approx(float(p[1]))
    finally:
        env.close()


def test_clip_specs_reach_the_env(tmp_path):
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.motion import builtin_clip, save_motion

    for name in ("squat", "arm_wave"):
        save_motion(builtin_clip(name), tmp_path / "clips" / f"{name}.npz")
    cfg = G1TrackingConfig(num_envs=2, seed=0)
    for spec, names in (
        ("stand,walk", ("stand", "walk")),
        (str(tmp_path / "clips"), ("arm_wave", "squat")),
        (str(tmp_path / "clips" / "*.npz"), ("arm_wave", "squat")),
    ):
        env = G1TrackingEnv(cfg, spec)
        assert env.motion.names == names and env.sampler.names == names
        env.close()


@pytest.mark.slow
def test_multi_clip_teacher_and_student_smoke_run(tmp_path):
    from robodreamer.training.config import preset
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    cfg = preset("teacher", "smoke", clip="stand,arm_wave", d_model=16, iterations=2, wandb="disabled")
    train_teacher(cfg, tmp_path / "t")
    rows = [json.loads(x) for x in (tmp_path / "t" / "metrics.jsonl").read_text().splitlines()]
    masses = [rows[-1][f"sampling/clip_mass/{n}"] for n in ("stand", "arm_wave")]
    assert sum(masses) == pytest.approx(1.0, abs=1e-5) and all(m >= 0.3 * 0.5 - 1e-6 for m in masses)
    assert "sampling/clip_fail_rate/arm_wave" in rows[-1]
    scfg = preset("student", "smoke", clip="stand,arm_wave", iterations=1, wandb="disabled")
    distill_student(scfg, tmp_path / "t" / "teacher.pt", tmp_path / "s")
    srows = [json.loads(x) for x in (tmp_path / "s" / "metrics.jsonl").read_text().splitlines()]
    assert "sampling/clip_mass/stand" in srows[-1]


def test_suite_expands_clip_specs_reports_per_clip_and_pooled(tmp_path):
    from robodreamer.evaluation.protocols import EvalConfig
    from robodreamer.evaluation.suite import PolicyEntry, run_suite, write_report

    cfg = EvalConfig(num_envs=2, episode_s=0.2)
    suite = run_suite([PolicyEntry("pd", "pd_replay")], ["clean"], ["stand,squat", "walk"], cfg, progress=False)
    assert suite["clips"] == ["stand", "squat", "walk"] and suite["clip_sources"]["walk"] == "walk"
    rec = suite["results"]["pd"]["clean"]
    assert set(rec["per_clip"]) == {"stand", "squat", "walk"}
    lengths = [rec["per_clip"][c]["episode_length"] for c in suite["clips"]]
    assert rec["overall"]["episode_length"] == pytest.approx(sum(lengths) / 3)  # pooled over equal episode counts
    md = (write_report(suite, tmp_path, plots=False)["markdown"]).read_text()
    assert "## Clip `squat`" in md
    # dozens of clips: one compact per-clip table instead of a section each
    many = dict(suite, clips=[f"c{i}" for i in range(12)])
    many["results"] = {
        "pd": {"clean": {"overall": rec["overall"], "per_clip": {f"c{i}": rec["per_clip"]["stand"] for i in range(12)}}}
    }
    md = (write_report(many, tmp_path / "many", plots=False)["markdown"]).read_text()
    assert "## Per clip (12 clips)" in md and "## Clip `c3`" not in md
    assert md.count("| pd | clean |") == 1 + 12


def test_cli_rejects_a_bad_clip_spec_at_once(capsys):
    from robodreamer.cli import main

    assert main(["train-teacher", "--preset", "smoke", "--clip", "no_such_clip,stand"]) == 2
    err = capsys.readouterr().err
    assert (
        "no_such_clip" in err and "not a motion file, folder, glob" in err and "\n" == err[-1] and err.count("\n") == 1
    )


def test_clip_spec_labels_and_items(tmp_path):
    from robodreamer.motion.library import clip_spec_label, expand_clip_items

    assert clip_spec_label("stand,walk") == "stand+walk"
    assert clip_spec_label(tmp_path / "data" / "motions.json") == "data"
    assert clip_spec_label("arm_wave") == "arm_wave"
    assert expand_clip_items(["stand", "stand"]) == [("stand", "stand"), ("stand", "stand")]


def test_cpu_multi_preset_trains_on_every_builtin_clip():
    from robodreamer.motion import BUILTIN_CLIPS, MotionLibrary
    from robodreamer.training.config import preset

    t, s = preset("teacher", "cpu-multi"), preset("student", "cpu-multi")
    assert t.clip == s.clip and MotionLibrary(t.clip).names == tuple(BUILTIN_CLIPS)
    cpu = preset("teacher", "cpu")
    assert (t.history, t.d_model, t.ppo, t.easy_fraction) == (cpu.history, cpu.d_model, cpu.ppo, cpu.easy_fraction)
    # of the 2-hour main job: the two students train side by side; evaluation takes the rest
    assert t.max_minutes + s.max_minutes == 112.0
    # both stages end training episodes that drift > 0.5 m from the clip; the single-clip preset does not
    assert t.anchor_xy_termination == s.anchor_xy_termination == 0.5 and cpu.anchor_xy_termination is None
    # the wall clock is the budget: at even 0.1 s an iteration the cap would not end either stage early
    assert t.iterations * 0.1 > 60 * t.max_minutes and s.iterations * 0.1 > 60 * s.max_minutes
    student_cpu = preset("student", "cpu")
    assert (s.history, s.minibatches, s.lr_final, s.policy_average) == (
        student_cpu.history,
        student_cpu.minibatches,
        student_cpu.lr_final,
        student_cpu.policy_average,
    )


@pytest.mark.parametrize("mode", ["adaptive", "uniform"])
def test_first_frame_prob_starts_that_share_on_the_first_frame(mode):
    """``first_frame_prob=0.2``: 20 % of the starts (within 0.01 over 40 000 draws) are frame 0,
    the rest as the sampler draws them (the same frames where the extra draw says no); 0 adds no
    draw, so the random stream is the sampler's alone."""
    clips = torch.tensor([0, 1, 2] * 13_334)[:40_000]
    plain, extra = _sampler(mode), _sampler(mode, first_frame_prob=0.2)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a, b = plain.sample(clips, g1), extra.sample(clips, g2)
    at_zero = b == 0
    assert abs(float(at_zero.float().mean()) - 0.2) < 0.01
    assert torch.equal(b[~at_zero], a[~at_zero])  # the other starts are the sampler's own
    assert float((a == 0).float().mean()) < 0.01  # the sampler alone rarely starts there
    g3, g4 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    _sampler(mode, first_frame_prob=0.0).sample(clips, g3)
    plain.sample(clips, g4)
    assert torch.equal(torch.rand(3, generator=g3), torch.rand(3, generator=g4))
    with pytest.raises(ValueError, match="first_frame_prob must be in"):
        SamplingConfig(first_frame_prob=1.5)

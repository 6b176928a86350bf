"""Policy size / FLOPs / CPU latency / throughput / training-step benchmark, all in one run.

For every backbone at teacher size (440-d tokens, d_model 256) and student size (154-d
tokens, d_model 128) the full :class:`~robodreamer.modules.policy.TemporalPolicy`
(normalisation, masking, token projection, backbone, both heads) is measured:

* ``params``: all policy parameters (``backbone_params``: the backbone alone);
* ``flops``: analytic FLOPs of one window forward = 2 x MACs (MACs: matmuls, convs,
  attention products, the SSM recurrence at 3 MACs per (channel, state) and token;
  elementwise nonlinearities, norms and softmax are not counted);
* ``latency_b1_ms``: one window, batch 1, ``torch.set_num_threads(1)``, inference mode;
* ``throughput_b256``: windows/s at batch 256 with all threads, inference mode;
* ``fwd_bwd_s``: forward + backward of an MSE loss on all action and Psi outputs for a
  PPO minibatch (default 4096 windows, processed as micro-batches of 512 with gradient
  accumulation for every model alike; ``quick`` uses 64), all threads, seconds.

Plus the PPO update at the CPU preset's sizes (``kind`` "update": its Mamba teacher, the MLP
control and the paper-size teacher on the preset's minibatch, seconds per minibatch and per
iteration, and the ratio to the MLP control), the recurrent Mamba step (one new token with carried conv + SSM state; FLOPs per
step) and the pure-PyTorch fallback scan of the Mamba policies, and a reference
``gru256_ref`` (student tokens, GRU hidden 256, 1 layer: the reference of docs/experiment_log.md, "2026-12-13, commit 03d1dd5").
Timings are medians of repeats (``*_min`` fields: the fastest repeat); the machine's
``/proc/loadavg`` is recorded at the start and end. Then the target checks are printed; the
two relative targets (student batch-256 throughput vs ``gru256_ref``, teacher fwd+bwd vs
``gru_teacher``) are re-measured with the two models interleaved round by round, so a load
change on this shared machine hits both alike (the table-only ratio is printed beside it).

Returned / written records: a list of dicts; model and step records have ``kind`` "model"
or "step" and the keys ``name, role, backbone, params, backbone_params, flops,
latency_b1_ms, throughput_b256, fwd_bwd_s, fwd_bwd_batch``; target checks have ``kind``
"target" (``name, passed, value, threshold, ratio``); one ``kind`` "meta" record holds the
environment (loadavg, threads, torch version, native kernel status).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time

import torch

from robodreamer.benchmarks import loadavg
from robodreamer.modules.backbones import param_count
from robodreamer.modules.mamba import native_status
from robodreamer.modules.policy import TemporalPolicy
from robodreamer.utils.threads import torch_threads

__all__ = ["run", "ROLES", "BACKBONE_NAMES"]

ROLES = {"teacher": {"obs_dim": 440}, "student": {"obs_dim": 154}}
BACKBONE_NAMES = ("mamba", "mlp", "transformer", "gru", "lstm")
WINDOW = 35
ACTION_DIM = 29
PRED_DIM = 154


def _time(fn, min_time: float, repeats: int, warmup: int = 2) -> tuple[float, float]:
    """(median, min) seconds per call over ``repeats`` repeats of >= min_time each."""
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-7)
    n = max(1, int(min_time / one))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t) / n)
    return statistics.median(times), min(times)


def _inputs(batch: int, obs_dim: int, masked: bool, gen: torch.Generator):
    w = torch.randn(batch, WINDOW, obs_dim, generator=gen)
    valid = torch.ones(batch, WINDOW, dtype=torch.bool)
    valid[: batch // 4, :5] = False  # some windows start mid-episode
    mask = torch.zeros(batch, WINDOW, dtype=torch.bool)
    if masked:
        mask[:, -3:] = True
    return w, valid, mask


def policy_macs(policy: TemporalPolicy, L: int = WINDOW) -> int:
    """Analytic MACs of one window forward of the whole policy."""
    F_ = policy.backbone.out_dim
    heads = F_ * policy.action_dim + _head_macs(policy.obs_head)
    return policy.backbone.macs(L) + L * (policy.obs_dim * policy.d_model + heads)


def _head_macs(m: torch.nn.Module) -> int:
    return sum(x.in_features * x.out_features for x in m.modules() if isinstance(x, torch.nn.Linear))


def step_macs(policy: TemporalPolicy) -> int:
    return policy_macs(policy, L=1)


def _fwd_bwd(policy: TemporalPolicy, batch: int, micro: int, obs_dim: int, gen: torch.Generator):
    w, valid, mask = _inputs(batch, obs_dim, policy.role == "student", gen)
    ta = torch.randn(batch, WINDOW, ACTION_DIM, generator=gen)
    tp = torch.randn(batch, WINDOW, PRED_DIM, generator=gen)
    params = [p for p in policy.parameters() if p.requires_grad]

    def fn():
        for p in params:
            p.grad = None
        for i in range(0, batch, micro):
            sl = slice(i, i + micro)
            a, o = policy(w[sl], valid[sl], mask[sl])
            frac = a.shape[0] / batch
            loss = ((a - ta[sl]).square().mean() + (o - tp[sl]).square().mean()) * frac
            loss.backward()

    return fn


def _measure_model(name, policy, role, obs_dim, cfg, gen, fwd_bwd=True, fwd_bwd_batch=None):
    rec = {
        "kind": "model",
        "name": name,
        "role": role,
        "backbone": policy.backbone_name,
        "params": param_count(policy),
        "backbone_params": param_count(policy.backbone),
        "flops": 2 * policy_macs(policy),
        "window": WINDOW,
    }
    policy.eval()
    w1, v1, m1 = _inputs(1, obs_dim, role == "student", gen)
    v1[:] = True
    with torch.inference_mode(), torch_threads(1):
        med, mn = _time(lambda: policy(w1, v1, m1), cfg["min_time"], cfg["repeats"])
    rec["latency_b1_ms"], rec["latency_b1_min_ms"] = med * 1e3, mn * 1e3
    wb, vb, mb = _inputs(256, obs_dim, role == "student", gen)
    with torch.inference_mode(), torch_threads(cfg["threads"]):
        med, mn = _time(lambda: policy(wb, vb, mb), cfg["min_time"], cfg["repeats"], warmup=1)
    rec["throughput_b256"], rec["throughput_b256_max"] = 256 / med, 256 / mn
    rec["fwd_bwd_s"] = rec["fwd_bwd_min_s"] = None
    rec["fwd_bwd_batch"] = None
    if fwd_bwd:
        B = fwd_bwd_batch or cfg["fwd_bwd_batch"]
        policy.train()
        fn = _fwd_bwd(policy, B, min(cfg["micro_batch"], B), obs_dim, gen)
        with torch_threads(cfg["threads"]):
            med, mn = _time(fn, 0.0, cfg["fwd_bwd_repeats"], warmup=1)
        rec["fwd_bwd_s"], rec["fwd_bwd_min_s"], rec["fwd_bwd_batch"] = med, mn, B
        policy.eval()
    return rec


def _measure_update(name, policy, window: int, batch: int, updates: int, cfg, gen) -> dict:
    """One PPO-style minibatch step (forward on ``batch`` windows of ``window`` tokens, an MSE
    loss on the last action and on every Psi output, backward, Adam) at all threads; the
    record's ``update_s_per_iteration`` is ``updates`` (epochs x minibatches) such steps."""
    obs_dim = policy.obs_dim
    w = torch.randn(batch, window, obs_dim, generator=gen)
    valid = torch.ones(batch, window, dtype=torch.bool)
    ta = torch.randn(batch, ACTION_DIM, generator=gen)
    tp = torch.randn(batch, window, PRED_DIM, generator=gen)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-5)
    policy.train()

    def fn():
        a, o = policy(w, valid)
        loss = (a[:, -1] - ta).square().mean() + (o - tp).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    with torch_threads(cfg["threads"]):
        med, mn = _time(fn, cfg["min_time"], cfg["repeats"], warmup=2)
    policy.eval()
    return {
        "kind": "update",
        "name": name,
        "role": policy.role,
        "backbone": policy.backbone_name,
        "params": param_count(policy),
        "window": window,
        "minibatch": batch,
        "minibatch_s": med,
        "minibatch_min_s": mn,
        "updates_per_iteration": updates,
        "update_s_per_iteration": med * updates,
    }


def measure_training_updates(cfg, gen, verbose: bool = True) -> list[dict]:
    """The PPO update at the sizes the CPU preset trains with: its Mamba teacher, the MLP
    control (history 1) and the paper-size teacher (d_model 256, 35 tokens), each on the
    preset's minibatch (num_envs x steps_per_env / minibatches windows) and its
    epochs x minibatches steps per iteration."""
    from robodreamer.training.config import preset
    from robodreamer.training.policies import make_teacher_policy

    tc = preset("teacher", "cpu")
    batch = tc.num_envs * tc.steps_per_env // tc.ppo.minibatches
    updates = tc.ppo.epochs * tc.ppo.minibatches
    models = (
        (f"cpu_teacher_{tc.backbone}_d{tc.d_model}_h{tc.history}", make_teacher_policy(tc), tc.history),
        (
            "cpu_teacher_mlp_h1",
            make_teacher_policy(preset("teacher", "cpu", backbone="mlp", history=1, d_model=None)),
            1,
        ),
        ("paper_teacher_mamba_d256_h35", make_teacher_policy(preset("teacher", "paper")), 35),
    )
    out = []
    for name, pol, window in models:
        rec = _measure_update(name, pol, window, batch, updates, cfg, gen)
        out.append(rec)
        if verbose:
            print(
                f"  {name}: minibatch of {batch} windows {1e3 * rec['minibatch_s']:.1f} ms, "
                f"{updates} per iteration = {rec['update_s_per_iteration']:.2f} s",
                flush=True,
            )
    mlp = out[1]["minibatch_s"]
    for rec in out:
        rec["ratio_to_mlp"] = rec["minibatch_s"] / mlp
    if verbose:
        print(
            "  update cost relative to the MLP control (same run): "
            + ", ".join(f"{r['name']} {r['ratio_to_mlp']:.2f}x" for r in out),
            flush=True,
        )
    return out


def _measure_step(name, policy, role, obs_dim, cfg, gen):
    rec = {
        "kind": "step",
        "name": name,
        "role": role,
        "backbone": policy.backbone_name,
        "params": param_count(policy),
        "backbone_params": param_count(policy.backbone),
        "flops": 2 * step_macs(policy),
        "window": 1,
        "fwd_bwd_s": None,
        "fwd_bwd_min_s": None,
        "fwd_bwd_batch": None,
    }
    policy.eval()
    with torch.inference_mode():
        for B, threads in ((1, 1), (256, cfg["threads"])):
            obs = torch.randn(B, obs_dim, generator=gen)
            state = policy.init_state(B)
            with torch_threads(threads):
                med, mn = _time(lambda obs=obs, state=state: policy.step(obs, state), cfg["min_time"], cfg["repeats"])
            if B == 1:
                rec["latency_b1_ms"], rec["latency_b1_min_ms"] = med * 1e3, mn * 1e3
            else:
                rec["throughput_b256"], rec["throughput_b256_max"] = 256 / med, 256 / mn
    return rec


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _print_table(records):
    hdr = (
        f"{'name':<28} {'params':>9} {'bb params':>9} {'GFLOP':>7} {'b1 ms':>7} {'b1 min':>7} "
        f"{'win/s b256':>10} {'fwd+bwd s':>9} {'(batch)':>7}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in records:
        if r["kind"] not in ("model", "step"):
            continue
        print(
            f"{r['name']:<28} {r['params'] / 1e6:>8.3f}M {r['backbone_params'] / 1e6:>8.3f}M "
            f"{r['flops'] / 1e9:>7.4f} {_fmt(r['latency_b1_ms'], '7.3f')} {_fmt(r['latency_b1_min_ms'], '7.3f')} "
            f"{_fmt(r['throughput_b256'], '10.0f')} {_fmt(r['fwd_bwd_s'], '9.3f')} "
            f"{_fmt(r['fwd_bwd_batch'], '7d')}"
        )


def _paired(fa, fb, rounds: int, min_time: float = 0.0):
    """Alternate a and b ``rounds`` times (so load changes hit both alike); -> (median a,
    median b, median of the per-round ratios a/b), seconds per call."""
    n = 1
    if min_time > 0:
        fa(), fb()
        t = time.perf_counter()
        fa()
        n = max(1, int(min_time / max(time.perf_counter() - t, 1e-7)))
    ta, tb = [], []
    for _ in range(rounds):
        for f, acc in ((fa, ta), (fb, tb)):
            t = time.perf_counter()
            for _ in range(n):
                f()
            acc.append((time.perf_counter() - t) / n)
    return statistics.median(ta), statistics.median(tb), statistics.median(a / b for a, b in zip(ta, tb))


def _targets(by_name, paired):
    out = []

    def add(name, value, threshold, passed, ratio, note, **extra):
        out.append(
            {
                "kind": "target",
                "name": name,
                "value": value,
                "threshold": threshold,
                "passed": bool(passed),
                "ratio": ratio,
                "note": note,
                **extra,
            }
        )

    s = by_name.get("mamba_student")
    if s:
        v = s["latency_b1_ms"]
        add("student window batch-1 latency <= 1.0 ms", v, 1.0, v <= 1.0, v / 1.0, "ms, 1 thread, whole policy")
    ref = by_name.get("gru256_ref")
    if s and ref:
        v, thr = s["throughput_b256"], ref["throughput_b256"]
        pr = paired.get("b256")
        if pr:  # decided on the interleaved measurement
            ratio = 1.0 / pr[2]
            add(
                "student batch-256 throughput >= same-run GRU-256 1-layer",
                256 / pr[0],
                256 / pr[1],
                ratio >= 1.0,
                ratio,
                "windows/s, interleaved rounds; ratio = mamba / gru256_ref",
                table_ratio=v / thr,
            )
        else:
            add(
                "student batch-256 throughput >= same-run GRU-256 1-layer",
                v,
                thr,
                v >= thr,
                v / thr,
                "windows/s; ratio = mamba / gru256_ref",
            )
    t, g = by_name.get("mamba_teacher"), by_name.get("gru_teacher")
    if t and g and t["fwd_bwd_s"] is not None and g["fwd_bwd_s"] is not None:
        pr = paired.get("fwd_bwd")
        name = f"teacher fwd+bwd (batch {t['fwd_bwd_batch']}) <= 2x same-run equal-param GRU"
        if pr:
            add(
                name,
                pr[0],
                2 * pr[1],
                pr[2] <= 2.0,
                pr[2],
                "s, interleaved rounds; ratio = mamba / gru_teacher",
                table_ratio=t["fwd_bwd_s"] / g["fwd_bwd_s"],
            )
        else:
            v, thr = t["fwd_bwd_s"], 2 * g["fwd_bwd_s"]
            add(name, v, thr, v <= thr, v / g["fwd_bwd_s"], "s; ratio = mamba / gru_teacher")
    st = by_name.get("mamba_student_step")
    if st:
        v = st["latency_b1_ms"]
        add("recurrent step (student) batch-1 <= 0.3 ms", v, 0.3, v <= 0.3, v / 0.3, "ms, 1 thread, whole policy")
    tt = by_name.get("mamba_teacher_step")
    if tt:
        v = tt["latency_b1_ms"]
        add("recurrent step (teacher) batch-1 <= 0.3 ms", v, 0.3, v <= 0.3, v / 0.3, "ms, 1 thread, whole policy")
    return out


def run(
    json_path: str | None = None,
    quick: bool = False,
    fwd_bwd_batch: int = 4096,
    micro_batch: int = 512,
    include_fallback: bool = True,
    backbones=BACKBONE_NAMES,
    roles=("teacher", "student"),
    seed: int = 0,
    verbose: bool = True,
    paired_rounds: int = 3,
) -> list[dict]:
    """Run the benchmark; print the table and the target checks; optionally write JSON."""
    cfg = {
        "threads": torch.get_num_threads(),
        "min_time": 0.05 if quick else 0.25,
        "repeats": 3 if quick else 5,
        "fwd_bwd_batch": 64 if quick else fwd_bwd_batch,
        "micro_batch": micro_batch,
        "fwd_bwd_repeats": 1 if quick else 3,
    }
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    meta = {
        "kind": "meta",
        "name": "meta",
        "loadavg_start": loadavg(None),
        "threads": cfg["threads"],
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "native_kernel": native_status(),
        "quick": quick,
        "cpu_count": os.cpu_count(),
        **cfg,
    }
    if verbose:
        print(
            f"policy benchmark: loadavg {meta['loadavg_start']} | threads {cfg['threads']} | native kernel: "
            f"{meta['native_kernel']} | quick={quick}",
            flush=True,
        )
    records: list[dict] = []
    keep: dict[str, TemporalPolicy] = {}
    for role in roles:
        obs_dim = ROLES[role]["obs_dim"]
        for bb in backbones:
            pol = TemporalPolicy(obs_dim, ACTION_DIM, backbone=bb, role=role, window=WINDOW)
            rec = _measure_model(f"{bb}_{role}", pol, role, obs_dim, cfg, gen)
            records.append(rec)
            if (bb, role) in (("mamba", "student"), ("mamba", "teacher"), ("gru", "teacher")):
                keep[rec["name"]] = pol
            if verbose:
                print(
                    f"  {rec['name']}: b1 {rec['latency_b1_ms']:.3f} ms, {rec['throughput_b256']:.0f} win/s, "
                    f"fwd+bwd {_fmt(rec['fwd_bwd_s'], '.3f')} s",
                    flush=True,
                )
            if bb == "mamba":
                srec = _measure_step(f"mamba_{role}_step", pol, role, obs_dim, cfg, gen)
                records.append(srec)
                if include_fallback:
                    pol.backbone.scan = "torch"
                    frec = _measure_model(
                        f"mamba_{role}_torchscan",
                        pol,
                        role,
                        obs_dim,
                        cfg,
                        gen,
                        fwd_bwd=not quick,
                        fwd_bwd_batch=min(512, cfg["fwd_bwd_batch"]),
                    )
                    frec["note"] = "pure-PyTorch fallback scan (no native kernel); fwd+bwd at batch 512"
                    records.append(frec)
                    pol.backbone.scan = "fast"
        if role == "student":
            ref = TemporalPolicy(
                obs_dim, ACTION_DIM, backbone="gru", role=role, window=WINDOW, backbone_kwargs={"hidden_size": 256}
            )
            rec = _measure_model("gru256_ref", ref, role, obs_dim, cfg, gen)
            rec["note"] = (
                "GRU-256 1-layer, the baseline of 2026-12-13 (commit 03d1dd5), as a full policy on student tokens"
            )
            records.append(rec)
            keep["gru256_ref"] = ref
    if "teacher" in roles:
        records += measure_training_updates(cfg, gen, verbose)
    # target comparisons again, interleaving the two models round by round (load-robust)
    paired = {}
    if paired_rounds and "mamba_student" in keep and "gru256_ref" in keep:
        wb, vb, mb = _inputs(256, ROLES["student"]["obs_dim"], True, gen)
        a, b = keep["mamba_student"].eval(), keep["gru256_ref"].eval()
        with torch.inference_mode(), torch_threads(cfg["threads"]):
            paired["b256"] = _paired(
                lambda: a(wb, vb, mb), lambda: b(wb, vb, mb), 2 * paired_rounds + 1, cfg["min_time"]
            )
    if paired_rounds and not quick and "mamba_teacher" in keep and "gru_teacher" in keep:
        od = ROLES["teacher"]["obs_dim"]
        fa = _fwd_bwd(keep["mamba_teacher"].train(), cfg["fwd_bwd_batch"], cfg["micro_batch"], od, gen)
        fb = _fwd_bwd(keep["gru_teacher"].train(), cfg["fwd_bwd_batch"], cfg["micro_batch"], od, gen)
        with torch_threads(cfg["threads"]):
            paired["fwd_bwd"] = _paired(fa, fb, paired_rounds)
    by_name = {r["name"]: r for r in records}
    targets = _targets(by_name, paired)
    meta["loadavg_end"] = loadavg(None)
    if verbose:
        print()
        _print_table(records)
        print(f"\nloadavg start: {meta['loadavg_start']} | end: {meta['loadavg_end']}")
        print("FLOPs = 2 x MACs (analytic, per window; per step for *_step).")
        print("\ntarget checks (same run):")
        for t in targets:
            extra = f"; table-only ratio {t['table_ratio']:.3f}" if "table_ratio" in t else ""
            print(
                f"  [{'PASS' if t['passed'] else 'FAIL'}] {t['name']}: {t['value']:.4g} vs {t['threshold']:.4g} "
                f"(ratio {t['ratio']:.3f}; {t['note']}{extra})"
            )
    out = records + targets + [meta]
    if json_path:
        d = os.path.dirname(os.path.abspath(json_path))
        os.makedirs(d, exist_ok=True)
        with open(json_path, "w") as f:
            json.dump(out, f, indent=1, default=lambda o: None if isinstance(o, float) and math.isnan(o) else str(o))
    return out


if __name__ == "__main__":  # python -m robodreamer.benchmarks.policy_bench [--quick] [--json PATH]
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    run(a.json, quick=a.quick)

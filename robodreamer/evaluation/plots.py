"""Headless matplotlib figures of evaluation results (``Agg`` backend: no display needed).

- :func:`plot_event`: tracking error over time around an abrupt masking event, several
  policies on one figure (the paper's "locomotion stability" figure);
- :func:`plot_chunk_curve`: error vs. chunk size K per policy;
- :func:`plot_protocol_bars`: bar chart of one metric per policy (e.g. per backbone) and
  protocol, with the 95 % CIs as error bars.
"""

from __future__ import annotations

import math
from pathlib import Path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


METRIC_LABEL = {
    "mpkpe_mm": "E_mpkpe (mm)",
    "mpjpe": "E_mpjpe (rad×1000)",
    "vel": "E_vel (m/s)",
    "yaw_vel": "E_yaw-vel (rad/s)",
    "episode_length": "episode length (steps)",
    "success_rate": "success rate",
    "smoothness": "action smoothness",
}


def plot_event(event: dict, path: str | Path, scale: float = 1000.0, unit: str = "mm") -> Path:
    """``event`` from :func:`~robodreamer.evaluation.suite.masking_event_traces`."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    dt, s, m = event["dt"], event["start"], event["length"]
    for i, (name, tr) in enumerate(event["traces"].items()):
        color = f"C{i}"
        for label, style in (("clean", ":"), ("event", "-")):
            # drawn while at least half of the episodes are alive (later means are survivor-biased)
            half = 0.5 * event.get("num_episodes", 1)
            v = [
                x if n >= half else float("nan")
                for x, n in zip(tr[label], tr.get(label + "_alive", [half] * len(tr[label])))
            ]
            ax.plot(
                [t * dt for t in range(len(v))],
                [x * scale for x in v],
                style,
                color=color,
                label=f"{name} ({'blackout' if label == 'event' else 'clean'})",
            )
    ax.axvspan(s * dt, (s + m) * dt, color="0.85", zorder=0, label=f"blackout ({m} steps)")
    ax.set_xlabel("time in episode (s)")
    ax.set_ylabel(f"{event['metric']} ({unit})")
    ax.set_title(
        f"Tracking error around a {m * dt * 1000:.0f} ms observation blackout ({event['clip']})\n"
        "mean over the episodes alive, drawn while >= half of them are",
        fontsize=9,
    )
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def chunk_series(results: dict, metric: str = "mpkpe_mm") -> dict[str, list[tuple[int, float, float]]]:
    """{policy: [(K, mean, ci), ...]} from a suite's results (protocols ``chunk:K``)."""
    out = {}
    for name, by_proto in results.items():
        pts = sorted(
            (int(p.split(":")[1]), r["overall"][metric], r["overall"].get(metric + "_ci", 0.0))
            for p, r in by_proto.items()
            if p.startswith("chunk:")
        )
        if pts:
            out[name] = pts
    return out


def plot_chunk_curve(results: dict, path: str | Path, metric: str = "mpkpe_mm") -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, pts in chunk_series(results, metric).items():
        ks, mu, ci = zip(*pts)
        ax.errorbar(ks, mu, yerr=ci, marker="o", capsize=3, label=name)
    ax.set_xlabel("chunk size K (actions per forward pass)")
    ax.set_ylabel(METRIC_LABEL.get(metric, metric))
    ax.set_title("Explicit action chunking")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_protocol_bars(
    results: dict,
    path: str | Path,
    metric: str = "mpkpe_mm",
    protocols=None,
    title: str = "Tracking error per policy and protocol",
) -> Path:
    """Grouped bars: x = policy (e.g. backbone), one bar per protocol, CI error bars."""
    plt = _plt()
    names = list(results)
    protocols = protocols or [p for p in next(iter(results.values())) if not p.startswith("chunk:")]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(names) * max(1, len(protocols)) / 2), 3.8))
    width = 0.8 / max(1, len(protocols))
    for j, proto in enumerate(protocols):
        xs, ys, es = [], [], []
        for i, name in enumerate(names):
            rec = results[name].get(proto)
            if rec is None or math.isnan(rec["overall"].get(metric, float("nan"))):
                continue
            xs.append(i + (j - (len(protocols) - 1) / 2) * width)
            ys.append(rec["overall"][metric])
            es.append(rec["overall"].get(metric + "_ci", 0.0))
        ax.bar(xs, ys, width, yerr=es, capsize=2, label=proto)
    ax.set_xticks(range(len(names)), names, rotation=20, fontsize=8)
    ax.set_ylabel(METRIC_LABEL.get(metric, metric))
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def suite_plots(suite: dict, out_dir: str | Path) -> dict[str, Path]:
    """The figures a suite's data supports: bars per protocol, chunk curve, event figure.
    Empty when matplotlib is not installed."""
    try:
        _plt()
    except ImportError:
        return {}
    out = Path(out_dir)
    figs = {}
    res = suite["results"]
    if any(not p.startswith("chunk:") for p in suite["protocols"]):
        figs["protocols"] = plot_protocol_bars(res, out / "protocols_mpkpe.png")
    if chunk_series(res):
        figs["chunking"] = plot_chunk_curve(res, out / "chunking_mpkpe.png")
    if suite.get("event"):
        figs["event"] = plot_event(suite["event"], out / "masking_event.png")
    return figs

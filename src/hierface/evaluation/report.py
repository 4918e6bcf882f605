"""Writing an evaluation: ``metrics.json``, per-observation CSV, plots, a Markdown table."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from hierface.evaluation.speech_eval import METRICS, EvaluationResult, NodeGeometry
from hierface.io.files import atomic_path, write_json

THESIS = {"rms_luminance": "32.5 ± 10.2", "rms_shape_px": "1.9 ± 0.7"}


def write_evaluation(result: EvaluationResult, out_dir: str | os.PathLike, *, geom: NodeGeometry | None = None,
                     extra: dict | None = None) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    doc = {**summary, "settings": result.settings, "timings_s": {k: round(v, 1) for k, v in result.timings.items()}}
    if extra:
        doc.update(extra)
    write_json(out / "metrics.json", doc)
    with atomic_path(out / "per_observation.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "observation", *METRICS])
        for method, rows in result.per_observation.items():
            for r in rows:
                w.writerow([method, r["observation"], *[f"{r[k]:.6g}" for k in METRICS]])
    (out / "report.md").write_text(markdown_table(summary) + "\n", encoding="utf-8")
    if geom is not None and result.tracks:
        plot_trajectories(result, geom, out / "trajectories.png")
        plot_rms_per_frame(result, geom, out / "rms_per_frame.png")
    return doc


MAIN_COLUMNS = ("rms_luminance", "rms_shape_px", "lmd_px", "rms_c", "mouth_open_corr", "av_offset_frames",
                "opening_amplitude_ratio", "silence_opening_px")
RATIO_COLUMNS = ("rms_luminance", "rms_shape_px", "lmd_px", "rms_c")
MODE_COLUMNS = ("mode1_corr", "mode2_corr", "mode3_corr", "mode4_corr", "mode5_corr")


def _cell(m: dict, col: str) -> str:
    v = m.get(col, {"mean": float("nan"), "std": float("nan")})
    return "-" if not np.isfinite(v["mean"]) else f"{v['mean']:.3g} ± {v['std']:.2g}"


def markdown_table(summary: dict) -> str:
    """The evaluation as Markdown: errors and measures per method, the same as ratios to ``mean_mouth``
    (when it was run), and the correlation of the first five modes."""
    cols = MAIN_COLUMNS
    lines = ["| method | n | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for method, m in summary.items():
        lines.append(f"| {method} | {m['n_observations']} | " + " | ".join(_cell(m, c) for c in cols) + " |")
    lines.append(f"| thesis (Model 2 mouth HMCM) | | {THESIS['rms_luminance']} | {THESIS['rms_shape_px']} |"
                 + " |" * (len(cols) - 2))
    base = summary.get("mean_mouth")
    if base is not None:
        lines += ["", "Errors as a ratio to `mean_mouth` of the same run (below 1 = better than a mouth that never "
                  "moves):", "", "| method | " + " | ".join(RATIO_COLUMNS) + " |", "|---|" + "---|" * len(RATIO_COLUMNS)]
        for method, m in summary.items():
            cells = []
            for c in RATIO_COLUMNS:
                num, den = m.get(c, {}).get("mean", float("nan")), base.get(c, {}).get("mean", float("nan"))
                cells.append(f"{num / den:.3f}" if np.isfinite(num) and np.isfinite(den) and den > 0 else "-")
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines += ["", "Correlation of each of the first five modes of `c` with the truth:", "",
              "| method | " + " | ".join(MODE_COLUMNS) + " |", "|---|" + "---|" * len(MODE_COLUMNS)]
    for method, m in summary.items():
        lines.append(f"| {method} | " + " | ".join(_cell(m, c) for c in MODE_COLUMNS) + " |")
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(result: EvaluationResult, geom: NodeGeometry, path: Path, *,
                      methods=("select", "regress", "hmcm", "sam")) -> None:
    """Ground truth vs synthetic first modes (c1, b_l1, b_x1) for a few observations (cf. Figs. 11.6-11.8)."""
    plt = _plt()
    names = list(result.tracks)[:3]
    fig, axes = plt.subplots(len(names), 3, figsize=(13, 2.8 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        tr = result.tracks[name]
        decoded = {k: geom.decode(v) for k, v in tr.items() if k == "truth" or k in methods}
        for col, key in enumerate(("c", "b_l", "b_x")):
            ax = axes[r, col]
            ax.plot(decoded["truth"][key][:, 0], color="red", lw=2, label="ground truth")
            for m, colour in zip(methods, ("tab:blue", "tab:orange", "tab:green", "tab:purple")):
                if m in decoded:
                    ax.plot(decoded[m][key][:, 0], color=colour, lw=1.2, label=m)
            ax.set_title(f"{name}: {key}[1]", fontsize=9)
            ax.set_xlabel("frame (25 fps)")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def plot_rms_per_frame(result: EvaluationResult, geom: NodeGeometry, path: Path, *, method: str | None = None) -> None:
    """Luminance and shape RMS per frame for the kept observations (cf. Fig. 11.6)."""
    from hierface.evaluation.metrics import rms_per_frame

    plt = _plt()
    if method is None:  # the first method that was kept, the default one first
        kept = {m for tr in result.tracks.values() for m in tr}
        method = next((m for m in ("select", "regress", "hmcm", "sam") if m in kept), "hmcm")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 3.2))
    for name, tr in list(result.tracks.items())[:3]:
        if method not in tr:
            continue
        t, p = geom.decode(tr["truth"]), geom.decode(tr[method])
        a1.plot(rms_per_frame(p["luminance"], t["luminance"]), label=name)
        a2.plot(np.sqrt(((p["shape"] - t["shape"]) ** 2).sum(-1).mean(-1)), label=name)
    a1.set_title(f"{method}: luminance RMS per frame (0-255)")
    a2.set_title(f"{method}: shape RMS per frame (px)")
    for a in (a1, a2):
        a.set_xlabel("frame (25 fps)")
        a.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def dumps(summary: dict) -> str:
    return json.dumps(summary, indent=2)

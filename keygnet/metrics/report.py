"""Writing an evaluation: scores.json, a markdown table per object, and recall-vs-threshold curves (PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..fileio import atomic_path, write_json
from ..plots import pyplot, save_figure
from .auc import recall_curve


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100.0 * float(v):.1f}"


def markdown_table(scores: dict[str, Any]) -> str:
    """Markdown: the dataset summary and one row per object (BOP ARs and ADD(S) figures, in %)."""
    add = scores.get("add_s")
    lines = [f"# Pose evaluation: {scores.get('dataset', '?')} / {scores.get('split', '?')}", ""]
    lines.append(f"- estimates: {scores.get('n_estimates', 0)} read, {scores.get('n_estimates_evaluated', 0)} evaluated; "
                 f"targets: {scores.get('n_targets', 0)}")
    lines.append(f"- {scores.get('ar_label', 'AR (BOP 19)')} {_pct(scores.get('ar'))}: AR_VSD {_pct(scores.get('ar_vsd'))}, "
                 f"AR_MSSD {_pct(scores.get('ar_mssd'))}, AR_MSPD {_pct(scores.get('ar_mspd'))}")
    if add:
        lines.append(f"- ADD(S) < 0.1 d {_pct(add['recall_0.1d'])} (mean over objects "
                     f"{_pct(add['recall_0.1d_mean_over_objects'])}); ADD(S) AUC {_pct(add['add_s_auc']['mean_over_objects'])}, "
                     f"ADD-S AUC {_pct(add['adi_auc']['mean_over_objects'])} (mean over objects; max "
                     f"{add['auc_max_mm']:g} mm); ADI for objects {add['symmetric_ids_recall']} (0.1 d), "
                     f"{add['symmetric_ids_auc']} (AUC)")
    lines.append("")
    head = ["object", "targets", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"]
    if add:
        head += ["ADD(S)<0.1d", "ADD(S) AUC", "ADD-S AUC"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for obj, v in scores.get("per_object", {}).items():
        row = [str(obj), str(v.get("targets", 0)), _pct(v.get("ar")), _pct(v.get("ar_vsd")), _pct(v.get("ar_mssd")),
               _pct(v.get("ar_mspd"))]
        if add:
            row += [_pct(v.get("add_s_recall_0.1d")), _pct(v.get("add_s_auc")), _pct(v.get("adi_auc"))]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    lines.append("Values in %. AR as BOP 19 (recall pooled over all targets); ADD(S) AUC as PoseCNN (VOCap).")
    return "\n".join(lines) + "\n"


def plot_curves(scores: dict[str, Any], path: str | Path, add_errors: dict[str, Any] | None = None) -> Path:
    """Recall-vs-threshold curves (VSD, MSSD, MSPD, ADD(S)) as a PNG."""
    plt = pyplot()

    path = Path(path)
    rec = scores.get("recalls", {})
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    if "vsd" in rec:
        r = np.asarray(rec["vsd"]["recall"])
        for i, tau in enumerate(rec["vsd"]["taus"]):
            axes[0].plot(rec["vsd"]["thresholds"], r[i], marker=".", alpha=0.7, label=f"tau {tau:.2f}")
        axes[0].legend(fontsize=6, ncol=2)
    axes[0].set(title=f"VSD (AR {_pct(scores.get('ar_vsd'))})", xlabel="threshold", ylabel="recall")
    if "mssd" in rec:
        axes[1].plot(rec["mssd"]["thresholds"], rec["mssd"]["recall"], marker="o")
    axes[1].set(title=f"MSSD (AR {_pct(scores.get('ar_mssd'))})", xlabel="threshold / diameter", ylabel="recall")
    if "mspd" in rec:
        axes[2].plot(rec["mspd"]["thresholds"], rec["mspd"]["recall"], marker="o")
    axes[2].set(title=f"MSPD (AR {_pct(scores.get('ar_mspd'))})", xlabel="threshold (px at width 640)", ylabel="recall")
    th = np.linspace(0, 100, 201)
    if add_errors:
        for key, label in (("adds_auc", "ADD(S)"), ("adi", "ADD-S"), ("add", "ADD")):
            errs = np.concatenate([np.asarray(v, float) for v in add_errors.get(key, {}).values()] or [np.zeros(0)])
            if len(errs):
                axes[3].plot(th, recall_curve(errs, th), label=label)
        axes[3].legend(fontsize=8)
    axes[3].set(title="ADD(S) accuracy (PoseCNN AUC range)", xlabel="threshold (mm)", ylabel="accuracy")
    for ax in axes:
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)


def write_report(scores: dict[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write scores.json, scores.md, curves.png (and add_s_errors.json, add_s_outcomes.json when present) into
    out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scores = dict(scores)
    add_errors = outcomes = None
    if "add_s" in scores:
        add = dict(scores["add_s"])
        add_errors = add.pop("errors_mm", None)
        outcomes = add.pop("per_target", None)
        scores["add_s"] = add
    paths = {"scores": write_json(out / "scores.json", scores)}
    if add_errors is not None:
        paths["add_s_errors"] = write_json(out / "add_s_errors.json", add_errors, indent=None)
    if outcomes is not None:
        paths["add_s_outcomes"] = write_json(out / "add_s_outcomes.json", outcomes, indent=None)
    md = out / "scores.md"
    with atomic_path(md) as tmp:
        tmp.write_text(markdown_table(scores))
    paths["table"] = md
    paths["curves"] = plot_curves(scores, out / "curves.png", add_errors)
    return paths

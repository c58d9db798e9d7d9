"""The error model's report: the fitted noise, its tables (by distance, surface distance, visible fraction, bank
family), the W1 test, and a figure; written by `keygnet error-model`."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .error_model import NoiseModel, VoteErrorSamples, binned_table


def _rows_md(rows: Sequence[Mapping[str, float]], label: str, unit: str) -> list[str]:
    out = [f"| {label} ({unit}) | n | shared mm | per-voter mm | outliers % |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r['low']:.3g}–{r['high']:.3g} | {r['n']} | {r['shared_mm']:.2f} | {r['per_voter_mm']:.2f} | "
                   f"{100 * r['outliers']:.2f} |")
    return out


def family_table(samples: VoteErrorSamples, families: Sequence[str]) -> list[dict[str, Any]]:
    """Per bank family (columns of the samples in `families` order; extra columns, e.g. the centre, are "centre"):
    candidates, mean distance, mean surface distance, shared / per-voter part (RMS mm), outlier rate."""
    K = samples.shared.shape[1]
    fams = list(families) + ["centre"] * (K - len(families))
    out = []
    for f in dict.fromkeys(fams):
        cols = [i for i, x in enumerate(fams) if x == f]
        sh, pv = samples.shared[:, cols], samples.per_voter[:, cols]
        out.append({"family": f, "candidates": len(cols), "distance_mm": float(np.nanmean(samples.distance[:, cols])),
                    "surface_mm": float(np.nanmean(samples.surface[:, cols])),
                    "shared_mm": float(np.sqrt(np.nanmean(sh ** 2))),
                    "per_voter_mm": float(np.sqrt(np.nanmean(pv ** 2))),
                    "outliers": float(np.nanmean(samples.outliers[:, cols]))})
    return out


def write_error_report(out: Path, model: NoiseModel, samples: VoteErrorSamples, families: Sequence[str],
                       w1_test: Mapping[str, Any], command: str = "") -> dict[str, Path]:
    """OUT/noise_model.json, OUT/error_model.md, OUT/error_model.png, OUT/samples.npz."""
    from ..fileio import save_npz_atomic, write_json
    from ..plots import save_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"noise_model.json": model.save(out / "noise_model.json")}
    paths["samples.npz"] = save_npz_atomic(out / "samples.npz", **{k: np.asarray(v) for k, v in
                                                                   samples._asdict().items()})
    fam = family_table(samples, families)
    lines = ["# Vote error model", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [f"Scheme {model.scheme}; {model.samples} vote residuals; source {model.source or '–'}.", "",
              "Fitted oracle noise (keygnet.pose.oracle: sigma = noise_mm + noise_per_100mm x distance / 100):", "",
              "| noise_mm | noise_per_100mm | shared | outlier_fraction |", "|---:|---:|---:|---:|",
              f"| {model.noise_mm:.2f} | {model.noise_per_100mm:.2f} | {model.shared:.3f} | "
              f"{model.outlier_fraction:.4f} |", "",
              "Robust sigma per voter-keypoint distance bin (the fit's data):", "",
              "| distance mm | residuals | sigma mm | fit mm |", "|---|---:|---:|---:|"]
    for lo, hi, n, sig in model.bins:
        mid = 0.5 * (lo + hi)
        fit = model.noise_mm + model.noise_per_100mm * mid / 100
        lines.append(f"| {lo:.0f}–{hi:.0f} | {n} | {sig:.2f} | {fit:.2f} |")
    lines += ["", "Per segment and keypoint, by mean voter-keypoint distance:", "",
              *_rows_md(binned_table(samples, "distance"), "distance", "mm"), "",
              "By the keypoint's distance from the visible surface (its nearest voter):", "",
              *_rows_md(binned_table(samples, "surface"), "surface distance", "mm"), "",
              "By the segment's visible fraction:", "",
              *_rows_md(binned_table(samples, "visib_fract"), "visible fraction", "1"), "",
              "By bank family:", "",
              "| family | candidates | distance mm | surface mm | shared mm | per-voter mm | outliers % |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for r in fam:
        lines.append(f"| {r['family']} | {r['candidates']} | {r['distance_mm']:.1f} | {r['surface_mm']:.1f} | "
                     f"{r['shared_mm']:.2f} | {r['per_voter_mm']:.2f} | {100 * r['outliers']:.2f} |")
    fmt = lambda v, f=".3f": "–" if v is None else format(v, f)  # noqa: E731
    lines += ["", "Does W1 (cross-view similarity of a keypoint's voter distances, the paper's criterion) explain "
              "the vote error beyond the distance? Per (object, keypoint), the total error regressed on the mean "
              "distance, then on distance and W1:", "",
              "| keypoints | R² distance | R² distance + W1 | Spearman(W1, residual) | p |",
              "|---:|---:|---:|---:|---:|",
              f"| {w1_test.get('n')} | {fmt(w1_test.get('r2_distance'))} | {fmt(w1_test.get('r2_distance_w1'))} | "
              f"{fmt(w1_test.get('w1_residual_spearman'))} | {fmt(w1_test.get('p_value'), '.3g')} |", ""]
    (out / "error_model.md").write_text("\n".join(lines) + "\n")
    paths["error_model.md"] = out / "error_model.md"
    write_json(out / "error_model.json", {"noise_model": model.to_json(), "families": fam, "w1_test": dict(w1_test),
                                          "by_distance": binned_table(samples, "distance"),
                                          "by_surface": binned_table(samples, "surface"),
                                          "by_visib_fract": binned_table(samples, "visib_fract")})
    paths["error_model.json"] = out / "error_model.json"

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    if model.bins:
        mids = np.array([0.5 * (b[0] + b[1]) for b in model.bins])
        ax[0].plot(mids, [b[3] for b in model.bins], "o", label="robust sigma per bin")
        xs = np.linspace(0, max(mids.max(), 1.0), 50)
        ax[0].plot(xs, model.noise_mm + model.noise_per_100mm * xs / 100, "-",
                   label=f"fit {model.noise_mm:.1f} + {model.noise_per_100mm:.1f} d/100")
    ax[0].set_xlabel("voter-keypoint distance (mm)")
    ax[0].set_ylabel("residual sigma (mm)")
    ax[0].legend()
    K = samples.shared.shape[1]
    fams = list(families) + ["centre"] * (K - len(families))
    tot = np.sqrt(np.nanmean(samples.shared ** 2 + samples.per_voter ** 2, axis=0))
    dist = np.nanmean(samples.distance, axis=0)
    for f in dict.fromkeys(fams):
        cols = [i for i, x in enumerate(fams) if x == f]
        ax[1].plot(dist[cols], tot[cols], "o", label=f, alpha=0.8)
    ax[1].set_xlabel("mean voter-keypoint distance (mm)")
    ax[1].set_ylabel("vote error, RMS (mm)")
    ax[1].legend(fontsize=7, ncol=2)
    paths["error_model.png"] = save_figure(fig, out / "error_model.png")
    plt.close(fig)
    return paths

"""The benchmark report with intervals: ADD(S) [95 %] cells, seeds, the non-symmetric pool, contrasts, paper table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from keygnet.bench.report import (PAPER_LMO_ADD_S, contrasts_per_object_table, contrasts_table, gap_contrasts_table,
                                  markdown_report, paper_claim_table, per_object_table, plot_add_per_object,
                                  plot_training_curves, read_contrasts, summary_table, write_contrasts)
from keygnet.bench.stats import ContrastSpec, contrasts, gap_contrasts, pool_all


def _row(kp, kind, mode, o, v, ci=None, seeds=None, scheme="vector", test="synth"):
    r = {"test": test, "scheme": scheme, "keypoints": kp, "kind": kind, "mode": mode, "obj_id": o, "add_s": v,
         "add_s_auc": 0.5, "ar": 0.5, "kp_err_mm": 3.0, "train_s": 1.0}
    if ci is not None:
        r["add_s_ci95"] = ci
    if seeds is not None:
        r["seeds"] = seeds
    return r


def _rows():
    rows = []
    for mode, h, l in (("siso", 0.40, 0.50), ("mimo", 0.30, 0.48)):
        for kp, kind, v in (("fps", "heuristic", h), ("keygnet", "keygnet", l)):
            for o, dv in (("all", 0.0), ("all_nosym", 0.02), (1, -0.05), (10, 0.1)):
                rows.append(_row(kp, kind, mode, o, v + dv, [v + dv - 0.04, v + dv + 0.04], [0, 1, 2]))
    return rows


def _contrast(mode, a, b, o, diff, ci, ka="heuristic", kb="keygnet", ma=None, mb=None):
    return {"test": "synth", "scheme": "vector", "mode": mode, "mode_a": ma or mode, "mode_b": mb or mode, "a": a,
            "b": b, "a_kind": ka, "b_kind": kb, "obj_id": o, "a_add_s": 0.3, "b_add_s": 0.3 + diff, "diff": diff,
            "ci95": ci, "seeds": [0, 1, 2], "n_instances": 120}


def _contrasts():
    out = []
    for o in ("all", "all_nosym", 1, 10):
        out.append(_contrast("siso", "fps", "keygnet", o, 0.10, [0.05, 0.15]))
        out.append(_contrast("mimo", "fps", "keygnet", o, 0.18, [0.12, 0.24]))
        out.append(_contrast("siso-mimo", "fps", "fps", o, 0.10, [0.04, 0.16], kb="heuristic", ma="mimo", mb="siso"))
        out.append(_contrast("siso-mimo", "keygnet", "keygnet", o, 0.02, [-0.03, 0.07], ka="keygnet", ma="mimo",
                             mb="siso"))
    return out


def test_summary_and_per_object_tables_carry_intervals_and_seeds():
    rows = _rows()
    s = summary_table(rows, "synth")
    head = s.splitlines()[0]
    assert "| seeds | ADD(S) | ADD(S) non-sym |" in head
    assert "| vector | fps | siso | 3 | 40.0 [36.0, 44.0] | 42.0 [38.0, 46.0] | 50.0 |" in s
    t = per_object_table(rows, "synth", "vector").splitlines()
    assert [l.split("|")[1].strip() for l in t[2:]] == ["ape (1)", "eggbox (10)", "all non-symmetric (pooled)",
                                                        "all (pooled)"]
    assert "**45.0 [41.0, 49.0]**" in t[2] and "35.0 [31.0, 39.0]" in t[2]  # best per mode still in bold
    ar = per_object_table(rows, "synth", "vector", "ar")
    assert "[" not in ar  # intervals are ADD(S)'s only


def test_old_rows_render_as_before():
    rows = [{k: v for k, v in r.items() if k not in ("add_s_ci95", "seeds")} for r in _rows()
            if r["obj_id"] != "all_nosym"]
    s = summary_table(rows, "synth")
    assert "seeds" not in s and "non-sym" not in s and "| vector | fps | siso | 40.0 | 50.0 |" in s
    md = markdown_report(rows, "tiny", 0, "keygnet bench --preset tiny")
    assert "bootstrap" not in md and "Paired contrasts" not in md and "[" not in md.split("## ")[1]


def test_contrast_tables():
    c = _contrasts()
    t = contrasts_table(c, "synth")
    assert "| vector | SISO fps → keygnet | all (pooled) | 30.0 | 40.0 | +10.0 [5.0, 15.0] | 3 | 120 |" in t
    assert "| vector | fps MIMO → fps SISO | all non-symmetric (pooled) |" in t
    assert "ape (1)" not in t  # pooled rows only
    p = contrasts_per_object_table(c, "synth", "vector").splitlines()
    assert p[0] == ("| object | SISO fps → keygnet | MIMO fps → keygnet | fps MIMO → fps SISO | "
                    "keygnet MIMO → keygnet SISO |")
    assert p[2] == "| ape (1) | +10.0 [5.0, 15.0] | +18.0 [12.0, 24.0] | +10.0 [4.0, 16.0] | +2.0 [-3.0, 7.0] |"
    assert [l.split("|")[1].strip() for l in p[2:]][-2:] == ["all non-symmetric (pooled)", "all (pooled)"]
    assert contrasts_table(c, "real") == "" and contrasts_per_object_table(c, "synth", "offset") == ""


def test_paper_claim_table():
    assert PAPER_LMO_ADD_S["offset"]["mimo"] == (53.9, 70.3) and PAPER_LMO_ADD_S["radial"]["siso"] == (71.1, 75.5)
    t = paper_claim_table(_rows(), _contrasts(), "synth").splitlines()
    assert len(t) == 2 + 3  # vector only: MIMO, SISO, the gap
    assert t[2] == ("| vector (PVNet) | MIMO | 30.0 [26.0, 34.0] | 48.0 [44.0, 52.0] | +18.0 [12.0, 24.0] | 31.7 | "
                    "47.9 | +16.2 |")
    assert t[3] == ("| vector (PVNet) | SISO | 40.0 [36.0, 44.0] | 50.0 [46.0, 54.0] | +10.0 [5.0, 15.0] | 40.8 | "
                    "48.0 | +7.2 |")
    assert t[4] == ("| vector (PVNet) | SISO − MIMO | +10.0 [4.0, 16.0] | +2.0 [-3.0, 7.0] | -8.0 | +9.1 | +0.1 | "
                    "-9.0 |")
    # without contrasts: the differences from the rows, without intervals
    bare = paper_claim_table(_rows(), None, "synth").splitlines()
    assert "| +18.0 | 31.7 |" in bare[2] and "| SISO − MIMO | +10.0 | +2.0 | -8.0 |" in bare[4]
    assert paper_claim_table(_rows(), None, "real") == ""


def test_write_and_read_contrasts_and_the_report(tmp_path):
    c = _contrasts()
    path = write_contrasts(tmp_path, c)
    assert path == tmp_path / "contrasts.json" and json.loads(path.read_text()) == c
    assert read_contrasts(tmp_path) == c and read_contrasts(tmp_path / "none") == []
    md = markdown_report(_rows(), "small", 0, "keygnet bench --preset small", contrasts=c)
    for title in ("The paper's claim beside ours", "Paired contrasts (ADD(S) %, b − a)",
                  "vector: contrasts per object", "95 % percentile bootstrap interval"):
        assert title in md
    png = plot_add_per_object(_rows(), tmp_path / "add.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_training_curves_with_seed_suffixed_units(tmp_path):
    for seed in (0, 1):
        hist = {"mimo": [{"elapsed_s": 1.0 * i, "val_err": 10.0 - i - seed, "step": i} for i in range(1, 4)]}
        (tmp_path / f"synth__offset__fps__mimo__s{seed}.json").write_text(
            json.dumps({"unit": f"synth__offset__fps__mimo__s{seed}", "rows": [], "history": hist}))
    png = plot_training_curves(tmp_path, tmp_path / "curves.png", {"offset": 5.0})
    assert png is not None and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pooled_records_to_report_end_to_end():
    """Records of two training seeds -> pool_all + contrasts -> the report's tables."""
    rng = np.random.default_rng(0)
    recs = []
    for seed in (0, 1):
        for kp, kind, p in (("fps", "heuristic", 0.3), ("keygnet", "keygnet", 0.6)):
            for mode in ("siso", "mimo"):
                inst = [{"scene_id": 0, "im_id": i, "obj_id": o, "gt_id": 0, "err_mm": 1.0, "diameter_mm": 50.0,
                         "symmetric": o == 10, "ok": bool(rng.random() < p)} for o in (1, 10) for i in range(40)]
                base = {"test": "synth", "scheme": "offset", "keypoints": kp, "kind": kind, "mode": mode}
                rows = [dict(base, obj_id="all", add_s=float(np.mean([r["ok"] for r in inst])), targets=80)]
                rows += [dict(base, obj_id=o, add_s=float(np.mean([r["ok"] for r in inst if r["obj_id"] == o])),
                              targets=40) for o in (1, 10)]
                recs.append({"rows": rows, "instances": inst, "seed": seed})
    rows = pool_all(recs)
    c = contrasts(recs, [("heuristic", "keygnet"), ContrastSpec("heuristic", "heuristic", "mimo", "siso"),
                         ContrastSpec("keygnet", "keygnet", "mimo", "siso")])
    t = paper_claim_table(rows, c, "synth").splitlines()
    assert len(t) == 5 and t[2].startswith("| offset (PVN3D) | MIMO | ") and t[2].count("[") == 3
    assert t[4].count("[") == 2  # the gaps carry intervals, their difference needs the gap contrast
    g = gap_contrasts(recs, [("heuristic", "keygnet")])
    t = paper_claim_table(rows, c + g, "synth").splitlines()
    assert t[4].count("[") == 3
    gt = gap_contrasts_table(c + g, "synth").splitlines()
    assert len(gt) == 2 + 2 and gt[2].startswith("| offset | fps → keygnet | all (pooled) |")
    assert gt[3].startswith("| offset | fps → keygnet | all non-symmetric (pooled) |")
    assert "gap" not in contrasts_table(c + g, "synth")  # the gap rows have their own table
    md = markdown_report(rows, "small", 0, "cmd", contrasts=c + g)
    assert "Change of the SISO − MIMO gap" in md
    s = summary_table(rows, "synth")
    assert "| offset | fps | siso | 2 |" in s
    assert "ape (1)" in contrasts_per_object_table(c, "synth", "offset")

"""The benchmark's report: markdown tables laid out like the paper's, and plots (ADD(S) per object, training curves)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..fileio import atomic_path, read_json, write_json
from ..plots import pyplot, save_figure
from ..pose.schemes import SCHEMES, get_scheme

LMO_NAMES: dict[int, str] = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue",
                             12: "holepuncher"}
KIND_ORDER = ("heuristic", "keygnet", "keygnet-shared", "keygnet-tight", "optimize", "selected")
MODE_ORDER = ("siso", "mimo", "oracle")
#: obj_id of the pooled row over the objects scored with ADD, not ADI (keygnet.bench.stats.NOSYM)
NOSYM = "all_nosym"
#: The paper's LM-O ADD(S) in %, (heuristic keypoints, KeyGNet keypoints), per scheme and mode; the anchor each
#: scheme stands for. Source: KeyGNet, WACV 2024, Table on LM-O (heuristic -> KeyGNet, SISO and MIMO).
PAPER_LMO_ADD_S: dict[str, dict[str, Any]] = {
    "vector": {"anchor": "PVNet", "mimo": (31.7, 47.9), "siso": (40.8, 48.0)},
    "offset": {"anchor": "PVN3D", "mimo": (53.9, 70.3), "siso": (63.2, 70.5)},
    "radial": {"anchor": "RCVPose", "mimo": (62.0, 75.6), "siso": (71.1, 75.5)},
}


def _pct(v: Any) -> str:
    return "–" if v is None or not np.isfinite(float(v)) else f"{100.0 * float(v):.1f}"


def _signed(v: Any) -> str:
    return "–" if v is None or not np.isfinite(float(v)) else f"{100.0 * float(v):+.1f}"


def _with_ci(v: Any, ci: Any, signed: bool = False) -> str:
    """A fraction in %, with its interval when given: "56.3 [52.1, 60.4]"."""
    txt = (_signed if signed else _pct)(v)
    if ci is None or v is None or len(ci) != 2 or any(c is None for c in ci):
        return txt
    return f"{txt} [{_pct(ci[0])}, {_pct(ci[1])}]"


def _is_obj(o: Any) -> bool:
    """An object row's obj_id (not a pooled row: "all", "all_nosym")."""
    return o not in ("all", NOSYM)


def _num(v: Any, fmt: str = ".1f") -> str:
    return "–" if v is None or not np.isfinite(float(v)) else format(float(v), fmt)


def _schemes(names: Any) -> list[str]:
    """The schemes among names: registered ones in registry order, then any others (rows of another install) sorted."""
    names = set(names)
    return [s for s in SCHEMES if s in names] + sorted(names - set(SCHEMES))


def _error_unit(scheme: str) -> str:
    return SCHEMES[scheme].error_unit if scheme in SCHEMES else ""


def _obj_label(o: Any) -> str:
    if o == "all":
        return "all (pooled)"
    if o == NOSYM:
        return "all non-symmetric (pooled)"
    return f"{LMO_NAMES.get(int(o), 'obj')} ({int(o)})"


def _sorted_sets(rows: Sequence[Mapping[str, Any]], scheme: str) -> list[str]:
    kinds = {r["keypoints"]: r.get("kind", r["keypoints"]) for r in rows if r["scheme"] == scheme}
    return sorted(kinds, key=lambda k: (KIND_ORDER.index(kinds[k]) if kinds[k] in KIND_ORDER else 9, k))


def _index(rows: Sequence[Mapping[str, Any]]) -> dict[tuple, Mapping[str, Any]]:
    return {(r.get("test", "synth"), r["scheme"], r["keypoints"], r["mode"], str(r["obj_id"])): r for r in rows}


def per_object_table(rows: Sequence[Mapping[str, Any]], test: str, scheme: str, metric: str = "add_s") -> str:
    """Rows: objects (+ pooled, + pooled over the non-symmetric objects when rows have it); columns: mode x keypoint
    set; cells: metric in %, ADD(S) with its 95 % interval where rows carry add_s_ci95."""
    idx = _index(rows)
    sets = _sorted_sets([r for r in rows if r.get("test", "synth") == test], scheme)
    modes = [m for m in MODE_ORDER if any(r["mode"] == m and r["scheme"] == scheme and r.get("test", "synth") == test
                                          for r in rows)]
    cols = [(m, s) for m in modes for s in sets if (test, scheme, s, m, "all") in idx]
    objs = sorted({int(r["obj_id"]) for r in rows if _is_obj(r["obj_id"]) and r["scheme"] == scheme
                   and r.get("test", "synth") == test})
    if not cols:
        return ""
    nosym = [NOSYM] if any((test, scheme, s, m, NOSYM) in idx for m, s in cols) else []
    head = "| object | " + " | ".join(f"{m.upper()} {s}" for m, s in cols) + " |"
    lines = [head, "|---|" + "---:|" * len(cols)]
    for o in [*objs, *nosym, "all"]:
        cells = []
        vals = [idx.get((test, scheme, s, m, str(o)), {}).get(metric) for m, s in cols]
        for (m, s), v in zip(cols, vals):
            ci = idx.get((test, scheme, s, m, str(o)), {}).get(f"{metric}_ci95") if metric == "add_s" else None
            txt = _with_ci(v, ci)
            # bold the best keypoint set within each mode
            same = [float(vv) for (mm, _), vv in zip(cols, vals) if mm == m and vv is not None]
            if v is not None and len(same) > 1 and min(same) < float(v) == max(same):
                txt = f"**{txt}**"
            cells.append(txt)
        lines.append(f"| {_obj_label(o)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary_table(rows: Sequence[Mapping[str, Any]], test: str) -> str:
    """Pooled rows: scheme, keypoints, mode, ADD(S), AUC, AR (VSD/MSSD/MSPD), keypoint error, training time.

    Rows pooled over training seeds (keygnet.bench.stats.pool_seeds) add their seed count and the 95 % interval of
    ADD(S), and the ADD(S) of their "all_nosym" row (non-symmetric objects only)."""
    sel = [r for r in rows if r["obj_id"] == "all" and r.get("test", "synth") == test]
    if not sel:
        return ""
    idx = _index(rows)
    seeds = any("seeds" in r for r in sel)
    nosym = any(r["obj_id"] == NOSYM and r.get("test", "synth") == test for r in rows)
    key = lambda r: (r["scheme"], MODE_ORDER.index(r["mode"]), KIND_ORDER.index(r.get("kind", "heuristic"))
                     if r.get("kind") in KIND_ORDER else 9)
    lines = ["| scheme | keypoints | mode | " + ("seeds | " if seeds else "") + "ADD(S) | "
             + ("ADD(S) non-sym | " if nosym else "") + "ADD(S) AUC | AR | AR_VSD | AR_MSSD | AR_MSPD | kp err mm "
             "| val err | train s | s to target |",
             "|---|---|---|" + ("---:|" if seeds else "") + "---:|" + ("---:|" if nosym else "")
             + "---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sorted(sel, key=key):
        tgt = r.get("target_error")
        ns = idx.get((test, r["scheme"], r["keypoints"], r["mode"], NOSYM), {})
        lines.append(f"| {r['scheme']} | {r['keypoints']} | {r['mode']} | "
                     + (f"{len(r.get('seeds') or [])} | " if seeds else "")
                     + f"{_with_ci(r.get('add_s'), r.get('add_s_ci95'))} | "
                     + (f"{_with_ci(ns.get('add_s'), ns.get('add_s_ci95'))} | " if nosym else "")
                     + f"{_pct(r.get('add_s_auc'))} | {_pct(r.get('ar'))} | {_pct(r.get('ar_vsd'))} | "
                     f"{_pct(r.get('ar_mssd'))} | {_pct(r.get('ar_mspd'))} | {_num(r.get('kp_err_mm'))} | "
                     f"{_num(r.get('val_err'))} | {_num(r.get('train_s'), '.0f')} | "
                     f"{_num(r.get('time_to_error_s'), '.0f') if r['mode'] != 'oracle' else '–'}"
                     f"{'' if r['mode'] == 'oracle' or tgt is None else f' (≤ {tgt:g})'} |")
    return "\n".join(lines)


def convergence_table(rows: Sequence[Mapping[str, Any]], test: str) -> str:
    """Training time of the networks that kept their history (the confirming, constant-lr networks) to the fixed
    validation error and to fractions of their set's constant-vote floor (keygnet.bench.convergence)."""
    from .convergence import RELATIVE_TARGETS, rel_key

    sel = [r for r in rows if r["obj_id"] == "all" and r.get("test", "synth") == test and "baseline_err" in r
           and r.get("refinement") is None]
    if not sel:
        return ""
    fr = " | ".join(f"s to {f:g} floor" for f in RELATIVE_TARGETS)
    lines = [f"| scheme | keypoints | mode | floor | final val err | final / floor | s to fixed target | {fr} |",
             "|---|---|---|---:|---:|---:|---:|" + "---:|" * len(RELATIVE_TARGETS)]
    for r in sorted(sel, key=lambda r: (r["scheme"], r["mode"], r["keypoints"])):
        tgt = r.get("target_error")
        lines.append(f"| {r['scheme']} | {r['keypoints']} | {r['mode']} | {_num(r.get('baseline_err'))} | "
                     f"{_num(r.get('val_err'))} | {_num(r.get('val_err_rel'), '.2f')} | "
                     f"{_num(r.get('time_to_error_s'), '.0f')}{'' if tgt is None else f' (≤ {tgt:g})'} | "
                     + " | ".join(_num(r.get(rel_key(f)), '.0f') for f in RELATIVE_TARGETS) + " |")
    return "\n".join(lines)


def gap_table(rows: Sequence[Mapping[str, Any]], test: str, metric: str = "add_s") -> str:
    """SISO - MIMO gap of the pooled metric per scheme and keypoint set (the paper's MIMO claim)."""
    idx = _index(rows)
    out = ["| scheme | keypoints | SISO | MIMO | SISO − MIMO |", "|---|---|---:|---:|---:|"]
    n = 0
    for scheme in sorted({r["scheme"] for r in rows}):
        for s in _sorted_sets([r for r in rows if r.get("test", "synth") == test], scheme):
            a = idx.get((test, scheme, s, "siso", "all"), {}).get(metric)
            b = idx.get((test, scheme, s, "mimo", "all"), {}).get(metric)
            if a is None and b is None:
                continue
            gap = None if a is None or b is None else float(a) - float(b)
            out.append(f"| {scheme} | {s} | {_pct(a)} | {_pct(b)} | {_pct(gap)} |")
            n += 1
    return "\n".join(out) if n else ""


def _contrast_label(c: Mapping[str, Any]) -> str:
    if c.get("mode_a", c["mode"]) != c.get("mode_b", c["mode"]):
        return f"{c['a']} {str(c['mode_a']).upper()} → {c['b']} {str(c['mode_b']).upper()}"
    return f"{str(c['mode']).upper()} {c['a']} → {c['b']}"


def contrasts_table(contrasts: Sequence[Mapping[str, Any]], test: str) -> str:
    """Paired contrasts (keygnet.bench.stats.contrasts rows) of one test, pooled rows ("all", "all_nosym"): ADD(S)
    of a and b, b − a with its 95 % interval, training seeds and instances paired."""
    sel = [c for c in contrasts if c.get("test", "synth") == test and not _is_obj(c["obj_id"])
           and c.get("statistic", "add_s") == "add_s"]
    if not sel:
        return ""
    first: dict[tuple[str, str], int] = {}
    for c in sel:
        first.setdefault((c["scheme"], _contrast_label(c)), len(first))
    sel.sort(key=lambda c: (first[(c["scheme"], _contrast_label(c))], c["obj_id"] != "all"))  # all, then non-sym
    lines = ["| scheme | contrast (a → b) | objects | ADD(S) a | ADD(S) b | b − a [95 %] | seeds | instances |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for c in sel:
        lines.append(f"| {c['scheme']} | {_contrast_label(c)} | {_obj_label(c['obj_id'])} | {_pct(c.get('a_add_s'))} | "
                     f"{_pct(c.get('b_add_s'))} | {_with_ci(c.get('diff'), c.get('ci95'), signed=True)} | "
                     f"{len(c.get('seeds') or [])} | {c.get('n_instances', '–')} |")
    return "\n".join(lines)


def contrasts_per_object_table(contrasts: Sequence[Mapping[str, Any]], test: str, scheme: str) -> str:
    """Rows: objects (+ pooled); columns: the scheme's contrasts; cells: b − a ADD(S) in % with its 95 % interval."""
    sel = [c for c in contrasts if c.get("test", "synth") == test and c["scheme"] == scheme
           and c.get("statistic", "add_s") == "add_s"]
    cols: list[str] = []
    cells: dict[tuple[str, str], Mapping[str, Any]] = {}
    for c in sel:
        lab = _contrast_label(c)
        if lab not in cols:
            cols.append(lab)
        cells[(lab, str(c["obj_id"]))] = c
    objs = sorted({int(c["obj_id"]) for c in sel if _is_obj(c["obj_id"])})
    if not cols or not objs:
        return ""
    pooled = [o for o in (NOSYM, "all") if any(str(o) == k[1] for k in cells)]
    lines = ["| object | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for o in [*objs, *pooled]:
        row = [cells.get((lab, str(o)), {}) for lab in cols]
        lines.append(f"| {_obj_label(o)} | " + " | ".join(_with_ci(c.get("diff"), c.get("ci95"), signed=True)
                                                           for c in row) + " |")
    return "\n".join(lines)


def gap_contrasts_table(contrasts: Sequence[Mapping[str, Any]], test: str) -> str:
    """The change of the SISO − MIMO gap from keypoint set a to b (keygnet.bench.stats.gap_contrasts rows, pooled
    rows "all" and "all_nosym"): each set's gap and gap(b) − gap(a) with its 95 % interval."""
    sel = [c for c in contrasts if c.get("test", "synth") == test and not _is_obj(c["obj_id"])
           and c.get("statistic") == "gap"]
    if not sel:
        return ""
    lines = ["| scheme | sets (a → b) | objects | gap a | gap b | gap b − gap a [95 %] | seeds | instances |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for c in sorted(sel, key=lambda c: (c["scheme"], c["a"], c["b"], c["obj_id"] != "all")):
        lines.append(f"| {c['scheme']} | {c['a']} → {c['b']} | {_obj_label(c['obj_id'])} | {_signed(c.get('a_gap'))} | "
                     f"{_signed(c.get('b_gap'))} | {_with_ci(c.get('diff'), c.get('ci95'), signed=True)} | "
                     f"{len(c.get('seeds') or [])} | {c.get('n_instances', '–')} |")
    return "\n".join(lines)


def paper_claim_table(rows: Sequence[Mapping[str, Any]], contrasts: Sequence[Mapping[str, Any]] | None, test: str,
                      heuristic: str = "heuristic", learned: str = "keygnet", obj_id: str = "all") -> str:
    """The paper's claim beside ours: per scheme, heuristic → learned ADD(S) for MIMO and SISO and the SISO − MIMO
    gap, our pooled values (95 % intervals where rows and contrasts carry them) next to PAPER_LMO_ADD_S.

    Ours: the pooled rows (obj_id) of the kinds `heuristic` and `learned`; the learned − heuristic column and the
    gaps come from the paired contrasts where given (kinds heuristic → learned in one mode; one kind MIMO → SISO),
    otherwise from the rows without an interval. The gap row's third column is gap(learned) − gap(heuristic), with
    its interval where a gap contrast (statistic "gap", keygnet.bench.stats.gap_contrasts) is given."""
    contrasts = contrasts or []
    # the main design's rows and contrasts (the confirming dedicated networks, "<set>/dedicated", have their own)
    pooled = {(r["scheme"], r.get("kind", r["keypoints"]), r["mode"]): r for r in rows
              if r.get("test", "synth") == test and str(r["obj_id"]) == obj_id and r.get("design") != "confirm"
              and "refinement" not in r}
    found = {}
    for c in contrasts:
        if c.get("test", "synth") != test or str(c["obj_id"]) != obj_id or "/dedicated" in str(c["a"]) \
                or "+icp" in str(c["a"]):
            continue
        found[(c.get("statistic", "add_s"), c["scheme"], c.get("a_kind", c["a"]), c.get("b_kind", c["b"]),
               c.get("mode_a", c["mode"]), c.get("mode_b", c["mode"]))] = c

    def diff(scheme: str, ka: str, kb: str, ma: str, mb: str) -> tuple[float | None, Any]:
        c = found.get(("add_s", scheme, ka, kb, ma, mb))
        if c is not None:
            return c.get("diff"), c.get("ci95")
        a = pooled.get((scheme, ka, ma), {}).get("add_s")
        b = pooled.get((scheme, kb, mb), {}).get("add_s")
        return (None if a is None or b is None else float(b) - float(a)), None

    head = ["| scheme (anchor) | | ours: heuristic | ours: learned | ours: learned − heuristic | paper: heuristic | "
            "paper: KeyGNet | paper: KeyGNet − heuristic |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    lines = []
    for scheme in _schemes({k[0] for k in pooled}):
        paper = PAPER_LMO_ADD_S.get(scheme)
        if paper is None or not any((scheme, k, m) in pooled for k in (heuristic, learned) for m in ("siso", "mimo")):
            continue
        name = f"{scheme} ({paper['anchor']})"
        for mode in ("mimo", "siso"):
            h, l = pooled.get((scheme, heuristic, mode), {}), pooled.get((scheme, learned, mode), {})
            d, ci = diff(scheme, heuristic, learned, mode, mode)
            ph, pl = paper[mode]
            lines.append(f"| {name} | {mode.upper()} | {_with_ci(h.get('add_s'), h.get('add_s_ci95'))} | "
                         f"{_with_ci(l.get('add_s'), l.get('add_s_ci95'))} | {_with_ci(d, ci, signed=True)} | "
                         f"{ph:.1f} | {pl:.1f} | {pl - ph:+.1f} |")
        gh, gh_ci = diff(scheme, heuristic, heuristic, "mimo", "siso")
        gl, gl_ci = diff(scheme, learned, learned, "mimo", "siso")
        gg, gg_ci = None if gh is None or gl is None else gl - gh, None
        g = found.get(("gap", scheme, heuristic, learned, "mimo", "siso"))
        if g is not None:
            gg, gg_ci = g.get("diff"), g.get("ci95")
        ph, pl = paper["siso"][0] - paper["mimo"][0], paper["siso"][1] - paper["mimo"][1]
        lines.append(f"| {name} | SISO − MIMO | {_with_ci(gh, gh_ci, signed=True)} | "
                     f"{_with_ci(gl, gl_ci, signed=True)} | {_with_ci(gg, gg_ci, signed=True)} | "
                     f"{ph:+.1f} | {pl:+.1f} | {pl - ph:+.1f} |")
    return "\n".join(head + lines) if lines else ""


def write_contrasts(out: str | Path, contrasts: Sequence[Mapping[str, Any]]) -> Path:
    """DIR/contrasts.json: the rows of keygnet.bench.stats.contrasts (a JSON list), written atomically."""
    return write_json(Path(out) / "contrasts.json", [dict(c) for c in contrasts])


def read_contrasts(out: str | Path) -> list[dict[str, Any]]:
    """The rows of DIR/contrasts.json; [] when the run has none."""
    path = Path(out) / "contrasts.json"
    return list(read_json(path)) if path.is_file() else []


def wins(rows: Sequence[Mapping[str, Any]], test: str = "synth", metric: str = "add_s") -> list[str]:
    """Plain-language lines: per scheme and mode, does the best learned set beat the heuristic (pooled, per object)?"""
    idx = _index(rows)
    lines = []
    for scheme in sorted({r["scheme"] for r in rows}):
        sets = _sorted_sets(rows, scheme)
        heur = [s for s in sets if idx.get((test, scheme, s, "oracle", "all"), {}).get("kind") == "heuristic"
                or any(r.get("kind") == "heuristic" and r["keypoints"] == s and r["scheme"] == scheme for r in rows)]
        if not heur:
            continue
        h = heur[0]
        objs = sorted({int(r["obj_id"]) for r in rows if _is_obj(r["obj_id"]) and r["scheme"] == scheme
                       and r.get("test", "synth") == test})
        for mode in MODE_ORDER:
            hv = idx.get((test, scheme, h, mode, "all"), {}).get(metric)
            if hv is None:
                continue
            for s in sets:
                if s == h:
                    continue
                v = idx.get((test, scheme, s, mode, "all"), {}).get(metric)
                if v is None:
                    continue
                better = sum(1 for o in objs if (idx.get((test, scheme, s, mode, str(o)), {}).get(metric) or 0)
                             > (idx.get((test, scheme, h, mode, str(o)), {}).get(metric) or 0))
                worse = sum(1 for o in objs if (idx.get((test, scheme, s, mode, str(o)), {}).get(metric) or 0)
                            < (idx.get((test, scheme, h, mode, str(o)), {}).get(metric) or 0))
                verdict = "wins" if v > hv else ("ties" if v == hv else "loses")
                lines.append(f"- {scheme} {mode.upper()}: {s} {verdict} against {h} ({_pct(v)} vs {_pct(hv)} % "
                             f"{metric.replace('add_s', 'ADD(S)')}; better on {better}, worse on {worse} of "
                             f"{len(objs)} objects)")
    return lines


def markdown_report(rows: Sequence[Mapping[str, Any]], preset_name: str, seed: int, command: str,
                    partial: bool = False, contrasts: Sequence[Mapping[str, Any]] | None = None) -> str:
    """The whole results.md (with the paired contrasts' tables when given)."""
    contrasts = list(contrasts or [])
    lines = [f"# keygnet bench — preset `{preset_name}`, seed {seed}" + (" (PARTIAL)" if partial else ""), "",
             f"Command: `{command}`", "",
             "ADD(S): fraction of valid GT instances with ADD(S) < 0.1 d (ADI for eggbox 10 and glue 11), in %; "
             "AUC: PoseCNN's ADD(S) AUC up to 10 cm; AR: BOP 19 (mean of AR_VSD, AR_MSSD, AR_MSPD); kp err: mean "
             "voted-keypoint error in mm (vector: lateral error at the keypoint's depth); val err: final validation "
             "vote error (mm, degrees for vector); train s: wall-clock training seconds (SISO: all its networks); "
             "s to target: seconds until the validation vote error first reached the target (– never). "
             "Oracle: GT votes + distance-growing noise + outliers, no network. Best keypoint set per mode in bold.",
             ""]
    if any(r.get("add_s_ci95") for r in rows) or contrasts:
        lines += ["[low, high]: 95 % percentile bootstrap interval, resampling the training seeds and the test "
                  "instances (paired for contrasts: the same seeds and instances for a and b); seeds: training "
                  "seeds pooled; non-sym: pooled over the objects scored with ADD, not ADI (docs/bench.md).", ""]
    for test in ("synth", "real"):
        if not any(r.get("test", "synth") == test for r in rows):
            continue
        title = "Synthetic LM-O test scenes" if test == "synth" else "The real LM-O frame (one image)"
        lines += [f"## {title}", "", "### Summary (pooled over objects)", "", summary_table(rows, test), ""]
        g = gap_table(rows, test)
        if g:
            lines += ["### SISO − MIMO gap (ADD(S), pooled)", "", g, ""]
        p = paper_claim_table(rows, contrasts, test)
        if p:
            lines += ["### The paper's claim beside ours (ADD(S) %, pooled)", "",
                      "Paper: KeyGNet (WACV 2024), LM-O test set, each anchor's own network; ours: this test data "
                      "and the benchmark's vote regressor.", "", p, ""]
        c = contrasts_table(contrasts, test)
        if c:
            lines += ["### Paired contrasts (ADD(S) %, b − a)", "", c, ""]
        c = convergence_table(rows, test) if test == "synth" else ""
        if c:
            lines += ["### Time to a validation error (constant lr)", "",
                      "floor: the validation error of a constant vote per object and keypoint (the set's own scale); "
                      "a fixed error in mm favours keypoints near the surface, a fraction of the floor does not.",
                      "", c, ""]
        c = gap_contrasts_table(contrasts, test)
        if c:
            lines += ["### Change of the SISO − MIMO gap (ADD(S) %, paired)", "", c, ""]
        for scheme in _schemes(x["scheme"] for x in contrasts if x.get("test", "synth") == test):
            t = contrasts_per_object_table(contrasts, test, scheme)
            if t:
                lines += [f"### {scheme}: contrasts per object (ADD(S) %, b − a)", "", t, ""]
        for scheme in _schemes(r["scheme"] for r in rows):
            t = per_object_table(rows, test, scheme, "add_s")
            if t:
                lines += [f"### {scheme}: ADD(S) per object", "", t, ""]
        for scheme in _schemes(r["scheme"] for r in rows):
            t = per_object_table(rows, test, scheme, "ar")
            if t:
                lines += [f"### {scheme}: AR per object", "", t, ""]
        w = wins(rows, test)
        if w:
            lines += ["### Learned vs heuristic keypoints", "", *w, ""]
    return "\n".join(lines) + "\n"


def plot_add_per_object(rows: Sequence[Mapping[str, Any]], path: Path, test: str = "synth") -> Path | None:
    """Bars of ADD(S) per object, one panel per scheme x mode, one bar per keypoint set."""
    plt = pyplot()

    idx = _index(rows)
    schemes = _schemes(r["scheme"] for r in rows)
    modes = [m for m in MODE_ORDER if any(r["mode"] == m for r in rows)]
    if not schemes or not modes:
        return None
    fig, axes = plt.subplots(len(schemes), len(modes), figsize=(4.2 * len(modes), 2.8 * len(schemes)),
                             squeeze=False)
    for i, scheme in enumerate(schemes):
        sets = _sorted_sets(rows, scheme)
        objs = sorted({int(r["obj_id"]) for r in rows if _is_obj(r["obj_id"]) and r["scheme"] == scheme})
        x = np.arange(len(objs) + 1)
        for j, mode in enumerate(modes):
            ax = axes[i, j]
            w = 0.8 / max(len(sets), 1)
            for n, s in enumerate(sets):
                cells = [idx.get((test, scheme, s, mode, str(o)), {}) for o in [*objs, "all"]]
                vals = [c.get("add_s") for c in cells]
                if all(v is None for v in vals):
                    continue
                err = None  # 95 % intervals as error bars, where the rows carry them
                if any(c.get("add_s_ci95") for c in cells):
                    err = np.array([[100 * ((v or 0) - c["add_s_ci95"][0]), 100 * (c["add_s_ci95"][1] - (v or 0))]
                                    if c.get("add_s_ci95") and v is not None else [0.0, 0.0]
                                    for c, v in zip(cells, vals)]).T
                ax.bar(x + (n - (len(sets) - 1) / 2) * w, [100 * (v or 0) for v in vals], w, label=s, yerr=err,
                       error_kw={"elinewidth": 0.6, "capsize": 1})
            ax.set_xticks(x, [LMO_NAMES.get(o, str(o)) for o in objs] + ["all"], rotation=45, fontsize=7)
            ax.set_ylim(0, 100)
            ax.set_title(f"{scheme} {mode.upper()}", fontsize=9)
            ax.set_ylabel("ADD(S) %", fontsize=8)
            ax.grid(axis="y", alpha=0.3)
            if j == len(modes) - 1:  # the last panel of a row has every set of the scheme
                ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_training_curves(units_dir: Path, path: Path, targets: Mapping[str, float]) -> Path | None:
    """Validation vote error vs training seconds, one panel per scheme, one line per keypoint set x mode, target
    dashed. SISO: at each epoch, the mean over its networks of the error against the sum of their seconds (they
    train one after the other, so that is the wall-clock time SISO needs to reach that point). Units of several
    training seeds (names <test>__<scheme>__<set>__<mode>__<seed...>) give one line each, labelled once."""
    plt = pyplot()

    curves: dict[str, list[tuple[str, str, np.ndarray, np.ndarray]]] = {}
    for f in sorted(Path(units_dir).glob("synth__*.json")):
        d = read_json(f)
        scheme, kp, mode = d["unit"].split("__")[1:4]
        hist = [[(r["elapsed_s"], r["val_err"]) for r in h if "val_err" in r] for h in (d.get("history") or {}).values()]
        hist = [h for h in hist if h]
        if not hist:
            continue
        n = min(len(h) for h in hist)
        a = np.asarray([h[:n] for h in hist], float)  # (nets, epochs, 2)
        curves.setdefault(scheme, []).append((kp, mode, a[:, :, 0].sum(0), a[:, :, 1].mean(0)))
    if not curves:
        return None
    schemes = _schemes(curves)
    fig, axes = plt.subplots(1, len(schemes), figsize=(5 * len(schemes), 3.6), squeeze=False)
    for ax, scheme in zip(axes[0], schemes):
        colors: dict[str, str] = {}
        labelled: set[tuple[str, str]] = set()
        for kp, mode, t, e in sorted(curves[scheme], key=lambda c: c[:2]):
            c = colors.setdefault(kp, f"C{len(colors)}")
            ax.plot(t, e, color=c, ls="-" if mode == "mimo" else ":", lw=1.6, marker=".", ms=3,
                    label=None if (kp, mode) in labelled else f"{kp} {mode.upper()}")
            labelled.add((kp, mode))
        if scheme in targets:
            ax.axhline(targets.get(scheme, get_scheme(scheme).target_error), ls="--", color="k", lw=0.8,
                       label="target")
        ax.set(title=f"{scheme}: validation vote error", xlabel="training s (SISO: all its networks)",
               ylabel=_error_unit(scheme))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def write_report(out: Path, rows: Sequence[Mapping[str, Any]], preset, units_dir: Path | None = None,
                 partial: bool = False, contrasts: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Path]:
    """OUT/results.md, OUT/add_s_per_object.png, OUT/training_curves.png (those that have data); contrasts: the
    rows of keygnet.bench.stats.contrasts, tabled in results.md (write them with write_contrasts)."""
    out = Path(out)
    seed = preset.data.seed
    schemes = " ".join(preset.schemes)
    command = f"keygnet bench --preset {preset.name} --out {out.name} --seed {seed} --schemes {schemes}"
    paths: dict[str, Path] = {}
    md = markdown_report(rows, preset.name, seed, command, partial, contrasts)
    with atomic_path(out / "results.md", suffix=".md") as tmp:
        Path(tmp).write_text(md)
    paths["results.md"] = out / "results.md"
    p = plot_add_per_object(rows, out / "add_s_per_object.png")
    if p:
        paths["add_s_per_object.png"] = p
    if units_dir is not None:
        p = plot_training_curves(units_dir, out / "training_curves.png", preset.target_error)
        if p:
            paths["training_curves.png"] = p
    return paths

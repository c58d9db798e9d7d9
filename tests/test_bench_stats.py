"""Bootstrap intervals over seeds and instances, paired contrasts, and pooling a unit's training seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from keygnet.bench.stats import (CI, ContrastSpec, bootstrap_ci, bootstrap_means, contrasts, gap_contrasts,
                                 outcome_table, paired_ci, pool_all, pool_seeds)
from keygnet.errors import ConfigError, DataError


def _bern(p, shape, seed):
    return (np.random.default_rng(seed).random(shape) < p).astype(float)


# ------------------------------------------------------------------ bootstrap_ci / paired_ci


def test_known_answers():
    assert bootstrap_ci(np.ones((3, 50))) == CI(1.0, 1.0, 1.0)
    assert bootstrap_ci(np.zeros(20)) == CI(0.0, 0.0, 0.0)
    a = _bern(0.4, (2, 100), 1)
    assert paired_ci(a, a) == CI(0.0, 0.0, 0.0)
    # seeds constant over instances, 0 and 1: only the seed draw matters, the mean is 0, 1/2 or 1 w.p. 1/4, 1/2, 1/4
    reps = bootstrap_means(np.array([[0.0] * 30, [1.0] * 30]), n_boot=4000, seed=3)
    assert set(np.unique(reps)) == {0.0, 0.5, 1.0}
    assert np.mean(reps == 0.5) == pytest.approx(0.5, abs=0.03)
    c = bootstrap_ci(np.array([[0.0] * 30, [1.0] * 30]))
    assert (c.mean, c.low, c.high) == (0.5, 0.0, 1.0)


def test_bernoulli_half_400_instances_has_the_textbook_width():
    ok = _bern(0.5, 400, 7)
    c = bootstrap_ci(ok)
    assert c.low < c.mean == ok.mean() < c.high
    # percentile interval of a mean of 400 Bernoulli(0.5): about 2 x 1.96 x 0.025 = 0.098
    assert c.high - c.low == pytest.approx(0.1, abs=0.02)


def test_one_seed_matches_scipy_percentile_bootstrap():
    from scipy.stats import bootstrap

    ok = _bern(0.3, 250, 11)
    mine = bootstrap_ci(ok, n_boot=8000, seed=5, level=0.9)
    ref = bootstrap((ok,), np.mean, n_resamples=8000, method="percentile", confidence_level=0.9,
                    random_state=np.random.default_rng(123)).confidence_interval
    assert mine.low == pytest.approx(ref.low, abs=0.008) and mine.high == pytest.approx(ref.high, abs=0.008)
    assert bootstrap_ci(ok[None, :], n_boot=500) == bootstrap_ci(ok, n_boot=500)  # 1-D is one seed


def test_paired_is_narrower_than_unpaired_for_correlated_units():
    a = _bern(0.5, (2, 300), 2)
    flip = _bern(0.1, (2, 300), 3).astype(bool)
    b = np.where(flip, 1.0 - a, a)  # b agrees with a on ~90 % of the instances
    p = paired_ci(a, b)
    assert p.mean == pytest.approx(b.mean() - a.mean()) and p.low <= p.mean <= p.high
    d = bootstrap_means(b, seed=1) - bootstrap_means(a, seed=2)  # independent resampling of each
    lo, hi = np.quantile(d, [0.025, 0.975])
    assert (p.high - p.low) < 0.6 * (hi - lo)


def test_hierarchical_is_wider_than_instance_only_when_seeds_disagree():
    ok = np.stack([_bern(q, 300, i) for i, q in enumerate((0.3, 0.5, 0.7))])
    hier = bootstrap_ci(ok)
    inst = bootstrap_ci(ok.mean(axis=0))  # the seeds fixed: the instances alone resampled
    assert hier.mean == pytest.approx(inst.mean)
    assert (hier.high - hier.low) > 2 * (inst.high - inst.low)


def test_deterministic_for_a_seed_and_bad_input():
    ok = _bern(0.5, (3, 80), 4)
    assert bootstrap_means(ok, 300, seed=9).tobytes() == bootstrap_means(ok, 300, seed=9).tobytes()
    assert bootstrap_means(ok, 300, seed=9).tobytes() != bootstrap_means(ok, 300, seed=10).tobytes()
    # the first replicates do not depend on how many are drawn
    np.testing.assert_array_equal(bootstrap_means(ok, 1000, seed=9)[:300], bootstrap_means(ok, 300, seed=9))
    with pytest.raises(ValueError, match="same seeds and instances"):
        paired_ci(ok, ok[:, :10])
    with pytest.raises(ValueError, match="NaN"):
        bootstrap_ci([0.0, np.nan])
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_ci(np.zeros((2, 0)))
    with pytest.raises(ConfigError, match="n_boot"):
        bootstrap_ci(ok, n_boot=0)
    with pytest.raises(ConfigError, match="level"):
        bootstrap_ci(ok, level=95)


# ------------------------------------------------------------------ unit records

OBJS = {1: False, 5: False, 10: True}  # obj_id -> symmetric (ADI)


def _record(seed, oks, kp="fps", kind="heuristic", mode="siso", scheme="offset", test="synth", ar=0.5):
    """A unit record: oks maps obj_id -> list of 0/1 outcomes (one per instance, scene 0, image = index)."""
    inst = [{"scene_id": 0, "im_id": i, "obj_id": o, "gt_id": 0, "err_mm": 1.0 if v else 99.0, "diameter_mm": 100.0,
             "symmetric": OBJS[o], "ok": bool(v)} for o, vs in oks.items() for i, v in enumerate(vs)]
    base = {"scheme": scheme, "keypoints": kp, "kind": kind, "mode": mode, "test": test, "num_keypoints": 9,
            "train_s": 10.0 + seed}
    allok = [v for vs in oks.values() for v in vs]
    rows = [{**base, "obj_id": "all", "add_s": float(np.mean(allok)), "ar": ar, "kp_err_mm": 3.0,
             "segments": len(allok), "targets": len(allok), "pose_found": 1.0}]
    for o, vs in oks.items():
        rows.append({**base, "obj_id": o, "add_s": float(np.mean(vs)), "add_s_auc": 0.1 * o, "ar": ar + 0.01 * o,
                     "kp_err_mm": float(o), "segments": len(vs), "targets": len(vs), "pose_found": 1.0})
    return {"unit": f"{test}__{scheme}__{kp}__{mode}__s{seed}", "rows": rows, "instances": inst, "seed": seed}


def _oks(seed, p=(0.5, 0.6, 0.3), n=(40, 20, 30)):
    return {o: _bern(q, k, seed * 10 + o).tolist() for (o, q, k) in zip(OBJS, p, n)}


def test_pool_seeds_rows():
    recs = [_record(s, _oks(s), ar=0.4 + 0.2 * (s == 2)) for s in (2, 0)]
    for r in recs:
        for row in r["rows"]:
            row.update(seed=r["seed"], unit=r["unit"])
    rows = pool_seeds(recs)
    assert all("seed" not in r and r["unit"] is None for r in rows)  # differing strings: None
    assert [r["obj_id"] for r in rows] == ["all", "all_nosym", 1, 5, 10]
    allr, nosym = rows[0], rows[1]
    tab = outcome_table(recs)
    assert tab.ok.shape == (2, 90) and tab.seeds == [0, 2]
    assert allr["seeds"] == [0, 2] and allr["add_s"] == pytest.approx(tab.ok.mean())
    assert allr["add_s"] == pytest.approx(np.mean([r["rows"][0]["add_s"] for r in recs]))  # same instances per seed
    assert allr["ar"] == pytest.approx(0.5) and allr["train_s"] == pytest.approx(11.0)  # numbers averaged
    assert allr["scheme"] == "offset" and allr["targets"] == 90 and isinstance(allr["targets"], int)
    lo, hi = allr["add_s_ci95"]
    assert lo < allr["add_s"] < hi
    assert (lo, hi) == tuple(bootstrap_ci(tab.ok)[1:])
    for r in rows[2:]:
        mine = tab.ok[:, tab.obj_ids == r["obj_id"]]
        assert r["add_s"] == pytest.approx(mine.mean()) and r["add_s_ci95"] == list(bootstrap_ci(mine)[1:])
    # the non-symmetric pool: objects 1 and 5 (60 instances); AR weighted by targets, kp error by segments
    ns = tab.ok[:, ~tab.symmetric]
    assert nosym["objects"] == [1, 5] and nosym["targets"] == 60 and ns.shape == (2, 60)
    assert nosym["add_s"] == pytest.approx(ns.mean()) and nosym["add_s_ci95"] == list(bootstrap_ci(ns)[1:])
    assert nosym["ar"] == pytest.approx(((0.5 + 0.01) * 40 + (0.5 + 0.05) * 20) / 60)
    assert nosym["kp_err_mm"] == pytest.approx((1 * 40 + 5 * 20) / 60)
    assert nosym["add_s_auc"] == pytest.approx(0.3) and nosym["train_s"] == allr["train_s"]
    json.dumps(rows, allow_nan=False)
    assert pool_seeds(recs) == rows  # deterministic
    one = pool_seeds(recs[:1])
    assert one[0]["seeds"] == [2] and one[0]["add_s"] == recs[0]["rows"][0]["add_s"]
    assert pool_all(recs + [_record(0, _oks(0), kp="keygnet", kind="keygnet")])[:5] == rows


def test_pool_seeds_refuses_mixed_or_incomplete_records():
    a = _record(0, _oks(0))
    with pytest.raises(DataError, match="different units"):
        pool_seeds([a, _record(1, _oks(1), mode="mimo")])
    with pytest.raises(DataError, match="not the same ones"):
        pool_seeds([a, _record(1, _oks(1, n=(40, 20, 29)))])
    with pytest.raises(DataError, match="given twice"):
        pool_seeds([a, a])
    with pytest.raises(DataError, match="no ADD\\(S\\) instances"):
        pool_seeds([{k: v for k, v in a.items() if k != "instances"}])


def test_contrasts_rows():
    recs = []
    for s in (0, 1):
        for mode, pa, pb in (("siso", 0.5, 0.7), ("mimo", 0.3, 0.65)):
            recs.append(_record(s, _oks(s, p=(pa,) * 3), mode=mode))
            recs.append(_record(s, _oks(s + 7, p=(pb,) * 3), kp="keygnet", kind="keygnet", mode=mode))
    rows = contrasts(recs, [("heuristic", "keygnet"), ContrastSpec("fps", "fps", "mimo", "siso")])
    pooled = [r for r in rows if r["obj_id"] == "all"]
    assert [(r["mode"], r["a"], r["b"]) for r in pooled] == [("siso", "fps", "keygnet"), ("mimo", "fps", "keygnet"),
                                                             ("siso-mimo", "fps", "fps")]
    assert [r["obj_id"] for r in rows[:5]] == ["all", "all_nosym", 1, 5, 10]
    pa = pool_seeds([r for r in recs if r["unit"].endswith("fps__siso__s0") or r["unit"].endswith("fps__siso__s1")])
    pb = pool_seeds([r for r in recs if "keygnet__siso" in r["unit"]])
    for r, a, b in zip(rows[:5], pa, pb):
        assert r["obj_id"] == a["obj_id"] == b["obj_id"]
        assert r["a_add_s"] == pytest.approx(a["add_s"]) and r["b_add_s"] == pytest.approx(b["add_s"])
        assert r["diff"] == pytest.approx(b["add_s"] - a["add_s"])
        assert r["ci95"][0] <= r["diff"] <= r["ci95"][1]
        assert r["seeds"] == [0, 1] and r["a_kind"] == "heuristic" and r["b_kind"] == "keygnet"
    assert [r["n_instances"] for r in rows[:5]] == [90, 60, 40, 20, 30]
    gap = pooled[2]
    assert (gap["mode_a"], gap["mode_b"]) == ("mimo", "siso") and gap["diff"] > 0
    json.dumps(rows, allow_nan=False)
    # a unit against an identical copy: diff 0, interval [0, 0]
    same = contrasts([recs[0], dict(recs[0], rows=[dict(r, keypoints="copy") for r in recs[0]["rows"]])],
                     [("fps", "copy")])
    assert all(r["diff"] == 0.0 and r["ci95"] == [0.0, 0.0] for r in same)


def test_contrasts_pair_the_common_seeds_and_instances():
    a = [_record(s, _oks(s)) for s in (0, 1, 2)]
    b = [_record(s, _oks(s + 5, n=(40, 20, 25)), kp="keygnet", kind="keygnet") for s in (1, 2, 3)]
    rows = contrasts(a + b, [("fps", "keygnet")])
    assert rows[0]["seeds"] == [1, 2] and rows[0]["n_instances"] == 85
    assert rows[-1]["obj_id"] == 10 and rows[-1]["n_instances"] == 25
    assert contrasts(a, [("fps", "keygnet")]) == []  # b missing: no row
    with pytest.raises(DataError, match="share no training seed"):
        contrasts(a + [_record(9, _oks(9), kp="keygnet", kind="keygnet")], [("fps", "keygnet")])
    far = _record(1, _oks(1), kp="keygnet", kind="keygnet")
    for r in far["instances"]:
        r["scene_id"] = 3
    with pytest.raises(DataError, match="share no test instance"):
        contrasts(a + [far], [("fps", "keygnet")])
    with pytest.raises(ConfigError, match="both modes"):
        contrasts(a, [ContrastSpec("fps", "fps", "mimo")])


def test_gap_contrasts():
    recs = []
    for s in (0, 1):
        for mode, pa, pb in (("siso", 0.6, 0.7), ("mimo", 0.3, 0.65)):
            recs.append(_record(s, _oks(s + (mode == "mimo"), p=(pa,) * 3), mode=mode))
            recs.append(_record(s, _oks(s + 5 + (mode == "mimo"), p=(pb,) * 3), kp="keygnet", kind="keygnet",
                                mode=mode))
    rows = gap_contrasts(recs, [("heuristic", "keygnet")])
    assert [r["obj_id"] for r in rows] == ["all", "all_nosym", 1, 5, 10]
    tab = {(kp, m): outcome_table([r for r in recs if f"__{kp}__{m}__" in r["unit"]]).ok
           for kp in ("fps", "keygnet") for m in ("siso", "mimo")}
    ga, gb = tab["fps", "siso"] - tab["fps", "mimo"], tab["keygnet", "siso"] - tab["keygnet", "mimo"]
    r = rows[0]
    assert (r["statistic"], r["mode"], r["a"], r["b"], r["seeds"], r["n_instances"]) == \
        ("gap", "siso-mimo", "fps", "keygnet", [0, 1], 90)
    assert r["a_gap"] == pytest.approx(ga.mean()) and r["b_gap"] == pytest.approx(gb.mean())
    assert r["diff"] == pytest.approx(gb.mean() - ga.mean()) and r["diff"] < 0  # keygnet narrows the gap here
    assert r["ci95"] == list(bootstrap_ci(gb - ga)[1:]) and r["ci95"][0] <= r["diff"] <= r["ci95"][1]
    # the same as the two gaps' paired contrasts under the same draws
    gaps = contrasts(recs, [ContrastSpec("fps", "fps", "mimo", "siso"), ContrastSpec("keygnet", "keygnet", "mimo",
                                                                                       "siso")])
    assert [g["diff"] for g in gaps if g["obj_id"] == "all"] == pytest.approx([r["a_gap"], r["b_gap"]])
    # identical sets: no change, interval [0, 0]; a unit missing: no row
    twin = [dict(x, rows=[dict(y, keypoints="twin", kind="twin") for y in x["rows"]]) for x in recs
            if "__fps__" in x["unit"]]
    same = gap_contrasts(recs + twin, [("fps", "twin")])
    assert all(x["diff"] == 0.0 and x["ci95"] == [0.0, 0.0] for x in same) and len(same) == 5
    assert gap_contrasts([x for x in recs if "keygnet__mimo" not in x["unit"]], [("heuristic", "keygnet")]) == []
    json.dumps(rows, allow_nan=False)

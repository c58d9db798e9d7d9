"""keygnet bench: the tiny preset end to end (rows, keys, tables, plots, ranges) and resume without retraining."""

from __future__ import annotations

import json
import math

import pytest

from keygnet.bench import get_preset, run_bench
from keygnet.bench.report import gap_table, markdown_report, per_object_table, summary_table
from keygnet.cli import main as cli_main
from keygnet.errors import ConfigError
from keygnet.pose.schemes import get_scheme

# the tests of the tiny bench run share one worker (`make test` runs pytest with --dist loadgroup): the run takes
# minutes and is a per-worker fixture, computed once per worker that runs one of its tests
pytestmark = pytest.mark.xdist_group("tiny_run")

REQUIRED = ("scheme", "keypoints", "mode", "obj_id", "add_s", "add_s_auc", "ar", "kp_err_mm", "train_s")


@pytest.mark.slow
def test_tiny_rows_tables_and_plots(tiny_run):
    out = tiny_run
    rows = json.loads((out / "results.json").read_text())
    preset = get_preset("tiny")
    objs = sorted(int(o) for o in preset.data.objects)
    synth = [r for r in rows if r.get("test", "synth") == "synth"]
    # every scheme x keypoint set x mode has a pooled row and one row per object
    for scheme in ("radial", "offset", "vector"):
        heur = get_scheme(scheme).heuristic
        for kp in (heur, "keygnet", "keygnet-shared", "keygnet-tight", "optimize"):
            pooled = [r for r in synth if (r["scheme"], r["keypoints"], r["mode"], r["obj_id"]) ==
                      (scheme, kp, "oracle", "all")]
            assert len(pooled) == 1, (scheme, kp)
            assert pooled[0]["num_keypoints"] == get_scheme(scheme).num_keypoints + (scheme != "radial")
        for kp in (heur, "keygnet"):
            for mode in ("siso", "mimo"):
                sel = [r for r in synth if (r["scheme"], r["keypoints"], r["mode"]) == (scheme, kp, mode)]
                assert sorted(str(r["obj_id"]) for r in sel) == sorted(["all", "all_nosym", *map(str, objs)]), \
                    (scheme, kp, mode)
                pooled = next(r for r in sel if r["obj_id"] == "all")
                assert pooled["train_s"] > 0 and pooled["steps"] > 0
                # pooled over the preset's two training seeds, with an interval that holds the estimate
                assert pooled["seeds"] == [0, 1] and pooled["design"] == "paired"
                lo, hi = pooled["add_s_ci95"]
                assert 0.0 <= lo <= pooled["add_s"] <= hi <= 1.0
    for r in rows:
        for k in REQUIRED:
            assert k in r, k
        for k in ("add_s", "add_s_auc", "ar"):
            assert r[k] is not None and 0.0 <= r[k] <= 1.0 and math.isfinite(r[k]), (k, r)
        assert r["kp_err_mm"] is None or (math.isfinite(r["kp_err_mm"]) and r["kp_err_mm"] >= 0)
        assert r["train_s"] is not None and r["train_s"] >= 0
    # the oracle recovers most poses with offset votes (sanity of the whole chain: keypoints, voting, metrics)
    off = next(r for r in synth if (r["scheme"], r["keypoints"], r["mode"], r["obj_id"]) ==
               ("offset", "fps", "oracle", "all"))
    assert off["add_s"] > 0.8
    md = (out / "results.md").read_text()
    for needle in ("Summary (pooled over objects)", "SISO − MIMO gap", "radial: ADD(S) per object",
                   "offset: ADD(S) per object", "vector: ADD(S) per object", "| ape (1) |", "Learned vs heuristic"):
        assert needle in md, needle
    for name in ("add_s_per_object.png", "training_curves.png"):
        assert (out / name).stat().st_size > 1000
    # the learned keypoints are cached as keypoint JSON
    for scheme in ("radial", "offset", "vector"):
        for kp in (get_scheme(scheme).heuristic, "keygnet", "keygnet-shared", "optimize"):
            assert (out / "keypoints" / f"{scheme}_{kp}.json").is_file()
    # a BOP CSV per unit: 15 oracle units; 12 paired network units x 2 seeds; offset MIMO's 2 sets confirmed by
    # dedicated networks x 2 seeds; every network unit's poses again after ICP
    assert len(list((out / "estimates").glob("synth__*.csv"))) == 15 + 2 * (24 + 4)
    icp = [r for r in synth if (r["scheme"], r["keypoints"], r["mode"], r["obj_id"]) ==
           ("offset", "fps+icp", "siso", "all")]
    assert len(icp) == 1 and icp[0]["refinement"] == "icp" and icp[0]["seeds"] == [0, 1]
    # one paired network per scheme, mode and seed votes for both sets; the confirming ones are dedicated
    nets = sorted(p.name for p in (out / "nets").iterdir())
    assert "synth__offset__paired__mimo__paired__t1" in nets and "synth__offset__fps__mimo__confirm__t0" in nets
    assert len([n for n in nets if not n.endswith("__refiner")]) == 3 * 2 * 2 + 2 * 2
    # every vote network has its refiner; the rows keep the first network's ADD(S)
    assert sorted(n for n in nets if n.endswith("__refiner")) == sorted(f"{n}__refiner" for n in nets
                                                                          if not n.endswith("__refiner"))
    assert all(0.0 <= r["add_s_stage1"] <= 1.0 for r in synth
               if r["mode"] != "oracle" and r["obj_id"] == "all" and "refinement" not in r)
    ded = [r for r in synth if r["keypoints"] == "fps/dedicated" and r["obj_id"] == "all"]
    assert len(ded) == 1 and ded[0]["mode"] == "mimo" and ded[0]["design"] == "confirm"
    assert ded[0]["kind"] == "heuristic/dedicated" and icp[0]["kind"] == "heuristic+icp"
    # the dedicated (constant-lr) networks report the times to fractions of their set's constant-vote floor
    assert ded[0]["baseline_err"] > 0 and ded[0]["val_err_rel"] > 0 and "time_to_90pct_floor_s" in ded[0]
    assert "Time to a validation error (constant lr)" in md
    assert all("baseline_err" not in r for r in synth if r.get("design") == "paired")
    # a contrast never pairs rows of different designs or refinements
    assert all(("+icp" in c["a"]) == ("+icp" in c["b"]) and ("/dedicated" in c["a"]) == ("/dedicated" in c["b"])
               for c in json.loads((out / "contrasts.json").read_text()))
    # contrasts: every learned net set against the heuristic, paired over instances and seeds; its difference is
    # the difference of the pooled rows (the same instances and seeds on both sides)
    con = json.loads((out / "contrasts.json").read_text())
    idx = {(r.get("test"), r["scheme"], r["keypoints"], r["mode"], str(r["obj_id"])): r for r in rows}
    for c in con:
        assert set(c) >= {"scheme", "mode", "a", "b", "test", "obj_id", "diff", "ci95"}
        assert c["ci95"][0] <= c["diff"] <= c["ci95"][1]
        if c["obj_id"] == "all" and c["statistic"] == "add_s":
            want = idx[(c["test"], c["scheme"], c["b"], c["mode_b"], "all")]["add_s"] - \
                idx[(c["test"], c["scheme"], c["a"], c["mode_a"], "all")]["add_s"]
            assert c["diff"] == pytest.approx(want, abs=1e-9)
    assert any(c["statistic"] == "gap" and (c["a"], c["b"]) == ("fps", "keygnet") for c in con)
    assert any(c["mode"] == "siso-mimo" and c["a"] == c["b"] == "bbox" for c in con)
    assert {(c["scheme"], c["mode"], c["a"], c["b"]) for c in con if c["test"] == "synth" and c["obj_id"] == "all"} \
        >= {("offset", "mimo", "fps", "keygnet"), ("radial", "siso", "bbox", "keygnet"),
            ("offset", "mimo", "fps/dedicated", "keygnet/dedicated"), ("vector", "siso", "fps+icp", "keygnet+icp")}


@pytest.mark.slow
def test_tiny_resumes_without_retraining(tiny_run):
    out = tiny_run
    before = json.loads((out / "results.json").read_text())
    ckpts = {p: p.stat().st_mtime_ns for p in (out / "nets").rglob("checkpoint.pt")}
    kps = {p: p.stat().st_mtime_ns for p in (out / "keypoints").glob("*.json")}
    assert ckpts and kps
    # a run killed after training but before scoring one unit: that unit is scored again, nothing retrains
    (out / "units" / "synth__offset__fps__mimo__paired__t1.json").unlink()
    res = run_bench(out, get_preset("tiny"), progress=False)
    assert res.computed == ["synth__offset__fps__mimo__paired__t1", "synth__offset__fps__mimo__paired__t1__icp"]
    assert res.trained == []
    assert {p: p.stat().st_mtime_ns for p in ckpts} == ckpts
    assert {p: p.stat().st_mtime_ns for p in kps} == kps
    after = json.loads((out / "results.json").read_text())
    key = lambda r: (r.get("test"), r["scheme"], r["keypoints"], r["mode"], str(r["obj_id"]))  # noqa: E731
    b = {key(r): r for r in before}
    a = {key(r): r for r in after}
    assert a.keys() == b.keys()
    for k in a:  # deterministic: the re-scored unit gives the same numbers
        for m in ("add_s", "add_s_auc", "ar"):
            assert a[k][m] == pytest.approx(b[k][m]), (k, m)
    # a second full run computes nothing
    res = run_bench(out, get_preset("tiny"), progress=False)
    assert res.computed == [] and res.trained == []
    # fewer training seeds: nothing is computed, and the report pools the seeds given
    fewer = get_preset("tiny", train_seeds=(0,))
    assert len(get_preset("tiny").seeds) > 1
    res = run_bench(out, fewer, progress=False)
    assert res.computed == [] and res.trained == [] and res.missing == []
    assert {tuple(r["seeds"]) for r in json.loads((out / "results.json").read_text())
            if r["mode"] != "oracle"} == {(0,)}
    run_bench(out, get_preset("tiny"), progress=False)  # and back: the folder's units of every seed
    assert {tuple(r["seeds"]) for r in json.loads((out / "results.json").read_text())
            if r["mode"] != "oracle"} == {tuple(get_preset("tiny").seeds)}
    # another preset into the same folder is refused
    with pytest.raises(ConfigError):
        run_bench(out, get_preset("tiny", seed=1), progress=False)


@pytest.mark.slow
def test_report_only_reports_the_finished_units_and_computes_nothing(tiny_run, tmp_path, capsys):
    import shutil

    from keygnet.cli import main

    out = tmp_path / "tiny"
    shutil.copytree(tiny_run, out)
    before = json.loads((out / "results.json").read_text())
    stamps = {p: p.stat().st_mtime_ns for p in (out / "nets").rglob("*.pt")}
    gone = sorted(p.name[:-5] for p in (out / "units").glob("synth__radial__*__mimo__*.json"))
    assert gone
    for name in gone:
        (out / "units" / f"{name}.json").unlink()
    res = run_bench(out, get_preset("tiny"), progress=False, report_only=True)
    assert res.computed == [] and res.trained == []
    assert sorted(res.missing) == sorted(n for n in gone if not n.endswith("__icp"))
    assert not any((out / "units" / f"{n}.json").exists() for n in gone)  # nothing was scored again
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert "(PARTIAL)" in (out / "results.md").read_text().splitlines()[0]
    after = json.loads((out / "results.json").read_text())
    key = lambda r: (r.get("test"), r["scheme"], r["keypoints"], r["mode"], str(r["obj_id"]))  # noqa: E731
    b = {key(r): r for r in before}
    a = {key(r): r for r in after}
    # the missing units' rows are gone; every other row is the full run's
    assert not any(k[0] == "synth" and k[1] == "radial" and k[3] == "mimo" for k in a)
    assert any(k[0] == "synth" and k[1] == "radial" and k[3] == "mimo" for k in b)
    for k in a:
        assert a[k]["add_s"] == pytest.approx(b[k]["add_s"]), k
    # the CLI says so; a folder without a run is one line, exit 2
    assert main(["bench", "--preset", "tiny", "--out", str(out), "--report-only", "--quiet"]) == 0
    assert "PARTIAL: " in capsys.readouterr().out
    assert main(["bench", "--preset", "tiny", "--out", str(tmp_path / "empty"), "--report-only", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no benchmark run to report" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "empty").exists()


@pytest.mark.slow
def test_tiny_units_in_parallel_processes(tiny_run, tmp_path):
    """--workers 2 runs the (scheme, mode, seed) groups in spawned processes: the same units and rows as one process
    (up to the float order of another thread count), each network trained once, by the worker that needs it."""
    import shutil

    out = tmp_path / "tiny"
    shutil.copytree(tiny_run, out)
    before = json.loads((out / "results.json").read_text())
    gone = sorted(p.name[:-5] for p in (out / "units").glob("*__offset__*.json"))
    for name in gone:
        (out / "units" / f"{name}.json").unlink()
    nets = sorted(p.name for p in (out / "nets").glob("synth__offset__*") if not p.name.endswith("__refiner"))
    for p in (out / "nets").glob("synth__offset__*"):
        shutil.rmtree(p)
    assert gone and nets
    res = run_bench(out, get_preset("tiny"), progress=False, workers=2)
    assert sorted(res.computed) == gone
    assert sorted(res.trained) == nets
    assert res.missing == []  # every unit done: the report is complete, not titled PARTIAL
    assert "PARTIAL" not in (out / "results.md").read_text().splitlines()[0]
    after = json.loads((out / "results.json").read_text())
    key = lambda r: (r.get("test"), r["scheme"], r["keypoints"], r["mode"], str(r["obj_id"]))  # noqa: E731
    b = {key(r): r for r in before}
    a = {key(r): r for r in after}
    assert a.keys() == b.keys()
    for k in a:
        for m in ("add_s", "add_s_auc", "ar", "kp_err_mm", "test_vote_err"):
            if b[k].get(m) is None:
                assert a[k].get(m) is None, (k, m)
            else:
                assert a[k].get(m) == pytest.approx(b[k][m], rel=1e-5, abs=1e-9), (k, m)


def _task(out, preset, group, threads):
    return [f"{group[0]}-{group[1]}-{group[2]}"], [f"net-{group[0]}"] if group[1] != "oracle" else []


def test_run_groups_workers_die_with_the_parent_and_results_come_in_group_order(monkeypatch, tmp_path):
    """The pool's workers ask to be killed with the parent (keygnet.procs.die_with_parent: a killed run leaves none
    writing on), get the preset's threads, and the groups' results come back costliest group first."""
    import concurrent.futures as cf

    from keygnet.bench import parallel
    from keygnet.procs import die_with_parent

    seen = {}

    class Inline(cf.Executor):
        def __init__(self, **kw):
            seen.update(kw)

        def submit(self, fn, *args):
            f = cf.Future()
            f.set_result(fn(*args))
            seen.setdefault("threads", args[-1])
            return f

    monkeypatch.setattr(parallel.cf, "ProcessPoolExecutor", Inline)
    p = get_preset("small")
    comp, trained = parallel.run_groups(_task, tmp_path, p, [("radial", "oracle", None), ("offset", "siso", 0),
                                                              ("offset", "mimo", 0)], 2, progress=False)
    assert seen["initializer"] is die_with_parent and seen["max_workers"] == 2 and seen["threads"] == 1
    assert comp == ["offset-mimo-0", "offset-siso-0", "radial-oracle-None"]
    assert trained == ["net-offset", "net-offset"]


def test_group_order_costliest_first():
    from keygnet.bench.parallel import group_order, worker_threads

    p = get_preset("small")
    groups = [(s, m, None if m == "oracle" else 0) for s in ("radial", "offset", "vector")
              for m in ("oracle", "siso", "mimo")]
    order = group_order(p, groups)
    assert order[0] == ("offset", "mimo", 0)  # the one with the confirming networks
    assert [g[1] for g in order[:3]] == ["mimo"] * 3 and [g[1] for g in order[-3:]] == ["oracle"] * 3
    v = group_order(get_preset("verdict"), [("radial", "mimo", s) for s in (2, 0, 1)] + [("offset", "mimo", 1)])
    assert v == [("offset", "mimo", 1), ("radial", "mimo", 0), ("radial", "mimo", 1), ("radial", "mimo", 2)]
    assert sorted(order) == sorted(groups)
    assert worker_threads(p, 2) == 1 and worker_threads(p.with_overrides(num_threads=0), 1) >= 1


def _rows():
    rows = []
    for mode, val in (("siso", 0.6), ("mimo", 0.4), ("oracle", 0.9)):
        for kp, kind, d in (("fps", "heuristic", 0.0), ("keygnet", "keygnet", 0.1)):
            for o in ("all", 1, 5):
                rows.append({"test": "synth", "scheme": "offset", "keypoints": kp, "kind": kind, "mode": mode,
                             "obj_id": o, "add_s": val + d, "add_s_auc": 0.5, "ar": 0.5, "kp_err_mm": 3.0,
                             "train_s": 1.0})
    return rows


def test_report_tables_layout():
    rows = _rows()
    t = per_object_table(rows, "synth", "offset")
    lines = t.splitlines()
    assert lines[0].startswith("| object | SISO fps | SISO keygnet | MIMO fps | MIMO keygnet | ORACLE fps")
    assert [l.split("|")[1].strip() for l in lines[2:]] == ["ape (1)", "can (5)", "all (pooled)"]
    assert "**70.0**" in lines[2] and "60.0" in lines[2]  # best per mode in bold
    g = gap_table(rows, "synth")
    assert "| offset | fps | 60.0 | 40.0 | 20.0 |" in g
    assert "| offset | keygnet | 70.0 | 50.0 | 20.0 |" in g
    s = summary_table(rows, "synth")
    assert s.count("\n") == 1 + 6
    md = markdown_report(rows, "tiny", 0, "keygnet bench --preset tiny")
    assert "keygnet wins against fps" in md


def test_presets():
    assert get_preset("small").data.seed == 0 and get_preset("small", seed=3).data.seed == 3
    assert get_preset("tiny", schemes=("vector", "radial")).schemes == ("radial", "vector")
    assert get_preset("small", train_seeds=(0, 1, 2)).seeds == (0, 1, 2)
    assert get_preset("verdict").seeds == (0, 1, 2)
    assert get_preset("small").refiner_iterations_of("radial") == 1
    assert get_preset("small").refiner_iterations_of("offset") == 4
    with pytest.raises(ConfigError, match="refiner_iterations_by_scheme"):
        get_preset("small").with_overrides(refiner_iterations_by_scheme={"nope": 1})
    with pytest.raises(ConfigError, match="refiner_iterations_by_scheme"):
        get_preset("small").with_overrides(refiner_iterations_by_scheme={"radial": 0})
    with pytest.raises(ConfigError, match="seeds"):
        get_preset("small").with_overrides(seeds=(1, 1))
    with pytest.raises(ConfigError, match="net_sets"):
        get_preset("small").with_overrides(net_sets=("heuristic", "nope"))
    with pytest.raises(ConfigError):
        get_preset("huge")
    with pytest.raises(ConfigError):
        get_preset("tiny", schemes=("nope",))


def test_prepare_real_lmo_names_dataset_and_segments(tmp_path):
    from keygnet.bench.runner import prepare_real_lmo

    real = prepare_real_lmo(tmp_path, get_preset("tiny"), progress=False)
    assert real.dataset.root == tmp_path / "real_lmo" and len(real.segments) > 0
    assert set(real.segments.object_ids) <= set(real.dataset.obj_ids)
    again = prepare_real_lmo(tmp_path, get_preset("tiny"), progress=False)  # from the cache
    assert len(again.segments) == len(real.segments)


def test_contrasts_put_the_selected_set_against_every_learned_set():
    """bench_contrasts: with the selected kind in a preset, contrasts.json has selected − KeyGNet beside selected −
    heuristic (a set that could replace either is judged against both); without it, only the heuristic pairs."""
    import dataclasses

    import numpy as np

    from keygnet.bench.runner import bench_contrasts

    def record(kp, kind, mode, seed, p):
        oks = (np.random.default_rng(seed * 100 + len(kp)).random(40) < p).tolist()
        inst = [{"scene_id": 0, "im_id": i, "obj_id": 1, "gt_id": 0, "err_mm": 1.0 if v else 99.0,
                 "diameter_mm": 100.0, "symmetric": False, "ok": bool(v)} for i, v in enumerate(oks)]
        base = {"scheme": "radial", "keypoints": kp, "kind": kind, "mode": mode, "test": "synth"}
        rows = [{**base, "obj_id": o, "add_s": float(np.mean(oks)), "ar": 0.5} for o in ("all", 1)]
        return {"unit": f"synth__radial__{kp}__{mode}__dedicated__t{seed}", "rows": rows, "instances": inst,
                "seed": seed}

    recs = [record(kp, kind, mode, s, p) for s in (0, 1) for mode in ("siso", "mimo")
            for kp, kind, p in (("bbox", "heuristic", 0.2), ("keygnet", "keygnet", 0.2), ("selected", "selected", 0.6))]
    preset = dataclasses.replace(get_preset("select"), schemes=("radial",))
    pairs = {(r["a"], r["b"], r["mode"]) for r in bench_contrasts(recs, preset) if r["obj_id"] == "all"}
    for mode in ("siso", "mimo"):
        assert {("bbox", "keygnet", mode), ("bbox", "selected", mode), ("keygnet", "selected", mode)} <= pairs
    plain = dataclasses.replace(preset, net_sets=("heuristic", "keygnet"), oracle_sets=("heuristic", "keygnet"))
    pairs = {(r["a"], r["b"]) for r in bench_contrasts([r for r in recs if r["rows"][0]["kind"] != "selected"], plain)}
    assert ("keygnet", "selected") not in pairs and ("bbox", "keygnet") in pairs

"""keygnet.bench.selected: the bank network, the subset chosen on the validation split, the set's units, resume."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from keygnet.bench import get_preset, run_bench
from keygnet.bench.data import prepare_data
from keygnet.bench.layout import RunLayout
from keygnet.bench.selected import selection_costs, uses_selected
from keygnet.errors import ConfigError
from keygnet.fileio import read_json

# the tests of the tiny bench run share one worker (`make test` runs pytest with --dist loadgroup): the run takes
# minutes and is a per-worker fixture, computed once per worker that runs one of its tests
pytestmark = pytest.mark.xdist_group("tiny_run")


def _preset():
    return get_preset("tiny", schemes=("offset",)).with_overrides(
        net_sets=("heuristic", "selected"), oracle_sets=("heuristic", "selected"), confirm=(), paired=False,
        modes=("mimo",), seeds=(0,), real_lmo=False, icp=False, refiner=None, select={"beam": 2}, num_threads=1)


def _copy_data(src, out, sets=("offset_fps",)):
    """The tiny run's data and some of its keypoint sets, into a new run folder (the same data settings)."""
    out.mkdir(parents=True)
    for name in ("dataset", "dataset_test"):
        shutil.copytree(src / name, out / name)
    for p in src.glob("segments_*.npz"):
        shutil.copy(p, out / p.name)
    (out / "keypoints").mkdir()
    for name in sets:
        shutil.copy(src / "keypoints" / f"{name}.json", out / "keypoints" / f"{name}.json")


@pytest.fixture(scope="module")
def selected_run(tiny_run, tmp_path_factory):
    """The tiny preset's data (copied from the tiny run: the same data settings) with the selected set."""
    import torch

    out = tmp_path_factory.mktemp("bench_selected") / "run"
    _copy_data(tiny_run, out)
    threads = torch.get_num_threads()
    try:
        res = run_bench(out, _preset(), progress=False)
    finally:
        torch.set_num_threads(threads)  # the preset's one thread is the run's, not the test session's
    return out, res


@pytest.mark.slow
def test_selected_set_is_the_library_selection_on_the_bank_networks_validation_votes(selected_run):
    from keygnet.bop.dataset import BopDataset
    from keygnet.keypoints.bank import BankConfig, build_bank
    from keygnet.keypoints.io import load_keypoints
    from keygnet.pose.pipeline import PipelineConfig, tiebreak_model_points
    from keygnet.pose.regressor import VoteRegressor
    from keygnet.pose.selection import SelectConfig, select_subsets, vote_bank
    from keygnet.pose.vote_targets import model_centres, scheme_keypoints

    out, res = selected_run
    preset = _preset()
    assert any(n.startswith("bank__offset__mimo__t0") for n in (p.name for p in (out / "nets").iterdir()))
    kp = load_keypoints(out / "keypoints" / "offset_selected.json")
    data = prepare_data(out, preset.data, progress=False)
    ds = BopDataset(data.root)
    objs = sorted(int(o) for o in data.train.object_ids)
    trn, val = data.train.split(preset.val_fraction, preset.data.seed)
    # an independent recomputation: the bank rebuilt, the bank network's votes on the validation split, the search
    bank = build_bank(ds, objs, BankConfig(seed=0))
    for o in objs:
        idx = kp.params["indices"][str(o)]
        assert len(idx) == 8 and len(set(idx)) == 8
        np.testing.assert_allclose(kp.keypoints[o], bank.keypoints[o][idx], atol=1e-6)
        assert kp.params["families"][str(o)] == [bank.families[i] for i in idx]
    reg = VoteRegressor.load(RunLayout(out).bank_dir("offset", 0) / "regressor.pt")
    kps = scheme_keypoints(bank.keypoints, model_centres(ds.models_info), "offset")
    M = len(bank.families)
    voted = vote_bank(val, kps, reg, PipelineConfig(scheme="offset"), fixed=(M,))
    info = ds.models_info
    again = select_subsets(voted, tiebreak_model_points(ds, objs, preset.model_points, 0),
                           {o: float(info[o].diameter) for o in objs}, {o: bool(info[o].is_symmetric) for o in objs},
                           SelectConfig(num_keypoints=8, beam=2, seed=0))
    assert {str(o): again[o].indices.tolist() for o in objs} == kp.params["indices"]
    # the set's own networks and rows: retrained on the chosen set (not the bank network), oracle and MIMO
    assert (out / "nets" / "synth__offset__selected__mimo__dedicated__t0" / "regressor.pt").is_file()
    rows = json.loads((out / "results.json").read_text())
    got = {(r["keypoints"], r["mode"]) for r in rows if r["obj_id"] == "all" and r.get("test", "synth") == "synth"}
    assert {("selected", "mimo"), ("selected", "oracle"), ("fps", "mimo")} <= got
    con = json.loads((out / "contrasts.json").read_text())
    assert any(c["a"] == "fps" and c["b"] == "selected" and c["mode"] == "mimo" for c in con)
    costs = selection_costs(out, ["offset"])["offset"]
    assert costs["bank_train_s"] > 0 and costs["vote_s"] > 0 and costs["select_s"] > 0
    # what each set cost: the selection's parts, every set's networks and units, the selection's share of each
    table = {r["keypoints"]: r for r in json.loads((out / "selection_cost.json").read_text())}
    assert set(table) == {"fps", "selected"} and "selected" in (out / "selection_cost.md").read_text()
    assert table["selected"]["keypoints_s"] == pytest.approx(sum(costs.values()))
    hist = json.loads((out / "nets" / "synth__offset__selected__mimo__dedicated__t0" / "history.json").read_text())
    assert table["selected"]["train_s"] == pytest.approx(sum(h[-1]["elapsed_s"] for h in hist.values()))
    for r in table.values():
        assert r["eval_s"] > 0 and r["total_s"] == pytest.approx(r["keypoints_s"] + r["train_s"] + r["eval_s"])
    assert table["selected"]["share_of"]["fps"] == pytest.approx(sum(costs.values()) / table["fps"]["total_s"])


@pytest.mark.slow
def test_selected_set_resumes_without_retraining(selected_run):
    out, _ = selected_run
    path = out / "keypoints" / "offset_selected.json"
    before = path.read_bytes(), path.stat().st_mtime_ns
    res = run_bench(out, _preset(), progress=False)
    assert res.computed == [] and res.trained == []
    assert (path.read_bytes(), path.stat().st_mtime_ns) == before
    # a killed selection (the set's file gone, the bank network finished) selects again without retraining, the same
    ckpt = RunLayout(out).bank_dir("offset", 0) / "regressor.pt"
    t = ckpt.stat().st_mtime_ns
    path.unlink()
    run_bench(out, _preset(), progress=False)
    assert ckpt.stat().st_mtime_ns == t
    assert json.loads(path.read_text())["keypoints"] == json.loads(before[0])["keypoints"]


@pytest.mark.slow
def test_schemes_select_in_parallel_processes_as_in_one(selected_run, tiny_run, tmp_path):
    """workers 2: each scheme's selection in its own spawned process; offset's, from the same bank network, is the
    one the sequential run chose."""
    from keygnet.bench.selected import selected_sets
    from keygnet.bop.dataset import BopDataset
    from keygnet.pose.regressor import dataset_scale

    out, _ = selected_run
    par = tmp_path / "par"
    _copy_data(tiny_run, par, ("offset_fps", "vector_fps"))
    shutil.copytree(RunLayout(out).bank_dir("offset", 0), RunLayout(par).bank_dir("offset", 0))
    preset = _preset().with_overrides(schemes=("offset", "vector"))
    data = prepare_data(par, preset.data, progress=False)
    ds = BopDataset(data.root)
    objs = sorted(int(o) for o in data.train.object_ids)
    trn, val = data.train.split(preset.val_fraction, preset.data.seed)
    timings = {}
    sets = selected_sets(par, ds, trn, val, preset, objs, dataset_scale(ds.models_info, objs), progress=False,
                         timings=timings, workers=2)
    assert set(sets) == {("offset", "selected"), ("vector", "selected")} and set(timings) == {
        "offset_selected", "vector_selected"}
    a = json.loads((out / "keypoints" / "offset_selected.json").read_text())
    b = json.loads((par / "keypoints" / "offset_selected.json").read_text())
    assert a["params"]["indices"] == b["params"]["indices"]
    assert (RunLayout(par).bank_dir("vector", 0) / "regressor.pt").is_file()


@pytest.mark.slow
def test_baseline_sets_join_the_bank_and_are_kept_unless_beaten_on_the_held_out_segments(selected_run, tiny_run,
                                                                                         tmp_path):
    from keygnet.bench.selected import baseline_family, selected_sets
    from keygnet.bop.dataset import BopDataset
    from keygnet.keypoints.io import load_keypoints
    from keygnet.pose.regressor import dataset_scale

    out, _ = selected_run
    run = tmp_path / "guarded"
    _copy_data(tiny_run, run)
    preset = _preset().with_overrides(select={"beam": 2, "holdout": 0.3}, select_baselines=("heuristic",),
                                      val_fraction=0.5)
    data = prepare_data(run, preset.data, progress=False)
    ds = BopDataset(data.root)
    objs = sorted(int(o) for o in data.train.object_ids)
    trn, val = data.train.split(preset.val_fraction, preset.data.seed)
    scale = dataset_scale(ds.models_info, objs)
    fps = dict(load_keypoints(run / "keypoints" / "offset_fps.json").keypoints)
    # a bank network trained on the bank without the baseline's family is refused, not reused
    shutil.copytree(RunLayout(out).bank_dir("offset", 0), RunLayout(run).bank_dir("offset", 0))
    with pytest.raises(ConfigError, match="trained on another bank"):
        selected_sets(run, ds, trn, val, preset, objs, scale, progress=False, sets={("offset", "heuristic"): fps})
    shutil.rmtree(RunLayout(run).bank_dir("offset", 0))
    # a holdout that leaves an object nothing to search is refused before the bank network is trained
    few = preset.with_overrides(val_fraction=0.2)
    ftrn, fval = data.train.split(few.val_fraction, few.data.seed)
    with pytest.raises(ConfigError, match="too few to hold any out"):
        selected_sets(run, ds, ftrn, fval, few, objs, scale, progress=False, sets={("offset", "heuristic"): fps})
    assert not RunLayout(run).bank_dir("offset", 0).exists()
    with pytest.raises(ConfigError, match="baseline sets \\['heuristic'\\] were not given"):
        selected_sets(run, ds, trn, val, preset, objs, scale, progress=False, sets={})
    sel = selected_sets(run, ds, trn, val, preset, objs, scale, progress=False, sets={("offset", "heuristic"): fps})
    p = load_keypoints(run / "keypoints" / "offset_selected.json").params
    fam = baseline_family("heuristic")
    assert p["baselines"] == [fam] and p["holdout"] == 0.3 and p["bank_size"] == 64 + 8
    for o in objs:
        hv = p["holdout_values"][str(o)]
        assert set(hv) == {"search", fam}
        assert p["kept"][str(o)] == (fam if hv[fam] <= hv["search"] else "search")
        if p["kept"][str(o)] == fam:  # the heuristic's own keypoints, from the bank's appended family
            assert p["families"][str(o)] == [fam] * 8
            np.testing.assert_allclose(sel[("offset", "selected")][o], fps[o], atol=1e-9)


def test_siso_networks_of_objects_whose_keypoints_a_set_shares_are_copied_and_cost_nothing(tiny_run, tmp_path):
    """A selected set that kept the heuristic's keypoints on an object trains no SISO network (nor refiner) for it:
    the heuristic's finished one is copied, and the cost table leaves its seconds out."""
    from keygnet.bench.data import split_data
    from keygnet.bench.runner import BenchUnit, _Networks
    from keygnet.bench.selected import cost_table
    from keygnet.keypoints.io import load_keypoints
    from keygnet.pose.regressor import reused_networks
    from keygnet.pose.vote_targets import model_centres

    run = tmp_path / "run"
    _copy_data(tiny_run, run)
    preset = _preset().with_overrides(modes=("siso",), refiner={"epochs": 1})
    split = split_data(run, preset.data, preset.val_fraction, progress=False)
    fps = dict(load_keypoints(run / "keypoints" / "offset_fps.json").keypoints)
    same, moved = split.obj_ids[0], split.obj_ids[1:]
    mixed = {o: fps[o] if o == same else fps[o] + 3.0 for o in split.obj_ids}
    layout = RunLayout(run)
    layout.make_dirs()
    nets = _Networks(preset, split.train, split.val, {("offset", "heuristic"): fps, ("offset", "selected"): mixed},
                     model_centres(split.dataset.models_info), split.scale, split.obj_ids, layout, False)
    heur = nets.get(BenchUnit("offset", "heuristic", "siso", "dedicated", 0))
    sel = nets.get(BenchUnit("offset", "selected", "siso", "dedicated", 0))
    name = f"obj_{same:06d}"
    for a, b in ((heur.run_dir, sel.run_dir), (RunLayout.refiner_dir(heur.run_dir), RunLayout.refiner_dir(sel.run_dir))):
        assert reused_networks(b) == {name: str(a / name / "checkpoint.pt")}
    assert reused_networks(heur.run_dir) == {}
    for o in split.obj_ids:  # the copied network votes as the heuristic's; the others were trained on their own
        ha, sa = heur.regressor.nets[f"obj_{o:06d}"].state_dict(), sel.regressor.nets[f"obj_{o:06d}"].state_dict()
        assert all(torch.equal(ha[k], sa[k]) for k in ha) == (o == same)
    rows = {r["keypoints"]: r for r in cost_table(run, preset)}
    hist = read_json(sel.run_dir / "history.json")
    rhist = read_json(RunLayout.refiner_dir(sel.run_dir) / "history.json")
    own = sum(h[-1]["elapsed_s"] for d in (hist, rhist) for n, h in d.items() if n != name)
    assert rows["selected"]["train_s"] == pytest.approx(own) and own > 0 and moved


def test_preset_fields_of_the_selection_are_checked():
    assert not uses_selected(get_preset("small")) and uses_selected(get_preset("select"))
    assert "selected" not in get_preset("small").oracle_sets
    # the confirming sets count only where the preset confirms something
    quiet = get_preset("small").with_overrides(confirm=(), confirm_sets=("heuristic", "selected"))
    assert "selected" not in quiet.used_kinds and not uses_selected(quiet)
    assert uses_selected(quiet.with_overrides(confirm=(("offset", "mimo"),)))
    with pytest.raises(ConfigError, match="BenchPreset.select"):
        get_preset("small").with_overrides(select={"objective": "nope"})
    with pytest.raises(ConfigError, match="BenchPreset.select"):
        get_preset("small").with_overrides(select={"seed": 3})
    with pytest.raises(ConfigError, match="BenchPreset.bank"):
        get_preset("small").with_overrides(bank={"per_shell": -1})
    with pytest.raises(ConfigError, match="BenchPreset.bank"):
        get_preset("small").with_overrides(bank={"nope": 1})
    for bad in (("selected",), ("nope",), ("heuristic", "heuristic")):
        with pytest.raises(ConfigError, match="BenchPreset.select_baselines"):
            get_preset("small").with_overrides(select_baselines=bad)
    guarded = get_preset("select-guarded")
    assert guarded.select == {"holdout": 0.3} and guarded.select_baselines == ("heuristic", "keygnet")
    # the baselines are made when the selected set is (and only then)
    assert {"heuristic", "keygnet"} <= set(get_preset("select").with_overrides(
        net_sets=("selected",), oracle_sets=("selected",), select_baselines=("heuristic", "keygnet")).used_kinds)
    assert "keygnet" not in get_preset("small").with_overrides(
        net_sets=("heuristic",), oracle_sets=("heuristic",), confirm=(), select_baselines=("keygnet",)).used_kinds


def test_a_run_recorded_before_the_selection_fields_resumes_only_with_their_defaults(tmp_path):
    from keygnet.bench.runner import _check_preset

    preset = get_preset("tiny")
    old = preset.to_json()
    del old["bank"], old["select"]
    (tmp_path / "preset.json").write_text(json.dumps(old))
    _check_preset(tmp_path, preset, resume=True)  # the defaults: the run could not have used anything else
    (tmp_path / "preset.json").write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="preset differs"):
        _check_preset(tmp_path, preset.with_overrides(bank={"fps": 4}), resume=True)

"""The comparison: the domination verdict (per object, one weight, anchored families only against their heuristic),
the KeyGNet families, and a tiny end-to-end run with anchored families that keep the heuristic's separation."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from keygnet.bop.dataset import BopDataset
from keygnet.compare import (CompareConfig, KeyGNetFamily, domination_table, keygnet_families, load_keygnet_sets,
                             run_comparison, set_file_name)
from keygnet.keypoints.io import KeypointSet, save_keypoints
from keygnet_tiny import make_dataset, make_segments


class FakeAnalysis:
    def __init__(self, table):  # {(name, obj): (vote, min)}
        self.table = table

    def has(self, name, obj):
        return (name, obj) in self.table

    def row(self, name, obj):
        v, m = self.table[(name, obj)]
        return SimpleNamespace(vote_distance=v, dispersion_min=m)


def test_domination_is_per_object_at_one_weight_and_anchored_families_meet_only_their_heuristic():
    t = {("H", 1): (10.0, 0.5), ("H", 2): (10.0, 0.5), ("G", 1): (5.0, 0.9), ("G", 2): (5.0, 0.9),
         ("a", 1): (9.0, 0.5), ("a", 2): (9.0, 0.6),  # w=0.1: dominates H on both (equal min is enough)
         ("b", 1): (8.0, 0.4), ("b", 2): (11.0, 0.7),  # w=0.3: each object fails one criterion
         ("c", 1): (1.0, 2.0), ("c", 2): (1.0, 2.0)}  # anchored to G
    fams = {"optimize": {0.1: "a", 0.3: "b"}, "optimize from G": {0.01: "c"}}
    rows = domination_table(FakeAnalysis(t), ["H", "G"], fams, [1, 2], {"optimize from G": "G"})
    got = {(r["heuristic"], r["family"]): r["weights_dominating_all"] for r in rows}
    assert got == {("H", "optimize"): [0.1], ("G", "optimize"): [], ("G", "optimize from G"): [0.01]}
    per = next(r for r in rows if r["heuristic"] == "H")["per_weight"][0.3]
    assert [per[o]["dominates"] for o in (1, 2)] == [False, False]


def test_keygnet_files_are_grouped_by_readout(tmp_path):
    kp = {1: np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])}
    for name, ro in (("m", "model"), ("s", "segments")):
        save_keypoints(tmp_path / f"{name}.json", KeypointSet(kp, "keygnet", "radial", 0, "x",
                                                                params={"dispersion_weight": 0.3, "readout": ro}))
    fams = load_keygnet_sets([tmp_path / "m.json", tmp_path / "s.json"], [1])
    assert set(fams) == {"keygnet", "keygnet (segments read-out)"} and all(list(v) == [0.3] for v in fams.values())
    assert set(keygnet_families({0.3: fams["keygnet"][0.3]})) == {"keygnet"}
    assert set_file_name("RCVPose+opt w=0.01") == "RCVPose_opt_w0.01.json"


def test_keygnet_runs_with_a_separation_anchor_form_their_own_family(tmp_path):
    kp = {1: np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])}
    params = {"dispersion_weight": 0.3, "readout": "model", "separation_anchor": "RCVPose"}
    save_keypoints(tmp_path / "a.json", KeypointSet(kp, "keygnet", "radial", 0, "x", params=params))
    save_keypoints(tmp_path / "s.json", KeypointSet(kp, "keygnet", "radial", 0, "x",
                                                    params={**params, "readout": "segments"}))
    fams = load_keygnet_sets([tmp_path / "a.json", tmp_path / "s.json"], [1])
    assert set(fams) == {"keygnet from RCVPose", "keygnet (segments read-out) from RCVPose"}
    save_keypoints(tmp_path / "st.json", KeypointSet(kp, "keygnet", "radial", 0, "x",
                                                     params={**params, "start": "from the start keypoints"}))
    assert set(load_keygnet_sets([tmp_path / "st.json"], [1])) == {"keygnet started from RCVPose"}
    F = KeyGNetFamily
    for fam in (F(), F("segments"), F(anchor="RCVPose"), F("segments", anchor="BBox-min"),
                F(scored="model", anchor="RCVPose", started=True), F("segments", "object-mean", "BBox-min")):
        assert F.parse(fam.name) == fam
    assert F.parse("keygnet (segments read-out) from BBox-min").set_name(0.3) == "KeyGNet segments from BBox-min w=0.3"
    assert F().set_name(0.3) == "KeyGNet w=0.3"
    started = F(anchor="RCVPose", started=True)  # `train --start-from`: its own family, same anchor
    assert started.name == "keygnet started from RCVPose" and started.name != F(anchor="RCVPose").name
    assert started.set_name(0.01) == "KeyGNet started from RCVPose w=0.01"
    scored = F(scored="model", anchor="RCVPose", started=True)  # `train --keypoints-from model`: its own family
    assert scored.name == "keygnet (model-scored) started from RCVPose"
    assert scored.set_name(0.01) == "KeyGNet model-scored started from RCVPose w=0.01"
    assert F.of({"readout": "model", "keypoints_from": "segment", "start": "x"}) == F()  # no anchor: not "started"
    assert F.of({"readout": "model", "keypoints_from": "model", "start": "x", "separation_anchor": "RCVPose"}) == scored
    save_keypoints(tmp_path / "m.json", KeypointSet(kp, "keygnet", "radial", 0, "x",
                                                    params={**params, "start": "x", "keypoints_from": "model"}))
    assert set(load_keygnet_sets([tmp_path / "m.json"], [1])) == {"keygnet (model-scored) started from RCVPose"}
    with pytest.raises(Exception, match="not a KeyGNet family"):
        F.parse("optimize")


@pytest.mark.slow
def test_tiny_comparison_with_anchored_families_and_reuse(tmp_path):
    root = make_dataset(tmp_path / "ds")
    ds = BopDataset(root)
    train = make_segments(root, per_object=6, points=48, seed=1)
    test = make_segments(root, per_object=4, points=48, seed=2)
    cfg = CompareConfig(weights=(0.3,), optimize_steps=10, optimize_segments=4, optimize_points=32,
                        random_starts=1, random_candidates=8, analysis_segments=4, analysis_points=32,
                        anchored=True, anchor_weights=(0.01,), anchor_segments=6)
    kg = {o: ds.models_info[o].bbox_center + np.array([[30.0, 0, 0], [0, 30, 0], [0, 0, 30]]) for o in (1, 2)}
    kg = {"keygnet from RCVPose": {0.3: KeypointSet(kg, "keygnet", "radial", 0, str(root))}}
    res = run_comparison(ds, train, test, cfg, tmp_path / "out", keygnet=kg, progress=False)
    assert res.anchors == {**{f"optimize from {h}": h for h in ("FPS-3", "RCVPose", "BBox-min", "Random")},
                           "keygnet from RCVPose": "RCVPose"}
    assert res.families["keygnet from RCVPose"] == {0.3: "KeyGNet from RCVPose w=0.3"}
    assert [r["heuristic"] for r in res.domination if r["family"] == "keygnet from RCVPose"] == ["RCVPose"]
    for h in res.heuristics:  # the rule holds: never closer than the start's closest pair
        name = res.families[f"optimize from {h}"][0.01]
        for o in (1, 2):
            a, b = res.analysis.row(name, o), res.analysis.row(h, o)
            assert a.dispersion_min >= b.dispersion_min
    assert (tmp_path / "out" / "compare.md").is_file() and (tmp_path / "out" / "tradeoff.png").is_file()
    first = {n: (tmp_path / "out" / "sets" / set_file_name(n)).read_text() for n in res.analysis.names}
    again = run_comparison(ds, train, test, CompareConfig(**{**cfg.to_dict(), "reuse": True}), tmp_path / "out",
                           keygnet=kg, progress=False)
    assert again.analysis.names == res.analysis.names
    assert all((tmp_path / "out" / "sets" / set_file_name(n)).read_text() == first[n] for n in first)

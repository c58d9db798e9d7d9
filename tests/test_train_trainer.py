"""Trainer: bit-for-bit resume, best checkpoint by validation loss, seeds, config files and presets."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch

from keygnet.errors import ConfigError
from keygnet.keypoints.io import load_keypoints
from keygnet.model.dgcnn import DGCNNConfig
from keygnet.segments import SegmentSet
from keygnet.train.config import config_from_dict, load_config, preset, save_config
from keygnet.train.trainer import load_checkpoint, model_from_checkpoint, train
from keygnet_tiny import make_dataset, make_segments


def tiny_config(**kw):
    cfg = preset("cpu")
    cfg.model = DGCNNConfig(k=6, widths=(8, 8), emb_dims=16, mlp=(16, 8), dropout=0.3, norm="layer", transform=False)
    cfg.epochs, cfg.points, cfg.batch_size, cfg.val_fraction = 3, 48, 6, 0.25
    cfg.schedule.swap_epoch = 1
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("tiny") / "ds")
    seg = make_segments(root, per_object=10, points=64)
    path = root.parent / "seg.npz"
    seg.save(path)
    return root, path


def _rows(path):
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in ("seconds", "segments_per_s")} for r in csv.DictReader(fh)]


def test_resume_continues_bit_for_bit(tiny, tmp_path):
    _, seg = tiny
    full = train(tiny_config(), seg, tmp_path / "full", progress=False)
    part = train(tiny_config(), seg, tmp_path / "part", progress=False, max_epochs_this_call=2)
    assert part.epochs_done == 2 and part.keypoints_path is None  # "killed" after 2 epochs: no read-out yet
    resumed = train(tiny_config(), seg, tmp_path / "part", progress=False, resume=True)
    assert resumed.epochs_done == 3
    a = load_checkpoint(tmp_path / "full" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for sa, sb in zip(a["optim"]["state"].values(), b["optim"]["state"].values()):
        for k in sa:
            assert torch.equal(torch.as_tensor(sa[k]), torch.as_tensor(sb[k]))
    assert _rows(tmp_path / "full" / "log.csv") == _rows(tmp_path / "part" / "log.csv")
    ka = load_keypoints(full.keypoints_path)
    kb = load_keypoints(resumed.keypoints_path)
    for o in ka.obj_ids:
        assert (ka[o] == kb[o]).all()


def test_best_checkpoint_has_the_lowest_validation_loss(tiny, tmp_path):
    _, seg = tiny
    res = train(tiny_config(epochs=4), seg, tmp_path / "run", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    vals = [float(r["val_loss"]) for r in rows]
    assert len(vals) == 4
    best = min(range(4), key=lambda i: vals[i])
    state = load_checkpoint(tmp_path / "run" / "best.pt")
    assert state["epoch"] == best == res.best_epoch
    kp = json.loads((tmp_path / "run" / "keypoints.json").read_text())
    assert kp["params"]["best_epoch"] == best and kp["method"] == "keygnet"
    assert sorted(map(int, kp["keypoints"])) == [1, 2]  # every object of the dataset
    # the read-out used the best network: re-reading it from best.pt gives the same keypoints
    net, cfg = model_from_checkpoint(state)
    from keygnet.train.readout import model_loader, read_out

    ro = read_out(net, cfg.readout, model_loader(tiny[0]), [1, 2], points=cfg.points, seed=cfg.seed)
    for o in (1, 2):
        assert torch.allclose(torch.as_tensor(ro.keypoints[o]), torch.tensor(kp["keypoints"][str(o)],
                                                                            dtype=torch.float64), atol=1e-4)


def test_seeds_make_runs_reproducible_and_distinct(tiny, tmp_path):
    _, seg = tiny
    a = train(tiny_config(epochs=1), seg, tmp_path / "a", progress=False)
    b = train(tiny_config(epochs=1), seg, tmp_path / "b", progress=False)
    c = train(tiny_config(epochs=1, seed=1), seg, tmp_path / "c", progress=False)
    ka, kb, kc = (load_keypoints(r.keypoints_path) for r in (a, b, c))
    assert all((ka[o] == kb[o]).all() for o in ka.obj_ids)
    assert any((ka[o] != kc[o]).any() for o in ka.obj_ids)


def test_resume_guards(tiny, tmp_path):
    _, seg = tiny
    train(tiny_config(epochs=1), seg, tmp_path / "run", progress=False)
    with pytest.raises(ConfigError, match="--resume"):
        train(tiny_config(epochs=1), seg, tmp_path / "run", progress=False)
    other = tiny_config(epochs=2)
    other.loss.dispersion_weight = 3.0
    with pytest.raises(ConfigError, match="different configuration"):
        train(other, seg, tmp_path / "run", progress=False, resume=True)


def test_resume_with_other_data_in_the_same_out_is_refused(tiny, tmp_path):
    """The run records its segments' identity: --resume with other segments (same --out) is an error, not a run
    whose best epoch is chosen across two validation sets; the same segments, rewritten, resume."""
    root, seg_path = tiny
    train(tiny_config(), seg_path, tmp_path / "run", progress=False, max_epochs_this_call=1)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    before = ckpt.read_bytes()
    other = make_segments(root, per_object=10, points=64, seed=7)
    with pytest.raises(ConfigError, match="other segments"):
        train(tiny_config(), other, tmp_path / "run", progress=False, resume=True)
    assert ckpt.read_bytes() == before
    same = tmp_path / "same.npz"
    SegmentSet.load(seg_path).save(same)  # another file, the same data
    assert train(tiny_config(), same, tmp_path / "run", progress=False, resume=True,
                 max_epochs_this_call=1).epochs_done == 2


def test_runs_written_with_the_old_object_mean_field_still_load_and_resume(tiny, tmp_path):
    """Stop-10 runs store `object_mean: bool` (now keypoints_from): their checkpoints load, resume and read out."""
    from keygnet.train.readout import read_out_run

    _, seg = tiny
    train(tiny_config(epochs=1), seg, tmp_path / "run", progress=False)
    for name in ("checkpoint.pt", "best.pt"):  # rewrite as an old run: object_mean instead of keypoints_from
        state = load_checkpoint(tmp_path / "run" / name)
        del state["config"]["keypoints_from"]
        state["config"]["object_mean"] = False
        torch.save(state, tmp_path / "run" / name)
    net, cfg = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "checkpoint.pt"))
    assert cfg.keypoints_from == "segment"
    assert read_out_run(tmp_path / "run", "model").params["keypoints_from"] == "segment"
    assert train(tiny_config(epochs=2), seg, tmp_path / "run", progress=False, resume=True).epochs_done == 2
    assert config_from_dict({"object_mean": True, "preset": "cpu"}).keypoints_from == "object-mean"
    with pytest.raises(ConfigError, match="contradicts"):
        config_from_dict({"object_mean": True, "keypoints_from": "model"})


def test_config_yaml_round_trip_presets_and_errors(tmp_path):
    cfg = preset("cpu")
    cfg.loss.dispersion_weight = 2.5
    save_config(tmp_path / "c.yaml", cfg)
    back = load_config(tmp_path / "c.yaml")
    assert back.to_dict() == cfg.to_dict()
    paper = preset("paper")
    assert paper.model.norm == "layer" and paper.model.transform and paper.model.widths == (64, 64, 128, 256)
    assert paper.optim.name == "sgd" and paper.optim.lr == 1e-3 and paper.optim.step_size == 50
    assert paper.optim.gamma == 0.1 and paper.loss.gp_lambda == 10 and paper.loss.gamma == 0.5
    assert paper.schedule.alpha == (0.7, 0.3) and paper.schedule.swap_epoch == 50 and paper.batch_size == 32
    (tmp_path / "bad.yaml").write_text("loss: {dispersion_wieght: 1}\n")
    with pytest.raises(ConfigError, match="dispersion_wieght"):
        load_config(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="unknown preset"):
        config_from_dict({"preset": "gpu"})
    official = config_from_dict({"model": {"norm": "batch", "widths": [32, 64, 128, 256], "transform": False}})
    assert official.model.widths == (32, 64, 128, 256)


def test_separation_floors_from_is_the_closest_pair_times_the_margin():
    from keygnet.train.config import separation_floors_from

    kp = {5: [[0.0, 0, 0], [30, 0, 0], [0, 40, 0]], 7: [[0.0, 0, 0], [0, 0, 12], [9, 0, 0], [50, 50, 50]]}
    assert separation_floors_from(kp, 1.5) == pytest.approx({5: 45.0, 7: 13.5})
    with pytest.raises(ConfigError, match="margin"):
        separation_floors_from(kp, 0.0)
    with pytest.raises(ConfigError, match="object 3"):
        separation_floors_from({3: [[1.0, 2, 3]]})


def test_separation_floors_reach_the_loss_the_config_and_the_keypoint_file(tiny, tmp_path):
    root, seg = tiny
    plain = train(tiny_config(epochs=1), seg, tmp_path / "plain", progress=False)
    floored_cfg = tiny_config(epochs=1, separation_floors={1: 500.0}, separation_anchor="H")
    floored = train(floored_cfg, seg, tmp_path / "floored", progress=False)
    # the same run (same seed, same noise) except for object 1's floor of 500 mm, far beyond any keypoint pair
    # of a 78 mm object: only the separation term differs, and it is large
    assert floored.history[0]["val_loss"] > plain.history[0]["val_loss"] + 100
    kp = load_keypoints(floored.keypoints_path)
    assert kp.params["separation_anchor"] == "H" and kp.params["separation_floors"] == {"1": 500.0}
    assert "separation_anchor" not in load_keypoints(plain.keypoints_path).params
    back = load_config(tmp_path / "floored" / "config.yaml")
    assert back.separation_floors == {1: 500.0} and back.to_dict() == floored_cfg.to_dict()
    with pytest.raises(ConfigError, match="-1"):
        tiny_config(separation_floors={1: -1.0}).validate()
    with pytest.raises(ConfigError, match=r"objects \[9\]"):
        train(tiny_config(epochs=1, separation_floors={9: 10.0}), seg, tmp_path / "bad", progress=False)


def test_train_cli_keeps_the_separation_of_a_keypoint_file(tmp_path):
    import numpy as np

    from keygnet.cli import build_parser
    from keygnet.cli.train import build_config
    from keygnet.keypoints.io import KeypointSet, save_keypoints

    save_keypoints(tmp_path / "RCVPose.json", KeypointSet({1: np.array([[0.0, 0, 0], [20, 0, 0], [0, 50, 0]])},
                                                          "bbox", "radial"))
    args = build_parser().parse_args(["train", "--segments", "s.npz", "--out", "r", "--preset", "cpu",
                                      "--keep-separation-of", str(tmp_path / "RCVPose.json"),
                                      "--keep-separation-margin", "1.1"])
    cfg = build_config(args)
    assert cfg.separation_floors == pytest.approx({1: 22.0}) and cfg.separation_anchor == "RCVPose"


def test_a_network_started_from_keypoints_returns_them_untrained_and_trains_away(tiny, tmp_path):
    import numpy as np

    from keygnet.bop.dataset import BopDataset
    from keygnet.model.keygnet import KeyGNet, ObjectFrames

    root, seg = tiny
    ds = BopDataset(root)
    rng = np.random.default_rng(0)
    start = {o: (rng.normal(size=(3, 3)) * 0.3 * ds.models_info[o].diameter).tolist() for o in ds.obj_ids}
    frames = ObjectFrames.from_models_info(ds.models_info)
    cfg = tiny_config(epochs=2, start_keypoints=start, separation_anchor="S").validate()
    net = KeyGNet(3, cfg.model, frames, cfg.bound, cfg.bound_radius,
                  np.stack([np.asarray(start[o]) for o in frames.obj_ids]))
    pts = torch.randn(2, 48, 3) * 20
    rows = torch.tensor([0, len(frames.obj_ids) - 1])
    out = net.eval()(pts, torch.rand(2, 48, 3), rows)
    want = torch.tensor(np.stack([start[frames.obj_ids[0]], start[frames.obj_ids[-1]]]), dtype=torch.float32)
    torch.testing.assert_close(out, want, rtol=0, atol=1e-3)  # the start, through tanh/atanh in float32
    res = train(cfg, seg, tmp_path / "run", progress=False)
    kp = load_keypoints(res.keypoints_path)
    moved = [float(np.abs(np.asarray(kp.keypoints[o]) - np.asarray(start[o])).max()) for o in ds.obj_ids]
    assert 0 < max(moved) < 0.5 * max(ds.models_info[o].diameter for o in ds.obj_ids)  # changed, from the start
    back = load_config(tmp_path / "run" / "config.yaml")
    assert back.to_dict() == cfg.to_dict()  # the start keypoints included, to the last digit
    net2, _ = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "best.pt"))
    assert net2.has_start and kp.params["separation_anchor"] == "S"
    with pytest.raises(ConfigError, match="missing"):
        train(tiny_config(epochs=1, start_keypoints={ds.obj_ids[0]: start[ds.obj_ids[0]]}), seg, tmp_path / "bad",
              progress=False)
    with pytest.raises(ConfigError, match="3 finite"):
        tiny_config(start_keypoints={1: [[0.0, 0, 0]]}).validate()
    with pytest.raises(ConfigError, match="shared"):
        tiny_config(start_keypoints=start, readout="shared").validate()


def test_train_cli_starts_from_a_keypoint_file(tmp_path):
    import numpy as np

    from keygnet.cli import build_parser
    from keygnet.cli.train import build_config
    from keygnet.keypoints.io import KeypointSet, save_keypoints

    kps = {1: np.array([[0.0, 0, 0], [20, 0, 0], [0, 50, 0]])}
    save_keypoints(tmp_path / "BBox-min.json", KeypointSet(kps, "bbox", "radial"))
    save_keypoints(tmp_path / "other.json", KeypointSet(kps, "fps", "radial"))
    base = ["train", "--segments", "s.npz", "--out", "r", "--preset", "cpu"]
    cfg = build_config(build_parser().parse_args(base + ["--start-from", str(tmp_path / "BBox-min.json")]))
    assert cfg.start_keypoints == {1: kps[1].tolist()} and cfg.separation_anchor == "BBox-min"
    assert cfg.keypoints_from == "segment"
    for src in ("object-mean", "model"):
        assert build_config(build_parser().parse_args(base + ["--keypoints-from", src])).keypoints_from == src
    with pytest.raises(ConfigError, match="keypoints_from"):
        tiny_config(keypoints_from="views").validate()
    both = base + ["--start-from", str(tmp_path / "BBox-min.json"), "--keep-separation-of", str(tmp_path / "other.json")]
    with pytest.raises(ConfigError, match="anchor-name"):
        build_config(build_parser().parse_args(both))
    assert build_config(build_parser().parse_args(both + ["--anchor-name", "X"])).separation_anchor == "X"


def test_readout_of_a_finished_run_by_another_mode(tiny, tmp_path):
    import numpy as np

    from keygnet.cli import main
    from keygnet.train.readout import read_out_run

    root, seg = tiny
    res = train(tiny_config(epochs=1), seg, tmp_path / "run", progress=False)
    written = load_keypoints(res.keypoints_path)
    again = read_out_run(tmp_path / "run", "model")  # the training's own read-out, reproduced
    for o in written.obj_ids:
        np.testing.assert_allclose(again.keypoints[o], written.keypoints[o], rtol=0, atol=1e-9)
    assert again.params["dispersion_weight"] == written.params["dispersion_weight"]
    assert written.params["keypoints_from"] == "segment"
    older = json.loads(res.keypoints_path.read_text())  # a file written before a params field existed
    del older["params"]["keypoints_from"]
    res.keypoints_path.write_text(json.dumps(older))
    assert read_out_run(tmp_path / "run", "model").params["keypoints_from"] == "segment"  # filled from the config
    by_seg = read_out_run(tmp_path / "run", "segments", seg)
    assert by_seg.params["readout"] == "segments"
    assert all(v["source"] == "segments" and v["spread_mm"] >= 0 for v in by_seg.params["readout_info"].values())
    with pytest.raises(ConfigError, match="segment cache"):
        read_out_run(tmp_path / "run", "segments")
    assert main(["readout", str(tmp_path / "run"), "--segments", str(seg), "--out", str(tmp_path / "s.json")]) == 0
    cli = load_keypoints(tmp_path / "s.json")
    for o in cli.obj_ids:
        np.testing.assert_allclose(cli.keypoints[o], by_seg.keypoints[o])


def test_object_mean_keypoints_scores_each_segment_with_its_objects_mean(tiny, tmp_path):
    from keygnet.train.trainer import object_mean_keypoints

    kps = torch.arange(5 * 3 * 3, dtype=torch.float64).view(5, 3, 3).requires_grad_(True)
    rows = torch.tensor([2, 0, 2, 2, 0])
    out = object_mean_keypoints(kps, rows)
    assert torch.allclose(out[0], kps[[0, 2, 3]].mean(0)) and torch.allclose(out[1], kps[[1, 4]].mean(0))
    assert torch.equal(out[0], out[3]) and torch.equal(out[1], out[4])
    (out[1].sum()).backward()  # the mean's gradient reaches both segments of object row 0, equally
    assert torch.allclose(kps.grad[1], torch.full((3, 3), 0.5, dtype=torch.float64)) and torch.count_nonzero(kps.grad[[0, 2, 3]]) == 0
    _, seg = tiny
    plain = train(tiny_config(epochs=1), seg, tmp_path / "plain", progress=False)
    mean = train(tiny_config(epochs=1, keypoints_from="object-mean"), seg, tmp_path / "mean", progress=False)
    assert mean.history[0]["train_loss"] != plain.history[0]["train_loss"]  # the option reaches the loss
    assert load_config(tmp_path / "mean" / "config.yaml").keypoints_from == "object-mean"


def test_model_keypoints_score_every_segment_with_the_read_out(tiny, tmp_path):
    """keypoints_from 'model': the loss of a segment is the loss of its object's read-out keypoints."""
    import numpy as np

    from keygnet.bop.dataset import BopDataset
    from keygnet.segments import SegmentSet
    from keygnet.train.loss import keygnet_loss
    from keygnet.train.readout import model_clouds, model_loader, read_out
    from keygnet.train.trainer import BatchNoise, ObjectFrames, compute_loss, segment_tensors

    root, seg_path = tiny
    cfg = tiny_config(epochs=2, keypoints_from="model", readout_points=40)
    run = train(cfg, seg_path, tmp_path / "model", progress=False)
    state = load_checkpoint(tmp_path / "model" / "best.pt")
    net, config = model_from_checkpoint(state)
    assert config.keypoints_from == "model"
    seg = SegmentSet.load(seg_path)
    frames = ObjectFrames.from_json(state["frames"])
    data = segment_tensors(seg, frames, config.loss.units, torch.device("cpu"))
    cp, cc = model_clouds(frames, model_loader(root), 40, config.seed, set(seg.object_ids))
    data.cloud_points, data.cloud_colors = torch.as_tensor(cp), torch.as_tensor(cc)
    ro = read_out(net, "model", model_loader(root), BopDataset(root).obj_ids, points=40, seed=config.seed)
    written = load_keypoints(run.keypoints_path)
    ids = torch.arange(len(seg))
    n = data.points.shape[1]
    noise = BatchNoise(None, torch.rand(len(seg), net.dropout_width), torch.rand(len(seg), 3, n))
    with torch.no_grad():
        terms, kps = compute_loss(net, net, config, data, ids, noise, 0.3, 0.7, train=False)
        expect = np.stack([ro.keypoints[int(o)] for o in seg.obj_ids])
        np.testing.assert_allclose(kps.double().numpy(), expect, atol=1e-4)  # every segment: its object's read-out
        for o in written.obj_ids:
            np.testing.assert_allclose(written.keypoints[o], ro.keypoints[o], atol=1e-4)
        ref = keygnet_loss(torch.as_tensor(expect, dtype=torch.float32), data.points, data.unit, data.diameter,
                           config.loss, 0.3, 0.7, gp_eps=noise.gp_eps, half_sizes=data.half_sizes)
        torch.testing.assert_close(terms.per_segment, ref.per_segment, rtol=1e-4, atol=1e-5)
    plain = train(tiny_config(epochs=1, readout_points=40), seg_path, tmp_path / "plain", progress=False)
    assert plain.history[0]["train_loss"] != run.history[0]["train_loss"]
    official = tiny_config(epochs=1, keypoints_from="model", readout_points=40)
    official.loss.gp_form = "input"  # the input-gradient penalty is taken on the clouds the network saw
    pen = train(official, seg_path, tmp_path / "input_gp", progress=False)
    assert pen.history[0]["train_penalty"] > 0 and math.isfinite(pen.history[0]["train_loss"])


def test_checkpoint_cloud_and_batch_loss_name_their_fields(tiny, tmp_path):
    """model_from_checkpoint, model_cloud(s) and compute_loss results read by field name."""
    from keygnet.bop.dataset import BopDataset
    from keygnet.train.readout import model_cloud, model_clouds, model_loader
    from keygnet.train.trainer import BatchNoise, ObjectFrames, compute_loss, segment_tensors

    root, seg_path = tiny
    train(tiny_config(epochs=1), seg_path, tmp_path / "run", progress=False)
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    loaded = model_from_checkpoint(state)
    assert loaded.config.epochs == 1 and not loaded.net.training
    obj = BopDataset(root).obj_ids[0]
    cloud = model_cloud(model_loader(root)(obj), 30, seed=2)
    assert cloud.points.shape == cloud.colors.shape == (30, 3)
    frames = ObjectFrames.from_json(state["frames"])
    clouds = model_clouds(frames, model_loader(root), 30, 2, {obj})
    assert clouds.points.shape == (len(frames.obj_ids), 30, 3)
    assert (clouds.points[frames.obj_ids.index(obj)] == cloud.points).all()
    seg = SegmentSet.load(seg_path)
    data = segment_tensors(seg, frames, loaded.config.loss.units, torch.device("cpu"))
    ids = torch.arange(4)
    n = data.points.shape[1]
    noise = BatchNoise(None, torch.rand(4, loaded.net.dropout_width), torch.rand(4, 3, n))
    with torch.no_grad():
        res = compute_loss(loaded.net, loaded.net, loaded.config, data, ids, noise, 0.3, 0.7, train=False)
    assert res.keypoints.shape == (4, loaded.config.num_keypoints, 3) and res.terms.per_segment.shape == (4,)


def test_train_cli_recompute_flag_and_resume_across_it():
    """--recompute sets DGCNNConfig.recompute; a run may be resumed with it on or off (same numbers, other memory),
    but not with another architecture; a BatchNorm backbone refuses it."""
    from keygnet.cli import build_parser
    from keygnet.cli.train import build_config
    from keygnet.errors import ConfigError
    from keygnet.train.config import config_from_dict
    from keygnet.train.trainer import _comparable

    base = ["train", "--segments", "s.npz", "--out", "r", "--preset", "cpu"]
    on = build_config(build_parser().parse_args(base + ["--recompute"]))
    off = build_config(build_parser().parse_args(base))
    assert on.model.recompute and not off.model.recompute
    assert _comparable(on.to_dict(), off.to_dict())
    other = config_from_dict({"model": {"k": 8}}, base=off)
    assert not _comparable(on.to_dict(), other.to_dict())
    with pytest.raises(ConfigError, match="recompute"):
        config_from_dict({"model": {"norm": "batch", "recompute": True}}, base=off)

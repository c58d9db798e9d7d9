"""The depth-sensor model (keygnet.bop.sensor) and the synthetic clutter (SynthConfig.sensor, distractors, plane)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from keygnet.bop.dataset import BopDataset
from keygnet.bop.sensor import SensorConfig, apply_sensor
from keygnet.bop.shapes import SHAPE_IDS
from keygnet.bop.synth import LM_K, Generator, SynthConfig, _config_from_dict, generate_dataset
from keygnet.errors import ConfigError
from keygnet.segments import SegmentConfig, extract_image, extract_segments

K = np.array(LM_K).reshape(3, 3)
H, W = 480, 640
GREY = np.full((H, W, 3), 128, np.uint8)
#: every random effect off, exact depth
CLEAN = dict(noise_a_mm=0.0, noise_b_per_mm=0.0, quant_q_per_mm=0.0, edge_px=0, grazing_deg=90.0, dark_threshold=0.0)


def _rays() -> tuple[np.ndarray, np.ndarray]:
    vs, us = np.mgrid[0:H, 0:W]
    return (us + 0.5 - K[0, 2]) / K[0, 0], (vs + 0.5 - K[1, 2]) / K[1, 1]


def _tilted_plane(deg: float, z0: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) of a plane through (0, 0, z0) whose normal is tilted by deg about the camera's y axis (0 where
    it is behind the camera or beyond 5 m), and the true angle (deg) between its normal and each pixel's ray."""
    x, y = _rays()
    a = np.radians(deg)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])
    with np.errstate(divide="ignore"):
        z = -z0 * np.cos(a) / (x * n[0] + n[2])
    z[(z <= 0) | (z > 5000)] = 0.0
    r = np.stack([x, y, np.ones_like(x)], axis=-1)
    angle = np.degrees(np.arccos(np.abs(r @ n) / np.linalg.norm(r, axis=-1)))
    return z, angle


def test_noise_std_grows_with_depth_as_configured():
    cfg = SensorConfig(quant_q_per_mm=0.0)  # the defaults otherwise: a = 1.5 mm, b = 2.5e-6 / mm
    stds = {}
    for z in (600.0, 1200.0):
        out = apply_sensor(np.full((H, W), z), GREY, K, cfg, np.random.default_rng(1))
        assert np.all(out > 0)  # a fronto-parallel grey plane: nothing goes missing
        stds[z] = float((out - z).std())
        assert abs(stds[z] / (1.5 + 2.5e-6 * z * z) - 1) < 0.1
        assert abs(float((out - z).mean())) < 0.05
    assert stds[1200.0] > 2 * stds[600.0]


def test_quantisation_levels_are_disparity_steps():
    q = 2.85e-6
    cfg = SensorConfig(**{**CLEAN, "quant_q_per_mm": q})
    z, _ = _tilted_plane(40.0)
    out = apply_sensor(z, GREY, K, cfg, np.random.default_rng(0))
    v = out[out > 0]
    k = 1.0 / (q * v)
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)  # every value is a level 1 / (q k)
    levels = np.unique(np.round(k))
    zl = 1.0 / (q * levels[::-1])
    step = np.diff(zl)
    mid = 0.5 * (zl[1:] + zl[:-1])
    np.testing.assert_allclose(step, q * mid ** 2, rtol=0.01)  # neighbouring levels lie q z^2 apart
    assert len(levels) > 50
    assert np.abs(out - z)[out > 0].max() <= 0.5 * q * z.max() ** 2 * 1.01  # rounding to the nearest level
    flat = apply_sensor(np.full((H, W), 1000.0), GREY, K, cfg, np.random.default_rng(0))
    assert len(np.unique(flat)) == 1 and abs(flat[0, 0] - 1000.0) <= 0.5 * q * 1000.0 ** 2


def test_edge_dropout_only_near_discontinuities():
    z = np.full((H, W), 800.0)
    z[:, 320:] = 1000.0  # a 200 mm step between columns 319 and 320
    z[:100, :] = 0.0  # and no surface in the top rows
    cfg = SensorConfig(**{**CLEAN, "edge_px": 2, "edge_jump_mm": 25.0, "edge_drop": 0.5})
    out = apply_sensor(z, GREY, K, cfg, np.random.default_rng(3))
    dropped = (z > 0) & (out == 0)
    rows, cols = np.nonzero(dropped)
    near_step = (cols >= 318) & (cols <= 321)
    near_void = rows <= 101  # the first rows with a surface, next to the rows without
    assert np.all(near_step | near_void)
    band = np.zeros((H, W), bool)
    band[102:, 318:322] = True
    assert 0.4 < dropped[band].mean() < 0.6
    assert np.all(out[z == 0] == 0)
    np.testing.assert_array_equal(out[~dropped & (z > 0)], z[~dropped & (z > 0)])  # the rest is untouched
    # all of the band with edge_drop 1; nothing at a jump below edge_jump_mm
    full = apply_sensor(z, GREY, K, SensorConfig(**{**CLEAN, "edge_px": 2, "edge_drop": 1.0}), np.random.default_rng(3))
    assert np.all(full[band] == 0)
    small = np.full((H, W), 800.0)
    small[:, 320:] = 810.0
    assert np.all(apply_sensor(small, GREY, K, SensorConfig(**{**CLEAN, "edge_px": 2, "edge_drop": 1.0}),
                               np.random.default_rng(3)) > 0)


def test_grazing_dropout_on_a_tilted_plane():
    cfg = SensorConfig(**{**CLEAN, "grazing_deg": 75.0})
    for tilt in (60.0, 80.0, 85.0):
        z, angle = _tilted_plane(tilt)
        out = apply_sensor(z, GREY, K, cfg, np.random.default_rng(0))
        dropped = (z > 0) & (out == 0)
        inner = (z > 0) & (np.abs(angle - 75.0) > 1.0)  # clear of the threshold (finite differences)
        steep = np.zeros_like(inner)  # where neighbours differ by more than edge_jump_mm: no normal, the edge rule's
        steep[:, 1:-1] = (np.abs(z[:, 2:] - z[:, 1:-1]) > 20.0) | (np.abs(z[:, 1:-1] - z[:, :-2]) > 20.0)
        inner &= ~steep
        inner[:, [0, -1]] = inner[[0, -1], :] = False
        assert inner[angle > 76.0].sum() > 1000
        np.testing.assert_array_equal(dropped[inner], angle[inner] > 75.0)
    z, _ = _tilted_plane(60.0)
    z_in = z.copy()
    z_in[:, :200] = 0.0  # a plane at 60 deg from the view everywhere it is seen keeps all its depth
    _, angle = _tilted_plane(60.0)
    keep = (z_in > 0) & (angle < 74.0)
    assert np.all(apply_sensor(z_in, GREY, K, cfg, np.random.default_rng(0))[keep] > 0)


def test_dark_dropout():
    rgb = GREY.copy()
    rgb[:, :320] = 10  # luminance 10 < 20
    z = np.full((H, W), 900.0)
    cfg = SensorConfig(**{**CLEAN, "dark_threshold": 20.0, "dark_drop": 0.5})
    out = apply_sensor(z, rgb, K, cfg, np.random.default_rng(5))
    assert np.all(out[:, 320:] == 900.0)
    assert 0.45 < (out[:, :320] == 0).mean() < 0.55
    out1 = apply_sensor(z, rgb, K, SensorConfig(**{**CLEAN, "dark_threshold": 20.0, "dark_drop": 1.0}),
                        np.random.default_rng(5))
    assert np.all(out1[:, :320] == 0) and np.all(out1[:, 320:] > 0)


def test_same_seed_same_bytes():
    z, _ = _tilted_plane(50.0)
    z[200:260, 300:380] -= 150.0  # a box in front: edges
    rgb = GREY.copy()
    rgb[:, :50] = 5
    for cfg in (SensorConfig(), SensorConfig(lateral_px=0.8)):
        a = apply_sensor(z, rgb, K, cfg, np.random.default_rng(11))
        b = apply_sensor(z, rgb, K, cfg, np.random.default_rng(11))
        c = apply_sensor(z, rgb, K, cfg, np.random.default_rng(12))
        assert a.tobytes() == b.tobytes()
        assert a.tobytes() != c.tobytes()
        assert a.dtype == np.float64 and a.shape == (H, W)
    assert np.all(apply_sensor(z, rgb, K, SensorConfig(), np.random.default_rng(0))[z == 0] == 0)


def test_config_validation():
    with pytest.raises(ConfigError, match="SensorConfig.edge_drop"):
        SensorConfig(edge_drop=1.5)
    with pytest.raises(ConfigError, match="SensorConfig.grazing_deg"):
        SensorConfig(grazing_deg=0)
    with pytest.raises(ConfigError, match="SensorConfig.noise_a_mm"):
        SensorConfig(noise_a_mm=float("nan"))
    with pytest.raises(ConfigError, match="depth_noise"):
        SynthConfig(sensor=SensorConfig(), depth_noise=1.0)
    with pytest.raises(ConfigError, match="SynthConfig.distractors"):
        SynthConfig(distractors=-1)
    with pytest.raises(ConfigError, match="SynthConfig.plane"):
        SynthConfig(plane=1)
    with pytest.raises(ConfigError, match="distractors"):
        generate_dataset("/nonexistent-never-made", SynthConfig(objects=("shapes",), distractors=2), progress=False)


def test_config_json_round_trip():
    plain = SynthConfig()
    assert not {"sensor", "distractors", "plane"} & set(plain.to_json())  # the record of older datasets
    cfg = SynthConfig(sensor=SensorConfig(edge_px=3), distractors=2, plane=True)
    d = json.loads(json.dumps(cfg.to_json()))
    assert d["sensor"]["edge_px"] == 3 and d["distractors"] == 2 and d["plane"] is True
    assert _config_from_dict(d) == cfg


def test_distractors_occlude_and_are_not_gt(tmp_path):
    base = SynthConfig(scenes=1, images=2, seed=7, objects=("1", "5", "6", "8"), splits=("test",), min_objects=4,
                       max_objects=4)
    root = generate_dataset(tmp_path / "plain", base, progress=False)
    clutter = SynthConfig(**{**base.__dict__, "distractors": 4, "plane": True})
    gen0 = Generator(root, base)
    gen = gen0.with_config(clutter)
    dropped = 0
    first = None
    for im in range(2):
        a, b = gen0.image("test", 0, im), gen.image("test", 0, im)
        first = first or a
        assert a.gts == b.gts  # the same GT (poses, ids): distractors are not in scene_gt
        va = np.array([m.info.px_count_visib for m in a.masks])
        vb = np.array([m.info.px_count_visib for m in b.masks])
        assert np.all(vb <= va)
        dropped += int((vb < va).sum())
        assert [m.info.px_count_all for m in a.masks] == [m.info.px_count_all for m in b.masks]
        assert not np.array_equal(a.rgb, b.rgb)
        assert (b.depth_raw > 0).mean() > (a.depth_raw > 0).mean()  # the wall fills the background
    assert dropped >= 1
    # written: the scene_gt entries hold only the GT objects, and the dataset only their models
    entries = gen.write_image("test", 0, 0)
    assert entries.gts == first.gts and len(entries.gt_infos) == len(first.gts)
    assert {g["obj_id"] for g in entries.gts} <= {1, 5, 6, 8}
    assert BopDataset(root).obj_ids == [1, 5, 6, 8]


def test_sensor_dataset_segments_end_to_end(tmp_path):
    cfg = SynthConfig(scenes=1, images=2, seed=2, objects=("1", "5", "6", "9"), splits=("test",), min_objects=3,
                      max_objects=4, sensor=SensorConfig(), distractors=2)
    root = generate_dataset(tmp_path / "s", cfg, progress=False)
    again = Generator(root, cfg).image("test", 0, 1)  # same configuration, same bytes
    stored = cv2.imread(str(root / "test/000000/depth/000001.png"), cv2.IMREAD_UNCHANGED)
    assert again.depth_raw.tobytes() == stored.tobytes()
    generate_dataset(root, cfg, progress=False)  # resumes: the recorded configuration matches
    ds = BopDataset(root)
    recs = list(ds.split("test").images())
    holes = sum(int((rec.mask_visib(i) & (rec.depth() == 0)).sum()) for rec in recs for i in range(len(rec.gts)))
    assert holes > 0  # the GT masks keep pixels whose depth the sensor lost
    info = [i for rec in recs for i in rec.gt_infos]
    assert any(i.px_count_valid < i.px_count_all for i in info)
    seg = extract_segments(root, "test", SegmentConfig(num_points=128, min_visible=50), progress=False)
    assert len(seg) > 0
    assert np.all(seg.points_camera()[..., 2] > 300.0)  # no point from a missing depth (it would sit at z = 0)
    visib = {(int(s), int(i), int(g)): inf.px_count_visib for rec in recs for g, inf in enumerate(rec.gt_infos)
             for s, i in [(rec.scene_id, rec.im_id)]}
    n_vis = [visib[(int(s), int(i), int(g))] for s, i, g in zip(seg.scene_ids, seg.im_ids, seg.gt_ids)]
    assert np.all(seg.n_visible <= np.array(n_vis)) and np.any(seg.n_visible < np.array(n_vis))


def test_segments_skip_instances_whose_depth_is_missing(tmp_path):
    cfg = SynthConfig(scenes=1, images=1, seed=2, objects=("1", "5", "6"), splits=("test",), min_objects=3,
                      max_objects=3, sensor=SensorConfig())
    root = generate_dataset(tmp_path / "h", cfg, progress=False)
    rec = next(BopDataset(root).split("test").images())
    seg_cfg = SegmentConfig(num_points=64, min_visible=100)
    before = extract_image(rec, seg_cfg, BopDataset(root).models_info)
    gi = int(before.segments.gt_ids[0])
    depth = cv2.imread(str(rec.depth_path()), cv2.IMREAD_UNCHANGED)
    mask = rec.mask_visib(gi)
    keep = np.flatnonzero(mask.ravel() & (depth.ravel() > 0))[:60]  # 60 pixels of it keep their depth
    holed = depth.copy().ravel()
    holed[np.flatnonzero(mask.ravel())] = 0
    holed[keep] = depth.ravel()[keep]
    cv2.imwrite(str(rec.depth_path()), holed.reshape(depth.shape))
    rec = next(BopDataset(root).split("test").images())
    after = extract_image(rec, seg_cfg, BopDataset(root).models_info)
    assert gi not in after.segments.gt_ids
    assert after.skipped[gi].startswith("60 visible pixels with depth")


def test_cli_synth_sensor_flags(tmp_path):
    from keygnet.cli import main

    out = tmp_path / "cli"
    assert main(["synth", str(out), "--scenes", "1", "--images", "1", "--objects", "1", "5", "--split-names",
                 "test", "--sensor", "--distractors", "1", "--plane", "--quiet", "--min-objects", "2",
                 "--max-objects", "2"]) == 0
    rec = json.loads((out / "synth_config.json").read_text())
    assert rec["sensor"] == json.loads(json.dumps(SensorConfig().__dict__)) and rec["distractors"] == 1
    assert rec["plane"] is True
    assert "Depth sensor model" in (out / "dataset_info.md").read_text()


def test_generator_with_config_gives_the_images_of_that_config(tmp_path):
    cfg = SynthConfig(scenes=1, images=1, seed=4, objects=("1", "5"), splits=("test",), min_objects=2, max_objects=2)
    root = generate_dataset(tmp_path / "w", cfg, progress=False)
    other = SynthConfig(**{**cfg.__dict__, "sensor": SensorConfig(), "distractors": 1})
    a = Generator(root, cfg).with_config(other).image("test", 0, 0)
    b = Generator(root, other).image("test", 0, 0)
    assert a.depth_raw.tobytes() == b.depth_raw.tobytes() and a.rgb.tobytes() == b.rgb.tobytes()


def test_bench_data_degrades_the_test_split_only(tmp_path):
    from dataclasses import replace

    from keygnet.bench import DataConfig, get_preset, prepare_data

    assert "test_sensor" not in get_preset("tiny").to_json()["data"]  # older preset.json records still match
    with pytest.raises(ConfigError, match="DataConfig.test_distractors"):
        DataConfig(test_distractors=-1)
    cfg = DataConfig(scenes=1, images=1, objects=("1", "5"), points=32, min_visible=50, min_objects=2,
                     max_objects=2, depth_noise=1.0, test_sensor=True, test_distractors=1)
    assert replace(cfg, test_sensor=SensorConfig(edge_px=1)).test_sensor_config == SensorConfig(edge_px=1)
    data = prepare_data(tmp_path / "b", cfg, progress=False)
    train = json.loads((data.root / "synth_config.json").read_text())
    test = json.loads((data.test_dataset_root / "synth_config.json").read_text())
    assert data.test_dataset_root != data.root
    assert "sensor" not in train and "distractors" not in train and train["depth_noise"] == 1.0
    assert test["sensor"] == json.loads(json.dumps(SensorConfig().__dict__)) and test["distractors"] == 1
    assert test["depth_noise"] == 0.0
    assert len(data.train) and len(data.test)


def test_bench_data_can_degrade_the_training_split_too(tmp_path):
    from keygnet.bench import DataConfig, get_preset, prepare_data

    assert "train_sensor" not in get_preset("small").to_json()["data"]  # older preset.json records still match
    with pytest.raises(ConfigError, match="DataConfig.train_sensor"):
        DataConfig(train_sensor="yes")
    with pytest.raises(ConfigError, match="DataConfig.train_distractors"):
        DataConfig(train_distractors=51)
    cfg = DataConfig(scenes=1, images=1, objects=("1", "5"), points=32, min_visible=50, min_objects=2,
                     max_objects=2, train_sensor=SensorConfig(edge_px=1), train_distractors=1)
    data = prepare_data(tmp_path / "b", cfg, progress=False)
    train = json.loads((data.root / "synth_config.json").read_text())
    test = json.loads((data.test_dataset_root / "synth_config.json").read_text())
    assert data.test_dataset_root != data.root
    assert train["sensor"] == json.loads(json.dumps(SensorConfig(edge_px=1).__dict__)) and train["distractors"] == 1
    assert "sensor" not in test and "distractors" not in test
    assert len(data.train) and len(data.test)

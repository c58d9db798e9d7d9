"""The BOP reader: layout, laziness, per-image cameras, and clear errors on bad input."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from keygnet.bop import images as imgio
from keygnet.bop.dataset import BopDataset
from keygnet.bop.models import compute_model_info, read_model
from keygnet.errors import ConfigError, DataError

K_LM = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]


def make_dataset(root: Path, n_scenes=1, n_images=2, write_images=True, split="test", obj_ids=(1, 2)) -> Path:
    """A tiny BOP dataset: coloured boxes, one GT per object per image, images and masks."""
    (root / "models").mkdir(parents=True)
    info = {}
    for oid in obj_ids:
        mesh = trimesh.creation.box(extents=[40.0 + 10 * oid, 30.0, 20.0])
        mesh.visual.vertex_colors = np.tile([200, 100, 50, 255], (len(mesh.vertices), 1)).astype(np.uint8)
        mesh.export(root / "models" / f"obj_{oid:06d}.ply", encoding="binary")
        m = read_model(root / "models" / f"obj_{oid:06d}.ply", oid)
        info[str(oid)] = compute_model_info(m).to_json()
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    for s in range(n_scenes):
        sd = root / split / f"{s:06d}"
        for d in ("rgb", "depth", "mask", "mask_visib"):
            (sd / d).mkdir(parents=True)
        cam, gt = {}, {}
        for im in range(n_images):
            cam[str(im)] = {"cam_K": K_LM, "depth_scale": 0.1 if im % 2 else 1.0}
            gt[str(im)] = [{"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [60.0 * (j - 0.5), 0.0, 700.0],
                            "obj_id": oid} for j, oid in enumerate(obj_ids)]
            if write_images:
                imgio.write_rgb(sd / "rgb" / f"{im:06d}.png", np.full((480, 640, 3), 128, np.uint8))
                raw_mm = np.full((480, 640), 690.0)
                imgio.write_depth(sd / "depth" / f"{im:06d}.png", raw_mm, cam[str(im)]["depth_scale"])
                for j in range(len(obj_ids)):
                    m = np.zeros((480, 640), bool)
                    m[200:260, 300 + 20 * j:340 + 20 * j] = True
                    imgio.write_mask(sd / "mask" / f"{im:06d}_{j:06d}.png", m)
                    imgio.write_mask(sd / "mask_visib" / f"{im:06d}_{j:06d}.png", m)
        (sd / "scene_camera.json").write_text(json.dumps(cam))
        (sd / "scene_gt.json").write_text(json.dumps(gt))
    return root


def test_reads_the_real_lmo_sample(lmo_root):
    ds = BopDataset(lmo_root)
    assert ds.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    assert ds.models_info[10].symmetries_discrete.shape == (1, 4, 4)
    assert ds.models_info[1].diameter == pytest.approx(102.099)
    assert ds.splits() == ["test"]
    scene = ds.split("test").scene(2)
    rec = scene.image(3)
    assert len(rec.gts) == 8 and len(rec.gt_infos) == 8
    assert rec.K[0, 0] == pytest.approx(572.4114)
    depth = rec.depth()
    assert depth.shape == (480, 640) and depth.dtype == np.float64 and depth.max() > 500
    assert rec.rgb().shape == (480, 640, 3)
    m = ds.model(1)
    assert m.colors is not None and m.normals is not None and m.faces.shape[1] == 3
    e = ds.model(1, eval=True)
    assert e.colors is None and len(e.vertices) < len(m.vertices)
    targets = ds.test_targets()
    assert len(targets) == 8 and targets[0].scene_id == 2
    with pytest.raises(DataError, match="mask_visib"):
        rec.mask_visib(0)


def test_model_info_matches_shipped_values(lmo_root):
    ds = BopDataset(lmo_root)
    for oid in ds.obj_ids:
        info = compute_model_info(ds.model(oid))
        assert info.diameter == pytest.approx(ds.models_info[oid].diameter, abs=1e-2)
        np.testing.assert_allclose(info.min_xyz, ds.models_info[oid].min_xyz, atol=1e-3)
        np.testing.assert_allclose(info.size_xyz, ds.models_info[oid].size_xyz, atol=1e-3)


def test_per_image_depth_scale_and_masks(tmp_path):
    root = make_dataset(tmp_path / "ds")
    ds = BopDataset(root)
    sc = ds.split("test").scene(0)
    for im in sc.im_ids:
        rec = sc.image(im)
        np.testing.assert_allclose(rec.depth(), 690.0)  # stored with depth_scale 1.0 and 0.1
        assert rec.has_masks() and rec.mask_visib(1).sum() == 60 * 40
    assert len(list(ds.split("test").images())) == 2


def test_listing_a_large_dataset_reads_no_image(tmp_path, monkeypatch):
    root = make_dataset(tmp_path / "big", n_scenes=50, n_images=1000, write_images=False)

    def boom(*a, **k):
        raise AssertionError("an image was read while listing")

    monkeypatch.setattr(imgio.cv2, "imread", boom)
    ds = BopDataset(root)
    sp = ds.split("test")
    assert len(sp.scene_ids) == 50
    n = 0
    for rec in sp.images():
        n += len(rec.gts)
    assert n == 50 * 1000 * 2


def test_itodd_gray_and_tif(tmp_path):
    root = make_dataset(tmp_path / "gray_ds", write_images=False)
    sd = root / "test" / "000000"
    shutil.rmtree(sd / "rgb")
    (sd / "gray").mkdir()
    import cv2

    cv2.imwrite(str(sd / "gray" / "000000.tif"), np.full((480, 640), 90, np.uint8))
    cv2.imwrite(str(sd / "depth" / "000000.tif"), np.full((480, 640), 7000, np.uint16))
    rec = BopDataset(root).split("test").scene(0).image(0)
    assert rec.rgb().shape == (480, 640, 3) and rec.rgb()[0, 0, 0] == 90
    np.testing.assert_allclose(rec.depth(), 7000.0)
    assert BopDataset(root).visib_delta == 15.0
    shutil.copytree(root, tmp_path / "itodd")
    assert BopDataset(tmp_path / "itodd").visib_delta == 5.0


@pytest.mark.parametrize("case, match", [
    ("missing_models", "models folder not found"),
    ("bad_json", "malformed JSON"),
    ("unknown_obj", "object id 7 is not in models_info.json"),
    ("no_ply", "model PLY of object 2 not found"),
    ("missing_rgb", "colour file is absent"),
    ("missing_mask", "mask_visib of GT 1"),
    ("depth_dtype", "dtype uint8"),
    ("bad_pose", "'cam_R_m2c' must have 9 numbers"),
    ("metres", "looks like metres"),
    ("missing_split", "split folder not found"),
    ("no_depth_scale", "image 1: missing 'depth_scale'"),
    ("text_depth_scale", "'depth_scale' must be a number"),
    ("unlisted_image", "image 0 of scene_gt.json is not listed"),
])
def test_bad_input_names_the_file_and_problem(tmp_path, case, match):
    root = make_dataset(tmp_path / "ds")
    sd = root / "test" / "000000"

    def read():
        ds = BopDataset(root)
        if case == "missing_split":
            ds.split("train_pbr")
        ds.split("test").scene(0).im_ids  # the listing: what `segments` walks
        rec = ds.split("test").scene(0).image(0)
        ds.model(2)
        rec.rgb()
        rec.depth()
        rec.mask_visib(1)

    expected_file = {
        "missing_models": "models", "bad_json": "scene_gt.json", "unknown_obj": "scene_gt.json",
        "no_ply": "obj_000002.ply", "missing_rgb": "000000.png", "missing_mask": "000000_000001.png",
        "depth_dtype": "000000.png", "bad_pose": "scene_gt.json", "metres": "models_info.json",
        "missing_split": "train_pbr", "no_depth_scale": "scene_camera.json", "text_depth_scale": "scene_camera.json",
        "unlisted_image": "scene_camera.json",
    }[case]
    if case == "missing_models":
        shutil.rmtree(root / "models")
    elif case == "bad_json":
        (sd / "scene_gt.json").write_text('{"0": [ {"obj_id": 1,, }]}')
    elif case == "unknown_obj":
        gt = json.loads((sd / "scene_gt.json").read_text())
        gt["0"][0]["obj_id"] = 7
        (sd / "scene_gt.json").write_text(json.dumps(gt))
    elif case == "no_ply":
        (root / "models" / "obj_000002.ply").unlink()
    elif case == "missing_rgb":
        (sd / "rgb" / "000000.png").unlink()
    elif case == "missing_mask":
        (sd / "mask_visib" / "000000_000001.png").unlink()
    elif case == "depth_dtype":
        imgio.write_rgb(sd / "depth" / "000000.png", np.zeros((480, 640, 3), np.uint8))
        import cv2

        cv2.imwrite(str(sd / "depth" / "000000.png"), np.zeros((480, 640), np.uint8))
    elif case == "bad_pose":
        gt = json.loads((sd / "scene_gt.json").read_text())
        gt["0"][0]["cam_R_m2c"] = [1, 0, 0]
        (sd / "scene_gt.json").write_text(json.dumps(gt))
    elif case == "metres":
        info = json.loads((root / "models" / "models_info.json").read_text())
        info["1"]["diameter"] = 0.05
        (root / "models" / "models_info.json").write_text(json.dumps(info))
    elif case in ("no_depth_scale", "text_depth_scale", "unlisted_image"):
        cam = json.loads((sd / "scene_camera.json").read_text())
        if case == "unlisted_image":  # in scene_gt.json, rgb/, depth/: skipping it would drop its instances
            del cam["0"]
        elif case == "no_depth_scale":  # a default of 1.0 would read LM-O's depth 10x too far
            del cam["1"]["depth_scale"]
        else:
            cam["0"]["depth_scale"] = "0.1"
        (sd / "scene_camera.json").write_text(json.dumps(cam))
    with pytest.raises(DataError, match=match) as exc:
        read()
    assert expected_file in str(exc.value)


@pytest.mark.parametrize("name", ["../ds/test", "test/../test", "/abs", "", ".."])
def test_a_split_name_is_one_folder_of_the_root(tmp_path, name, capsys):
    from keygnet.cli import main

    root = make_dataset(tmp_path / "ds")
    with pytest.raises(ConfigError, match="split name"):
        BopDataset(root).split(name)
    assert main(["segments", str(root), "--split", name, "--out", str(tmp_path / "s.npz"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "split name" in err[0]


def test_gt_info_count_mismatch_is_an_error(tmp_path):
    root = make_dataset(tmp_path / "ds")
    sd = root / "test" / "000000"
    entry = {"bbox_obj": [0, 0, 1, 1], "bbox_visib": [0, 0, 1, 1], "px_count_all": 1, "px_count_valid": 1,
             "px_count_visib": 1, "visib_fract": 1.0}
    (sd / "scene_gt_info.json").write_text(json.dumps({"0": [entry], "1": [entry, entry]}))
    sc = BopDataset(root).split("test").scene(0)
    assert len(sc.image(1).gt_infos) == 2
    with pytest.raises(DataError, match="1 entries but scene_gt.json lists 2"):
        sc.image(0)

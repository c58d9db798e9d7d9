"""The synthetic BOP generator: BOP validity, GT consistency with pixels, determinism, resume, the command."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import os

import pytest

from keygnet.bop.dataset import BopDataset
from keygnet.bop.masks import calc_2d_bbox, derive_masks, distance_image
from keygnet.bop.render import Renderer
from keygnet.bop.shapes import SHAPE_IDS
from keygnet.bop.surface import SurfaceDistance
from keygnet.bop.synth import SynthConfig, generate_dataset, select_objects
from keygnet.data import LMO_SAMPLE
from keygnet.cli import main as cli_main
from keygnet.errors import ConfigError
from keygnet.geometry import backproject, inverse_transform_points, is_rotation

LMO_IDS = [1, 5, 6, 8, 9, 10, 11, 12]


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_layout_and_files(synth_root):
    """Every file a BOP reader expects exists, under BOP's names, with BOP's JSON keys."""
    ds = BopDataset(synth_root)
    assert ds.obj_ids == LMO_IDS + [101, 102, 103]
    assert ds.splits() == ["train_pbr", "test"]
    for oid in ds.obj_ids:
        assert (synth_root / "models" / f"obj_{oid:06d}.ply").is_file()
        assert (synth_root / "models_eval" / f"obj_{oid:06d}.ply").is_file()
    assert json.loads((synth_root / "camera.json").read_text()) == {
        "cx": 325.2611, "cy": 242.04899, "depth_scale": 0.1, "fx": 572.4114, "fy": 573.57043, "height": 480,
        "width": 640}
    assert (synth_root / "dataset_info.md").is_file()
    for split, ext in (("train_pbr", ".jpg"), ("test", ".png")):
        sp = ds.split(split)
        assert sp.scene_ids == [0, 1]
        for scene in sp.scenes():
            cam = json.loads((scene.path / "scene_camera.json").read_text())
            gt = json.loads((scene.path / "scene_gt.json").read_text())
            info = json.loads((scene.path / "scene_gt_info.json").read_text())
            assert list(cam) == list(gt) == list(info) == ["0", "1", "2"]
            for im in cam:
                assert set(cam[im]) == {"cam_K", "cam_R_w2c", "cam_t_w2c", "depth_scale"}
                assert 3 <= len(gt[im]) <= 6 and len(info[im]) == len(gt[im])
                assert len({g["obj_id"] for g in gt[im]}) == len(gt[im])
                for g, i in zip(gt[im], info[im]):
                    assert set(g) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
                    assert set(i) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                                      "visib_fract"}
            for rec in (scene.image(i) for i in scene.im_ids):
                assert rec.rgb_path().suffix == ext and rec.depth_path().suffix == ".png"
                assert rec.has_masks(visib=True) and rec.has_masks(visib=False)
                assert rec.rgb().shape == (480, 640, 3)
                assert rec.depth_scale == 0.1
                np.testing.assert_allclose(rec.K, [[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    # the images decode with imageio as the BOP toolkit reads them (16-bit depth, 0/255 masks)
    import imageio.v3 as iio
    rec = next(iter(ds.split("test").images()))
    raw = iio.imread(rec.depth_path())
    assert raw.dtype == np.uint16 and raw.shape == (480, 640)
    np.testing.assert_array_equal(raw.astype(np.float64) * 0.1, rec.depth())
    assert set(np.unique(iio.imread(rec.mask_visib_path(0))).tolist()) <= {0, 255}
    # models_info: LM-O entries exactly as shipped, shapes with their symmetries
    info = json.loads((synth_root / "models" / "models_info.json").read_text())
    shipped = json.loads((LMO_SAMPLE / "models" / "models_info.json").read_text())
    for oid in LMO_IDS:
        assert info[str(oid)] == shipped[str(oid)]
    assert "symmetries_continuous" in info["101"] and len(info["102"]["symmetries_discrete"]) == 3
    assert "symmetries_discrete" not in info["103"] and "symmetries_continuous" not in info["103"]
    # test targets: objects with at least 10% visible, as BOP19 lists them
    targets = ds.test_targets()
    expect = []
    for rec in ds.split("test").images():
        for g, i in zip(rec.gts, rec.gt_infos):
            if i.visib_fract >= 0.1:
                expect.append((rec.scene_id, rec.im_id, g.obj_id, 1))
    assert sorted((t.scene_id, t.im_id, t.obj_id, t.inst_count) for t in targets) == sorted(expect)


def test_poses_and_depth_ranges(synth_root):
    """Rotations are proper, objects 0.4-1.5 m away, world camera pose consistent, mutual occlusion present."""
    ds = BopDataset(synth_root)
    fracs = []
    for split in ds.splits():
        for rec in ds.split(split).images():
            cam = rec.camera
            assert is_rotation(cam.R_w2c)
            depth = rec.depth()
            for i, (g, inf) in enumerate(zip(rec.gts, rec.gt_infos)):
                assert is_rotation(g.R)
                m = rec.mask_visib(i) & (depth > 0)
                if m.any():
                    assert 400.0 <= depth[m].min() and depth[m].max() <= 1500.0
                assert 400.0 < g.t[2] < 1500.0
                fracs.append(inf.visib_fract)
    fracs = np.array(fracs)
    assert (fracs < 0.9).sum() >= 5 and (fracs > 0.5).mean() > 0.6  # occlusion happens, objects mostly seen


def test_masks_and_gt_info_agree_with_pixels(synth_root):
    """mask/ is the render of the GT pose, mask_visib/ BOP's rule on the stored depth, gt_info their counts."""
    ds = BopDataset(synth_root)
    ren = Renderer.from_dataset(ds)
    for rec in list(ds.split("test").images())[:3]:
        depth = rec.depth()
        dist_im = distance_image(depth, rec.K)
        for i, (g, inf) in enumerate(zip(rec.gts, rec.gt_infos)):
            r = ren.render(g.obj_id, g.R, g.t, rec.K, 640, 480)
            mask, vis = rec.mask(i), rec.mask_visib(i)
            np.testing.assert_array_equal(mask, r.mask)
            dist_gt = distance_image(r.depth, rec.K)
            rule = ((dist_gt.astype(np.float32) - dist_im.astype(np.float32) <= 15.0) | (dist_im == 0)) & mask
            np.testing.assert_array_equal(vis, rule)
            assert inf.px_count_visib == vis.sum() and inf.px_count_valid == int((mask & (depth > 0)).sum())
            assert inf.px_count_all >= mask.sum()
            assert inf.visib_fract == pytest.approx(inf.px_count_visib / inf.px_count_all)
            if inf.px_count_visib:
                ys, xs = np.nonzero(vis)
                assert tuple(inf.bbox_visib) == calc_2d_bbox(xs, ys)
                if inf.px_count_all == mask.sum():
                    ys, xs = np.nonzero(mask)
                    assert tuple(inf.bbox_obj) == calc_2d_bbox(xs, ys)


def test_visible_pixels_lie_on_the_posed_model(synth_root):
    """Back-projected visible depth, moved into the object frame, lies on the model surface (~0.05 mm)."""
    ds = BopDataset(synth_root)
    surfaces = {}
    for split in ds.splits():
        rec = next(iter(ds.split(split).images()))
        depth = rec.depth()
        for i, g in enumerate(rec.gts):
            m = rec.mask_visib(i) & (depth > 0)
            vs, us = np.nonzero(m)
            if len(us) < 50:
                continue
            sel = np.linspace(0, len(us) - 1, min(len(us), 800)).astype(int)
            p = inverse_transform_points(backproject(depth[vs[sel], us[sel]], rec.K, us[sel], vs[sel]), g.R, g.t)
            sd = surfaces.setdefault(g.obj_id, SurfaceDistance.from_model(ds.model(g.obj_id)))
            d = sd.distance(p)
            assert np.median(d) < 0.1 and np.quantile(d, 0.9) < 1.0, (split, g.obj_id)


def test_derive_masks_reproduces_generated_masks(synth_root, tmp_path):
    """keygnet masks on the written depth gives the generator's masks and gt_info byte for byte."""
    root = _copy(synth_root, tmp_path / "copy")
    scene = root / "test" / "000001"
    ref = {p.name: p.read_bytes() for d in ("mask", "mask_visib") for p in (scene / d).glob("*.png")}
    ref_info = (scene / "scene_gt_info.json").read_bytes()
    shutil.rmtree(scene / "mask")
    shutil.rmtree(scene / "mask_visib")
    (scene / "scene_gt_info.json").unlink()
    rep = derive_masks(root, "test", progress=False)
    assert rep.images == 3 and len(rep.gt_info_written) == 1
    got = {p.name: p.read_bytes() for d in ("mask", "mask_visib") for p in (scene / d).glob("*.png")}
    assert set(got) == set(ref)
    assert all(np.array_equal(_png(got[k]), _png(ref[k])) for k in ref)
    assert (scene / "scene_gt_info.json").read_bytes() == ref_info


def _png(data: bytes) -> np.ndarray:
    import cv2
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def test_same_seed_same_bytes_and_resume(tmp_path, lmo_root):
    cfg = SynthConfig(scenes=2, images=2, seed=5, objects=("mug", "box", "duck", "9"), splits=("test",),
                      lmo_root=str(lmo_root))
    a = generate_dataset(tmp_path / "a", cfg, progress=False)
    b = generate_dataset(tmp_path / "b", cfg, progress=False)
    ha = _hashes(a)
    assert ha == _hashes(b)
    assert len([k for k in ha if k.endswith(".png") and "/rgb/" in k]) == 4
    # another seed gives other images
    c = generate_dataset(tmp_path / "c", SynthConfig(**{**cfg.__dict__, "seed": 6}), progress=False)
    assert _hashes(c)["test/000000/rgb/000000.png"] != ha["test/000000/rgb/000000.png"]
    # resume: a scene without its scene_gt_info.json is regenerated, identical; complete scenes are kept
    (a / "test/000001/scene_gt_info.json").unlink()
    (a / "test/000001/rgb/000001.png").unlink()
    (a / "test/000000/rgb/000000.png").write_bytes(b"kept")
    model = a / "models" / "obj_000009.ply"
    os.utime(model, ns=(10**9, 10**9))  # a known mtime: a rewrite in place would change it, a replace the inode
    inode = model.stat().st_ino
    generate_dataset(a, cfg, progress=False)
    # the copied LM-O model is not rewritten on resume: a bench worker may be reading it while another resumes
    assert model.stat().st_ino == inode and model.stat().st_mtime_ns == 10**9
    h2 = _hashes(a)
    assert h2["test/000001/rgb/000001.png"] == ha["test/000001/rgb/000001.png"]
    assert h2["test/000001/scene_gt_info.json"] == ha["test/000001/scene_gt_info.json"]
    assert (a / "test/000000/rgb/000000.png").read_bytes() == b"kept"
    # another configuration in the same folder is refused, unless forced
    other = SynthConfig(**{**cfg.__dict__, "images": 3})
    with pytest.raises(ConfigError, match="another configuration"):
        generate_dataset(a, other, progress=False)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(ConfigError, match="not a keygnet synthetic dataset"):
        generate_dataset(tmp_path / "junk", cfg, progress=False)


@pytest.mark.slow
def test_workers_give_the_same_bytes(tmp_path, lmo_root):
    cfg = SynthConfig(scenes=2, images=2, seed=1, objects=("shapes", "5"), splits=("train_pbr",),
                      lmo_root=str(lmo_root))
    one = generate_dataset(tmp_path / "one", cfg, workers=1, progress=False)
    two = generate_dataset(tmp_path / "two", cfg, workers=2, progress=False)
    assert _hashes(one) == _hashes(two)


def test_depth_noise(tmp_path):
    cfg = SynthConfig(scenes=1, images=1, seed=2, objects=("shapes",), splits=("test",), depth_noise=2.0)
    root = generate_dataset(tmp_path / "n", cfg, progress=False)
    ds = BopDataset(root)
    rec = next(ds.split("test").images())
    ren = Renderer.from_dataset(ds)
    depth = rec.depth()
    diffs = []
    for i, g in enumerate(rec.gts):
        r = ren.render(g.obj_id, g.R, g.t, rec.K, 640, 480)
        own = r.mask & rec.mask_visib(i) & (np.abs(depth - r.depth) < 10)
        diffs.append((depth - r.depth)[own])
    d = np.concatenate(diffs)
    assert 1.7 < d.std() < 2.3 and abs(d.mean()) < 0.2


def test_select_objects(lmo_root):
    sel = select_objects(["all"], LMO_IDS)
    assert sel.obj_ids == LMO_IDS + sorted(SHAPE_IDS.values())
    assert select_objects(["shapes"], []).lmo_ids == ()
    assert select_objects(["5", "mug", "106"], LMO_IDS).obj_ids == [5, 103, 106]
    with pytest.raises(ConfigError, match="LM-O models are needed"):
        select_objects(["lmo"], [])
    with pytest.raises(ConfigError, match="neither"):
        select_objects(["77"], LMO_IDS)
    with pytest.raises(ConfigError, match="unknown object"):
        select_objects(["teapot"], LMO_IDS)
    with pytest.raises(ConfigError):
        SynthConfig(min_objects=4, max_objects=2).validate()


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = cli_main(["synth", str(out), "--scenes", "1", "--images", "1", "--objects", "shapes", "--split-names",
                   "test", "--seed", "3", "--quiet", "--max-objects", "4"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "test: 1 scenes, 1 images" in text
    ds = BopDataset(out)
    assert ds.obj_ids == sorted(SHAPE_IDS.values())
    assert len(next(ds.split("test").images()).gts) <= 4
    assert cli_main(["synth", str(out), "--scenes", "2", "--quiet", "--objects", "shapes"]) == 2  # other config


def test_views_per_layout_share_the_arrangement(tmp_path):
    cfg = SynthConfig(scenes=1, images=3, seed=4, objects=("shapes",), splits=("test",), views_per_layout=2)
    ds = BopDataset(generate_dataset(tmp_path / "v", cfg, progress=False))
    recs = list(ds.split("test").images())

    def world(rec):  # object-to-world poses: R_w2c^T (R_m2c, t_m2c - t_w2c)
        c = rec.camera
        return [(g.obj_id, c.R_w2c.T @ g.R, c.R_w2c.T @ (g.t - c.t_w2c)) for g in rec.gts]

    a, b, c = (world(r) for r in recs)
    assert [x[0] for x in a] == [x[0] for x in b]
    for (_, Ra, ta), (_, Rb, tb) in zip(a, b):
        np.testing.assert_allclose(Ra, Rb, atol=1e-9)
        np.testing.assert_allclose(ta, tb, atol=1e-6)
        assert abs(ta[2]) < 2000  # world frame: table plane z = 0, objects above it
    assert not np.allclose(recs[0].camera.R_w2c, recs[1].camera.R_w2c)  # another view of it
    assert [x[0] for x in a] != [x[0] for x in c] or not np.allclose(a[0][1], c[0][1])  # a new arrangement


@pytest.mark.slow
def test_derive_masks_with_workers(synth_root, tmp_path):
    root = _copy(synth_root, tmp_path / "w")
    ref = _hashes(root / "train_pbr")
    for scene in (root / "train_pbr").iterdir():
        shutil.rmtree(scene / "mask_visib")
        (scene / "scene_gt_info.json").unlink()
    rep = derive_masks(root, "train_pbr", workers=2, progress=False)
    assert rep.images == 6 and len(rep.gt_info_written) == 2
    got = _hashes(root / "train_pbr")
    assert {k: v for k, v in got.items() if "mask_visib" not in k} == {k: v for k, v in ref.items() if "mask_visib" not in k}
    for k in ref:
        if "mask_visib" in k:
            assert np.array_equal(_png((root / "train_pbr" / k).read_bytes()), _png((synth_root / "train_pbr" / k).read_bytes()))


def test_write_image_entries_by_name(synth_root, tmp_path):
    """Rewriting an image gives the entries already in its scene's JSON, by field name."""
    from conftest import SYNTH_FIXTURE
    from keygnet.bop.synth import Generator

    root = tmp_path / "copy"
    shutil.copytree(synth_root, root)
    gen = Generator(root, SynthConfig(**SYNTH_FIXTURE, lmo_root=str(LMO_SAMPLE)))
    e = gen.write_image("test", 0, 1)
    scene = root / "test" / "000000"
    assert e.im_id == 1
    assert e.camera["cam_R_w2c"] == pytest.approx(json.loads((scene / "scene_camera.json").read_text())["1"]["cam_R_w2c"])
    assert len(e.gts) == len(e.gt_infos) == len(json.loads((scene / "scene_gt.json").read_text())["1"])

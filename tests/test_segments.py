"""Segment extraction and its cache."""

import json
from pathlib import Path

import numpy as np
import pytest

from keygnet.errors import DataError
from keygnet.segments import (SegmentConfig, SegmentSet, empty_segments, extract_segments, remove_outliers,
                              resample_indices, surface_distances)


def random_set(n=10, pts=16, seed=0):
    rng = np.random.default_rng(seed)
    from keygnet.geometry import random_rotations

    return SegmentSet(points=rng.normal(size=(n, pts, 3)).astype(np.float32),
                      colors=rng.random((n, pts, 3)).astype(np.float32),
                      obj_ids=np.array([1, 2] * (n // 2), np.int32), scene_ids=np.zeros(n, np.int32),
                      im_ids=np.arange(n, dtype=np.int32), gt_ids=np.zeros(n, np.int32),
                      R_m2c=random_rotations(n, rng), t_m2c=rng.normal(size=(n, 3)) * 100,
                      K=np.repeat(np.eye(3)[None], n, 0), n_visible=np.full(n, 500, np.int32),
                      visib_fract=np.full(n, 0.5, np.float32), meta={"dataset": "x"})


def test_resample_never_pads_and_is_seeded():
    rng = np.random.default_rng(0)
    idx = resample_indices(10, 25, rng)
    assert len(idx) == 25 and set(idx) == set(range(10))  # every point kept, repeats fill the rest
    idx = resample_indices(100, 25, np.random.default_rng(1))
    assert len(np.unique(idx)) == 25
    np.testing.assert_array_equal(idx, resample_indices(100, 25, np.random.default_rng(1)))
    with pytest.raises(ValueError):
        resample_indices(0, 5, rng)


def test_remove_outliers_drops_far_and_isolated_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, size=(2000, 3))
    pts = np.vstack([pts, [[100.0, 0, 0]], [[0, 0, 29.0]]])  # outside the box; inside the margin but isolated
    keep = remove_outliers(pts, np.full(3, -20.0), np.full(3, 20.0), margin_mm=10, radius_mm=5, min_neighbors=3)
    assert keep[:2000].mean() > 0.99
    assert not keep[2000] and not keep[2001]


def test_save_load_roundtrip_subset_and_split(tmp_path):
    s = random_set(10)
    p = s.save(tmp_path / "c.npz")
    t = SegmentSet.load(p)
    np.testing.assert_array_equal(t.points, s.points)
    assert t.meta == {"dataset": "x"} and len(t) == 10 and t.num_points == 16
    assert t.object_ids == [1, 2] and len(t.of_object(2)) == 5
    tr, va = t.split(0.4, seed=3)
    assert len(tr) + len(va) == 10 and set(tr.im_ids).isdisjoint(va.im_ids)
    assert sorted(np.unique(va.obj_ids)) == [1, 2]
    tr2, _ = t.split(0.4, seed=3)
    np.testing.assert_array_equal(tr.im_ids, tr2.im_ids)
    pc = t.points_camera()
    np.testing.assert_allclose(pc[3], t.points[3] @ t.R_m2c[3].T + t.t_m2c[3], rtol=1e-5, atol=1e-3)
    assert len(SegmentSet.concatenate([t, empty_segments(16)])) == 10


def test_load_rejects_bad_caches(tmp_path):
    with pytest.raises(DataError, match="not found"):
        SegmentSet.load(tmp_path / "none.npz")
    np.savez(tmp_path / "x.npz", points=np.zeros((2, 4, 3)))
    with pytest.raises(DataError, match="missing arrays"):
        SegmentSet.load(tmp_path / "x.npz")
    s = random_set(4)
    s.points[0, 0, 0] = np.nan
    s.save(tmp_path / "nan.npz")
    with pytest.raises(DataError, match="NaN"):
        SegmentSet.load(tmp_path / "nan.npz")
    np.save(tmp_path / "one.npy", np.zeros((2, 4, 3)))
    (tmp_path / "one.npy").rename(tmp_path / "one.npz")
    with pytest.raises(DataError, match="a single array"):
        SegmentSet.load(tmp_path / "one.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="cannot read"):
        SegmentSet.load(tmp_path / "junk.npz")


def _with(z, **changes):
    return {**z, **changes}


@pytest.mark.parametrize("change, match", [
    (lambda z: _with(z, R_m2c=np.where(np.arange(4)[:, None, None] == 0, np.nan, z["R_m2c"])), "'R_m2c' contains NaN"),
    (lambda z: _with(z, R_m2c=z["R_m2c"].reshape(4, 9)), "'R_m2c' must have shape \\(S, 3, 3\\)"),
    (lambda z: _with(z, R_m2c=z["R_m2c"] * 2.0), "'R_m2c' of segment 0 is not a rotation"),
    (lambda z: _with(z, R_m2c=-z["R_m2c"]), "is not a rotation"),  # a reflection: det -1
    (lambda z: _with(z, t_m2c=np.full((4, 3), np.inf)), "'t_m2c' contains NaN"),
    (lambda z: _with(z, K=z["K"][:, :2]), "'K' must have shape"),
    (lambda z: _with(z, K=z["K"] * 0.0), "focal length <= 0"),
    (lambda z: _with(z, colors=z["colors"] * 255.0), "'colors' must be in \\[0, 1\\]"),
    (lambda z: _with(z, points=z["points"].astype(str)), "'points' must hold numbers"),
    (lambda z: _with(z, obj_ids=z["obj_ids"].astype(np.float64)), "'obj_ids' must hold integers"),
    (lambda z: _with(z, meta=np.array(json.dumps([1, 2]))), "'meta' must be a JSON object"),
    (lambda z: _with(z, meta=np.array(json.dumps({"dataset": 7}))), "meta 'dataset' must be a path string"),
])
def test_load_checks_every_field(tmp_path, change, match):
    """What a damaged or hand-made cache would otherwise take into voting and fitting (tracebacks there, or silently
    wrong poses): refused on load, naming the file and the field."""
    s = random_set(4)
    s.save(tmp_path / "ok.npz")
    with np.load(tmp_path / "ok.npz") as z:
        arrays = change({k: z[k] for k in z.files})
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError, match=match) as exc:
        SegmentSet.load(tmp_path / "bad.npz")
    assert "bad.npz" in str(exc.value)


def test_surface_distance_of_points_on_a_box():
    import trimesh

    m = trimesh.creation.box(extents=[20.0, 20.0, 20.0])
    pts = np.array([[10.0, 0, 0], [0, 0, 13.0], [0, 0, 0]])
    d = surface_distances(pts, m.vertices, m.faces, samples=200_000)
    np.testing.assert_allclose(d, [0.0, 3.0, 10.0], atol=0.2)


def test_config_key_changes_with_settings():
    assert SegmentConfig().key() == SegmentConfig().key()
    assert SegmentConfig(num_points=512).key() != SegmentConfig().key()


def test_synthetic_segments_lie_on_the_model_surface(synth_root, tmp_path):
    from keygnet.bop.dataset import BopDataset
    from keygnet.segments import extract_segments

    seg = extract_segments(synth_root, "test", SegmentConfig(num_points=256), out=tmp_path / "s.npz", progress=False)
    assert len(seg) >= 6 and seg.points.dtype == np.float32 and seg.points.shape[1:] == (256, 3)
    assert (seg.colors >= 0).all() and (seg.colors <= 1).all() and seg.colors.std() > 0.02
    assert (seg.n_visible >= 100).all()
    ds = BopDataset(synth_root)
    for oid in seg.object_ids:
        s = seg.of_object(oid)
        m = ds.model(oid)
        d = surface_distances(s.points.reshape(-1, 3), m.vertices, m.faces)
        assert np.median(d) < 1.5, (oid, np.median(d))
    # the pose metadata maps the object-frame points back onto the measured depth
    rec = ds.split("test").scene(int(seg.scene_ids[0])).image(int(seg.im_ids[0]))
    pc = seg.points_camera()[0]
    uv = (pc @ rec.K.T)[:, :2] / pc[:, 2:3]
    depth = rec.depth()
    d_meas = depth[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)]
    np.testing.assert_allclose(d_meas, pc[:, 2], atol=1.0)


def test_extraction_is_deterministic_and_independent_of_workers(synth_root, tmp_path):
    from keygnet.segments import extract_segments

    a = extract_segments(synth_root, "test", SegmentConfig(num_points=64, seed=3), progress=False)
    b = extract_segments(synth_root, "test", SegmentConfig(num_points=64, seed=3), workers=2, progress=False)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.obj_ids, b.obj_ids)
    c = extract_segments(synth_root, "test", SegmentConfig(num_points=64, seed=4), progress=False)
    assert not np.array_equal(a.points, c.points)


def test_interrupted_extraction_resumes_without_redoing_finished_scenes(synth_root, tmp_path, monkeypatch):
    import keygnet.segments as segmod

    out = tmp_path / "cache.npz"
    cfg = SegmentConfig(num_points=64)
    real = segmod.extract_image
    calls = []

    def crash_in_scene_1(rec, config, infos):
        if rec.scene_id == 1:
            raise KeyboardInterrupt
        calls.append(rec.scene_id)
        return real(rec, config, infos)

    monkeypatch.setattr(segmod, "extract_image", crash_in_scene_1)
    with pytest.raises(KeyboardInterrupt):
        segmod.extract_segments(synth_root, "test", cfg, out=out, progress=False)
    assert not out.exists() and calls == [0, 0, 0]
    assert len(list((tmp_path / "cache.npz.parts").glob("scene_000000_*.npz"))) == 1

    calls.clear()

    def count(rec, config, infos):
        calls.append(rec.scene_id)
        return real(rec, config, infos)

    monkeypatch.setattr(segmod, "extract_image", count)
    resumed = segmod.extract_segments(synth_root, "test", cfg, out=out, progress=False)
    assert calls == [1, 1, 1]  # scene 0 was not redone
    fresh = segmod.extract_segments(synth_root, "test", cfg, progress=False)
    np.testing.assert_array_equal(resumed.points, fresh.points)
    assert out.exists() and not (tmp_path / "cache.npz.parts").exists()


def test_missing_masks_name_the_command(tmp_path, synth_root):
    import shutil

    from keygnet.segments import extract_segments

    root = tmp_path / "ds"
    shutil.copytree(synth_root, root)
    shutil.rmtree(root / "test" / "000000" / "mask_visib")
    with pytest.raises(DataError, match="keygnet masks"):
        extract_segments(root, "test", progress=False)


def test_real_lmo_frame_segments_after_derived_masks(lmo_root, tmp_path):
    import shutil

    from keygnet.bop.dataset import BopDataset
    from keygnet.bop.masks import derive_masks
    from keygnet.segments import extract_segments

    root = tmp_path / "lmo"
    shutil.copytree(lmo_root, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    derive_masks(root, "test", progress=False)
    seg = extract_segments(root, "test", progress=False)
    ds = BopDataset(root)
    assert seg.object_ids == ds.obj_ids  # all 8 objects have >= 100 visible pixels with depth
    for i in range(len(seg)):
        m = ds.model(int(seg.obj_ids[i]))
        d = surface_distances(seg.points[i], m.vertices, m.faces)
        assert np.median(d) < 4.0, (seg.obj_ids[i], np.median(d))


def test_cached_segments_reuse_a_matching_cache_and_redo_any_other(synth_root, tmp_path, monkeypatch):
    import keygnet.segments as segmod

    cfg = SegmentConfig(num_points=64, seed=1)
    path = tmp_path / "c.npz"
    first = segmod.cached_segments(synth_root, "test", cfg, path, progress=False)
    calls = []
    real = segmod.extract_segments
    monkeypatch.setattr(segmod, "extract_segments", lambda *a, **k: calls.append(a) or real(*a, **k))
    again = segmod.cached_segments(synth_root, "test", cfg, path, progress=False)
    assert calls == [] and np.array_equal(again.points, first.points)  # same dataset, split, config: read back
    other = segmod.cached_segments(synth_root, "test", SegmentConfig(num_points=64, seed=2), path, progress=False)
    assert len(calls) == 1 and not np.array_equal(other.points, first.points)  # another config: extracted again
    assert SegmentSet.load(path).meta["config"]["seed"] == 2  # and the cache now holds it
    segmod.cached_segments(synth_root, "train_pbr", SegmentConfig(num_points=64, seed=2), path, progress=False)
    assert len(calls) == 2  # another split: extracted again


def test_dataset_root_of_prefers_the_override_then_the_cache(tmp_path):
    from pathlib import Path

    from keygnet.segments import dataset_root_of

    seg = empty_segments(8, {"dataset": "/data/lmo"})
    assert dataset_root_of(seg) == Path("/data/lmo")
    assert dataset_root_of(seg, tmp_path) == tmp_path
    with pytest.raises(DataError, match="seg.npz: the segment cache does not name its dataset: pass --dataset"):
        dataset_root_of(empty_segments(8), None, "seg.npz")


def _interrupt_after_scene_0(monkeypatch, segmod, root, out, cfg, **kw):
    """Run extract_segments until scene 1 starts (as a Ctrl-C would stop it): scene 0's part is kept."""
    real = segmod.extract_image

    def stop_in_scene_1(rec, config, infos):
        if rec.scene_id == 1:
            raise KeyboardInterrupt
        return real(rec, config, infos)

    monkeypatch.setattr(segmod, "extract_image", stop_in_scene_1)
    with pytest.raises(KeyboardInterrupt):
        segmod.extract_segments(root, "test", cfg, out=out, progress=False, **kw)
    monkeypatch.setattr(segmod, "extract_image", real)
    assert len(list(Path(str(out) + ".parts").glob("scene_000000_*.npz"))) == 1


def _counting(monkeypatch, segmod):
    real, calls = segmod.extract_image, []

    def count(rec, config, infos):
        calls.append((rec.scene_id, rec.im_id))
        return real(rec, config, infos)

    monkeypatch.setattr(segmod, "extract_image", count)
    return calls


def test_a_part_of_another_selection_is_not_reused(synth_root, tmp_path, monkeypatch):
    """Interrupted with --max-images 1, rerun without it: scene 0 is redone whole (no stale 1-image part)."""
    import keygnet.segments as segmod

    out, cfg = tmp_path / "cache.npz", SegmentConfig(num_points=32)
    _interrupt_after_scene_0(monkeypatch, segmod, synth_root, out, cfg, max_images_per_scene=1)
    calls = _counting(monkeypatch, segmod)
    resumed = segmod.extract_segments(synth_root, "test", cfg, out=out, progress=False)
    assert sorted(set(calls)) == [(s, i) for s in (0, 1) for i in (0, 1, 2)]
    fresh = segmod.extract_segments(synth_root, "test", cfg, progress=False)
    np.testing.assert_array_equal(resumed.points, fresh.points)
    np.testing.assert_array_equal(resumed.im_ids, fresh.im_ids)


def test_different_data_same_out_redoes_every_scene(synth_root, tmp_path, monkeypatch):
    """The same --out on another dataset (another folder, or the same folder with changed content) reuses nothing:
    its segments carry that dataset's poses, never the first one's."""
    import os
    import shutil

    import keygnet.segments as segmod

    copy = tmp_path / "copy"
    shutil.copytree(synth_root, copy, ignore=shutil.ignore_patterns("train_pbr"))
    gt_path = copy / "test" / "000000" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    for inst in gt["0"]:
        inst["cam_t_m2c"] = [c + 5.0 for c in inst["cam_t_m2c"]]  # other poses in the same folder layout
    gt_path.write_text(json.dumps(gt))
    out, cfg = tmp_path / "cache.npz", SegmentConfig(num_points=32)
    _interrupt_after_scene_0(monkeypatch, segmod, synth_root, out, cfg)
    calls = _counting(monkeypatch, segmod)
    on_copy = segmod.extract_segments(copy, "test", cfg, out=out, progress=False)
    assert {s for s, _ in calls} == {0, 1}  # scene 0 redone on the other dataset
    fresh = segmod.extract_segments(copy, "test", cfg, progress=False)
    np.testing.assert_array_equal(on_copy.t_m2c, fresh.t_m2c)
    np.testing.assert_array_equal(on_copy.points, fresh.points)

    # same folder, changed content (an image rewritten after the interruption): redone too
    _interrupt_after_scene_0(monkeypatch, segmod, copy, out, cfg)
    depth = copy / "test" / "000000" / "depth" / "000000.png"
    st = depth.stat()
    os.utime(depth, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    calls = _counting(monkeypatch, segmod)
    segmod.extract_segments(copy, "test", cfg, out=out, progress=False)
    assert 0 in {s for s, _ in calls}


def test_a_failed_extraction_leaves_no_parts_and_no_cache(synth_root, tmp_path, monkeypatch):
    import keygnet.segments as segmod

    out = tmp_path / "cache.npz"
    real = segmod.extract_image

    def bad_scene_1(rec, config, infos):
        if rec.scene_id == 1:
            raise DataError(rec.depth_path(), "damaged")
        return real(rec, config, infos)

    monkeypatch.setattr(segmod, "extract_image", bad_scene_1)
    with pytest.raises(DataError, match="damaged"):
        segmod.extract_segments(synth_root, "test", SegmentConfig(num_points=32), out=out, progress=False)
    assert not out.exists() and not (tmp_path / "cache.npz.parts").exists()


def test_no_segment_at_all_is_an_error_and_writes_nothing(synth_root, tmp_path):
    out = tmp_path / "cache.npz"
    with pytest.raises(DataError, match="no segments"):
        extract_segments(synth_root, "test", SegmentConfig(num_points=32, min_visible=10**7), out=out, progress=False)
    assert not out.exists() and not (tmp_path / "cache.npz.parts").exists()


def test_a_damaged_cache_is_a_data_error_and_a_damaged_part_is_redone(synth_root, tmp_path, monkeypatch):
    import keygnet.segments as segmod

    out, cfg = tmp_path / "cache.npz", SegmentConfig(num_points=32)
    _interrupt_after_scene_0(monkeypatch, segmod, synth_root, out, cfg)
    part = next((tmp_path / "cache.npz.parts").glob("scene_000000_*.npz"))
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])  # truncated: zipfile.BadZipFile inside np.load
    with pytest.raises(DataError, match="damaged"):
        SegmentSet.load(part)
    calls = _counting(monkeypatch, segmod)
    segmod.extract_segments(synth_root, "test", cfg, out=out, progress=False)
    assert 0 in {s for s, _ in calls}
    flipped = bytearray(out.read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(flipped))
    try:
        SegmentSet.load(bad)  # a flipped byte in the raw array data may still read: then it must be a cache
    except DataError:
        pass


def test_segment_config_ranges_are_config_errors():
    from keygnet.errors import ConfigError

    for kw in ({"num_points": 0}, {"min_visible": 0}, {"radius_mm": 0.0}, {"bbox_margin_mm": float("nan")},
               {"min_neighbors": -1}, {"num_points": "64"}):
        with pytest.raises(ConfigError, match=next(iter(kw))):
            SegmentConfig(**kw)


def test_split_names_train_and_val():
    parts = random_set(10).split(0.4, seed=3)
    assert len(parts.train) + len(parts.val) == 10
    assert set(parts.train.im_ids).isdisjoint(parts.val.im_ids) and len(parts.val) > 0

"""The voting-scheme registry: one type per scheme, unknown names refused with the registered ones, and a fourth
scheme (registered here, in the test) running through oracle -> voting -> pose -> BOP CSV, library and CLI."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch

from keygnet.errors import ConfigError
from keygnet.pose.fitting import nearest_rotation
from keygnet.pose.schemes import (SCHEMES, Scheme, get_scheme, register_scheme, scheme_names,
                                  unregister_scheme)
from keygnet.pose.vote_accumulation import VotedKeypoints


class HalfOffsetScheme(Scheme):
    """A toy scheme: each point votes half its offset, (k - p) / 2; voting takes the per-keypoint median of
    p + 2 v; the pose is the default Kabsch fit."""

    name = "half-offset"
    anchor = "toy"
    vote_dim = 3
    voted_dim = 3
    adds_centre = True
    num_keypoints = 8
    heuristic = "fps"

    def gt_votes_torch(self, points_cam, keypoints_cam, K=None):
        return 0.5 * (keypoints_cam[:, :, None, :] - points_cam[:, None, :, :])

    def displaced_votes(self, points_cam, keypoints_disp, K):
        return 0.5 * (keypoints_disp - points_cam[:, None, :, :])

    def outlier_votes(self, rng, points_cam, distances):
        S, Kn, N = distances.shape
        return rng.normal(scale=distances.max(), size=(S, Kn, N, 3))

    def vote(self, points_cam, votes, K, model_keypoints, voting, model_points=None):
        cand = np.asarray(points_cam)[None] + 2.0 * np.asarray(votes)  # (K, N, 3)
        kp = np.median(cand, axis=1)
        support = (np.linalg.norm(cand - kp[:, None], axis=-1) < 5.0).mean(-1)
        return VotedKeypoints(kp, support)


@pytest.fixture
def toy_scheme():
    scheme = register_scheme(HalfOffsetScheme())
    yield scheme
    unregister_scheme(scheme.name)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from keygnet_tiny import make_dataset, make_segments

    from keygnet.bop.dataset import BopDataset

    root = make_dataset(tmp_path_factory.mktemp("schemes") / "ds")
    seg = make_segments(root, per_object=3, points=96, seed=3)
    return root, BopDataset(root), seg


def _keypoints(ds, obj_ids):
    rng = np.random.default_rng(0)
    return {o: ds.models_info[o].bbox_center + rng.uniform(-30, 30, (8, 3)) for o in obj_ids}


def test_registry_holds_the_three_anchors_in_order():
    assert scheme_names()[:3] == ("radial", "offset", "vector")
    r, o, v = (get_scheme(n) for n in ("radial", "offset", "vector"))
    assert (r.vote_dim, o.vote_dim, v.vote_dim) == (1, 3, 2)
    assert (r.adds_centre, o.adds_centre, v.adds_centre) == (False, True, True)
    assert (r.error_unit, o.error_unit, v.error_unit) == ("mm", "mm", "deg")
    assert (r.voted_dim, v.voted_dim) == (3, 2) and r.uses_model_points and not o.uses_model_points
    assert get_scheme(o) is o  # a Scheme passes through


def test_unknown_and_duplicate_schemes_are_config_errors():
    with pytest.raises(ConfigError, match="unknown voting scheme 'heatmap'; expected one of radial, offset, vector"):
        get_scheme("heatmap")
    with pytest.raises(ConfigError, match="already registered"):
        register_scheme(get_scheme("radial"))
    with pytest.raises(ConfigError, match="Scheme"):
        register_scheme("radial")  # type: ignore[arg-type]
    from keygnet.pose.oracle import OracleVotes
    from keygnet.pose.pipeline import PipelineConfig
    from keygnet.pose.regressor import RegressorConfig

    for make in (OracleVotes, lambda s: PipelineConfig(scheme=s), lambda s: RegressorConfig(scheme=s)):
        with pytest.raises(ConfigError, match="expected one of radial, offset, vector"):
            make("heatmap")


def test_a_fourth_scheme_runs_oracle_voting_pose_bop_csv(toy_scheme, tiny, tmp_path):
    from keygnet.metrics.results import read_results
    from keygnet.pose.oracle import OracleConfig, OracleVotes
    from keygnet.pose.pipeline import PipelineConfig, estimate_poses
    from keygnet.pose.vote_targets import gt_votes, model_centres, scheme_keypoints

    root, ds, seg = tiny
    assert "half-offset" in SCHEMES and get_scheme("half-offset") is toy_scheme
    kps = scheme_keypoints(_keypoints(ds, seg.object_ids), model_centres(ds.models_info), "half-offset")
    assert all(len(k) == 9 for k in kps.values())  # the scheme's adds_centre
    exact = estimate_poses(seg, kps, OracleVotes("half-offset"), PipelineConfig(scheme="half-offset"))
    assert exact.ok.all() and np.nanmax(exact.kp_err_mm) < 1e-6
    np.testing.assert_allclose(exact.R, nearest_rotation(seg.R_m2c), atol=1e-6)
    np.testing.assert_allclose(exact.t, seg.t_m2c, atol=1e-4)
    noisy = estimate_poses(seg, kps, OracleVotes("half-offset", OracleConfig(2.0, 3.0, 0.1, seed=1, shared=0.5)),
                           PipelineConfig(scheme="half-offset"))
    assert 0 < np.nanmean(noisy.kp_err_mm) < 20.0
    csv = noisy.write_bop_csv(tmp_path / "toy.csv")
    est = read_results(csv, known_obj_ids=ds.obj_ids)
    assert len(est) == len(seg) and {e.obj_id for e in est} == set(seg.object_ids)
    # GT votes through the registry, numpy and torch alike
    from keygnet.pose.vote_targets import gt_keypoints_camera, segment_points_camera

    v = gt_votes("half-offset", segment_points_camera(seg), gt_keypoints_camera(seg, kps))
    assert v.shape == toy_scheme.vote_shape(len(seg), 9, seg.num_points)


def test_a_fourth_scheme_is_a_cli_choice(toy_scheme, tiny, tmp_path):
    from keygnet.cli import main
    from keygnet.fileio import read_json
    from keygnet.keypoints.io import KeypointSet, save_keypoints
    from keygnet.metrics.results import read_results

    root, ds, seg = tiny
    seg_path = seg.save(tmp_path / "seg.npz")
    kp_path = save_keypoints(tmp_path / "kp.json", KeypointSet(_keypoints(ds, seg.object_ids), "random"))
    out = tmp_path / "est.csv"
    assert main(["pose-estimate", "--segments", str(seg_path), "--dataset", str(root), "--keypoints", str(kp_path),
                 "--scheme", "half-offset", "--oracle", "--noise-mm", "1", "--out", str(out), "--no-progress"]) == 0
    assert len(read_results(out)) == len(seg)
    assert read_json(out.with_suffix(".json"))["scheme"] == "half-offset"


@pytest.mark.parametrize("name", ["radial", "offset", "vector"])
def test_scheme_votes_and_network_frames_round_trip(name):
    sch = get_scheme(name)
    rng = np.random.default_rng(0)
    p = torch.as_tensor(rng.normal(size=(2, 10, 3)) * 20 + [0, 0, 600])
    k = torch.as_tensor(rng.normal(size=(2, 4, 3)) * 30 + [0, 0, 600])
    K = torch.as_tensor(np.tile([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], (2, 1, 1)))
    v = sch.gt_votes_torch(p, k, K)
    assert tuple(v.shape) == sch.vote_shape(2, 4, 10)

    class Frame:  # a rotated segment frame and image rotation
        rel = p - p.mean(1, keepdim=True)
        frame = torch.as_tensor(np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2)]))
        c, s = np.cos(0.3), np.sin(0.3)
        rot2 = torch.as_tensor(np.tile([[c, -s], [s, c]], (2, 1, 1)))

    t = sch.network_targets(v, Frame, residual=True)
    back = sch.network_votes(t if t.dim() == 4 else t[..., None], Frame, residual=True)
    torch.testing.assert_close(back, v)


def test_tiebreak_model_points_is_seeded_and_shared_by_cli_and_bench(tiny, tmp_path, monkeypatch):
    import keygnet.pose.pipeline as pipeline
    from keygnet.bench.presets import BenchPreset

    root, ds, seg = tiny
    nv = len(ds.model(1, eval=True).vertices)
    a = pipeline.tiebreak_model_points(ds, [1, 2], n=nv // 2, seed=4)
    b = pipeline.tiebreak_model_points(ds, [1, 2], n=nv // 2, seed=4)
    c = pipeline.tiebreak_model_points(ds, [1, 2], n=nv // 2, seed=5)
    assert len(a[1]) == nv // 2 and np.array_equal(a[1], b[1]) and not np.array_equal(a[1], c[1])
    verts = ds.model(1, eval=True).vertices
    assert all(any(np.array_equal(x, y) for y in verts) for x in a[1][:5])  # model vertices, in vertex order
    assert np.array_equal(pipeline.tiebreak_model_points(ds, [1], n=10 * nv)[1], verts)
    with pytest.raises(ConfigError, match="model points"):
        pipeline.tiebreak_model_points(ds, [1], n=0)
    default_n = inspect.signature(pipeline.tiebreak_model_points).parameters["n"].default
    assert BenchPreset.__dataclass_fields__["model_points"].default == default_n == 2000
    # the CLI takes its radial model points from the same function, with its seed
    calls = []
    real = pipeline.tiebreak_model_points

    def spy(dataset, obj_ids, n=default_n, seed=0):
        calls.append((list(obj_ids), n, seed))
        return real(dataset, obj_ids, n, seed)

    monkeypatch.setattr(pipeline, "tiebreak_model_points", spy)
    from keygnet.cli import main
    from keygnet.keypoints.io import KeypointSet, save_keypoints

    seg_path = seg.save(tmp_path / "seg.npz")
    kp = {o: _keypoints(ds, [o])[o][:3] for o in seg.object_ids}
    kp_path = save_keypoints(tmp_path / "kp.json", KeypointSet(kp, "random", vote_type="radial"))
    assert main(["pose-estimate", "--segments", str(seg_path), "--dataset", str(root), "--keypoints", str(kp_path),
                 "--oracle", "--seed", "7", "--out", str(tmp_path / "r.csv"), "--no-progress"]) == 0
    assert calls == [(sorted(seg.object_ids), 2000, 7)]


def test_a_fourth_scheme_has_a_bench_target_error_without_a_preset_entry(toy_scheme):
    """The benchmark's time-to-error target comes from the scheme unless the preset names one."""
    from keygnet.bench.presets import get_preset

    tiny = get_preset("tiny")
    assert toy_scheme.name not in tiny.target_error
    assert tiny.target_error_of(toy_scheme.name) == toy_scheme.target_error
    assert tiny.target_error_of("radial") == tiny.target_error["radial"] == get_scheme("radial").target_error
    assert tiny.with_overrides(target_error={toy_scheme.name: 7.5}).target_error_of(toy_scheme.name) == 7.5


@pytest.mark.parametrize("scheme", ["radial", "offset", "vector"])
def test_vote_error_parts_common_vs_independent_errors(scheme):
    """An error common to every voter is all shared; independent errors are shared ~ 1/sqrt(N)."""
    sch = get_scheme(scheme)
    rng = np.random.default_rng(0)
    S, K, N = 6, 3, 400
    if scheme == "vector":
        ang = rng.uniform(-np.pi, np.pi, (S, K, N))
        gt = np.stack([np.cos(ang), np.sin(ang)], -1)
        for d, want in ((np.full((S, K, N), 0.1), 1.0), (rng.normal(0, 0.1, (S, K, N)), 1 / np.sqrt(N))):
            pred = np.stack([np.cos(ang + d), np.sin(ang + d)], -1)
            parts = sch.vote_error_parts(pred, gt)
            assert parts.total == pytest.approx(sch.vote_error(pred, gt))
            assert parts.shared / parts.total == pytest.approx(want, rel=0.3 if want < 1 else 1e-6)
        return
    shape = (S, K, N) if scheme == "radial" else (S, K, N, 3)
    gt = rng.normal(0, 50, shape)
    common = np.broadcast_to(rng.normal(0, 5, shape[:2] + (1,) + shape[3:]), shape)
    parts = sch.vote_error_parts(gt + common, gt)
    assert parts.shared == pytest.approx(parts.total) and parts.total == pytest.approx(sch.vote_error(gt + common, gt))
    noisy = gt + rng.normal(0, 5, shape)
    parts = sch.vote_error_parts(noisy, gt)
    assert parts.shared < 3 * parts.total / np.sqrt(N)

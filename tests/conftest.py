"""Shared fixtures: the real LM-O sample and small synthetic datasets."""

from __future__ import annotations

from pathlib import Path

import pytest

from keygnet.data import BOP_REFERENCE_ERRORS, LMO_SAMPLE


@pytest.fixture(scope="session")
def lmo_root() -> Path:
    """Root of the real LM-O sample shipped in the package (keygnet/data/lmo-sample); read-only by convention."""
    assert (LMO_SAMPLE / "models" / "models_info.json").is_file(), f"package data missing: {LMO_SAMPLE}"
    return LMO_SAMPLE


@pytest.fixture(scope="session")
def bop_reference_path() -> Path:
    """The BOP-toolkit reference errors shipped in the package (keygnet/data/bop_reference_errors.npz)."""
    assert BOP_REFERENCE_ERRORS.is_file(), f"package data missing: {BOP_REFERENCE_ERRORS}"
    return BOP_REFERENCE_ERRORS


#: Settings of the `synth_root` fixture (tests may read them to know what to expect).
SYNTH_FIXTURE = dict(scenes=2, images=3, seed=0, objects=("lmo", "can", "box", "mug"), splits=("train_pbr", "test"),
                     min_objects=3, max_objects=6)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory, lmo_root) -> Path:
    """A small synthetic BOP dataset, generated once per test session (~10 s), read-only by convention.

    Contents (keygnet.bop.synth, seed 0): objects = the 8 real LM-O models (ids 1, 5, 6, 8, 9, 10, 11, 12; with
    models_eval and the shipped models_info) + procedural can (101, continuous symmetry about z), box (102,
    three discrete half-turn symmetries) and mug (103, no symmetry); splits `train_pbr` (rgb .jpg) and `test`
    (rgb .png), each 2 scenes (ids 0, 1) x 3 images (ids 0, 1, 2), 640x480, LM intrinsics, 3-6 distinct objects
    per image at 0.4-1.5 m on a table; 16-bit depth with depth_scale 0.1 (exact, no noise); mask/, mask_visib/,
    scene_camera.json (cam_K, cam_R_w2c, cam_t_w2c, depth_scale), scene_gt.json, scene_gt_info.json;
    test_targets_bop19.json, camera.json, dataset_info.md, synth_config.json. Copy it before changing anything.
    """
    from keygnet.bop.synth import SynthConfig, generate_dataset

    import os

    cfg = SynthConfig(**SYNTH_FIXTURE, lmo_root=str(lmo_root))
    try:
        import fcntl
    except ImportError:  # no POSIX locks
        fcntl = None
    if fcntl is None or not os.environ.get("PYTEST_XDIST_WORKER"):
        return generate_dataset(tmp_path_factory.mktemp("synth") / "synth", cfg, progress=False)
    # the pytest-xdist workers of one session share the parent of their base temps: generate once, under a lock
    shared = tmp_path_factory.getbasetemp().parent
    out = shared / "keygnet-synth-fixture"
    with open(shared / "keygnet-synth-fixture.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            generate_dataset(out, cfg, progress=False)  # a finished dataset is found complete and kept
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return out


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, lmo_root) -> Path:
    """A finished `keygnet bench --preset tiny` folder (the tests of keygnet.bench share it)."""
    from keygnet.cli import main as cli_main

    out = tmp_path_factory.mktemp("bench") / "tiny"
    assert cli_main(["bench", "--preset", "tiny", "--out", str(out), "--quiet"]) == 0
    return out

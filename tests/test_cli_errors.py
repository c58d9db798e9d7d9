"""The error contract, verb by verb: a bad input gives exit 2, one line `keygnet VERB: error: ...` on stderr that
names the problem, no traceback, and no file changed (inputs and outputs alike).

Each case stands for a class of bad input: an out-of-range or NaN value of a config field, a value that would
silently change the experiment, an output that cannot be written, a damaged or truncated input file, a name that
would escape its output folder, data that does not match (sizes, scenes, an empty split or cache).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import trimesh

from keygnet.cli import COMMAND_MODULES, build_parser, main
from keygnet.segments import empty_segments
from keygnet_tiny import make_dataset, make_segments

KP = {"1": [[0.0, 0.0, 0.0], [30.0, 0.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, 15.0]],
      "2": [[0.0, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0, 15.0, 0.0], [0.0, 0.0, 45.0]]}


def _keypoint_file(path: Path, keypoints: dict, dataset: Path) -> Path:
    path.write_text(json.dumps({"units": "mm", "method": "test", "vote_type": "radial", "dataset": str(dataset),
                                "keypoints": keypoints}))
    return path


def _tiny_bop(root: Path) -> Path:
    """One scene, one image, 80 x 60, two procedural objects close to the camera; splits test (png) and train_pbr."""
    from keygnet.bop.synth import LM_K, SynthConfig, generate_dataset

    K = tuple(k / 8 if i in (0, 2, 4, 5) else k for i, k in enumerate(LM_K))
    cfg = SynthConfig(scenes=1, images=1, objects=("box", "can"), splits=("test", "train_pbr"), min_objects=2,
                      max_objects=2, width=80, height=60, K=K, depth_range=(250.0, 450.0))
    return generate_dataset(root, cfg, progress=False)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    """Tiny good inputs and one bad input of every kind the cases use (built once per worker, in seconds)."""
    base = tmp_path_factory.mktemp("cli_errors")
    ds = make_dataset(base / "ds")
    seg = make_segments(ds, per_object=4, points=32)
    p = {"base": base, "ds": ds, "seg": base / "seg.npz", "kp": _keypoint_file(base / "kp.json", KP, ds)}
    seg.save(p["seg"])
    empty_segments(32, {"dataset": str(ds)}).save(base / "empty.npz")
    p["empty_seg"] = base / "empty.npz"
    data = p["seg"].read_bytes()
    p["damaged_seg"] = base / "damaged.npz"
    p["damaged_seg"].write_bytes(data[: len(data) // 2])  # a truncated .npz (zipfile.BadZipFile inside)
    bad = {k: [list(map(float, r)) for r in v] for k, v in KP.items()}
    bad["1"][1][0] = "12"  # a coordinate given as a string
    p["kp_string"] = _keypoint_file(base / "kp_string.json", bad, ds)
    p["names_escape"] = base / "names.json"
    p["names_escape"].write_text(json.dumps({"1": "..", "2": "b"}))
    # a model PLY cut at a line boundary (ascii): its header still declares every vertex and face
    p["ds_ply"] = make_dataset(base / "ds_ply")
    mesh = trimesh.load(p["ds_ply"] / "models" / "obj_000001.ply", process=False, force="mesh")
    lines = trimesh.exchange.ply.export_ply(mesh, encoding="ascii").decode().split("\n")
    head = lines.index("end_header") + 1
    (p["ds_ply"] / "models" / "obj_000001.ply").write_text("\n".join(lines[: head + len(mesh.vertices) + 5]) + "\n")
    # a small BOP dataset with scenes, and damaged copies of it
    p["bop"] = _tiny_bop(base / "bop")
    p["bop_depth"] = shutil.copytree(p["bop"], base / "bop_depth")
    import cv2

    dpath = p["bop_depth"] / "test" / "000000" / "depth" / "000000.png"
    cv2.imwrite(str(dpath), cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)[:30, :40])  # half the size of rgb
    p["bop_jpeg"] = shutil.copytree(p["bop"], base / "bop_jpeg")
    jpg = p["bop_jpeg"] / "train_pbr" / "000000" / "rgb" / "000000.jpg"
    jpg.write_bytes(jpg.read_bytes()[: len(jpg.read_bytes()) * 2 // 3])
    p["bop_empty"] = base / "bop_empty"
    shutil.copytree(p["bop"] / "models", p["bop_empty"] / "models")
    (p["bop_empty"] / "test").mkdir()
    p["csv_unknown"] = base / "unknown.csv"
    p["csv_unknown"].write_text("scene_id,im_id,obj_id,score,R,t,time\n"
                                "42,0,101,1.0,1 0 0 0 1 0 0 0 1,0 0 300,-1\n")
    p["bop_kp"] = _keypoint_file(base / "bop_kp.json", {"101": KP["1"], "102": KP["2"]}, p["bop"])
    p["a_file"] = base / "a_file.txt"  # outputs asked for under it cannot be written
    p["a_file"].write_text("not a folder\n")
    return p


def _snapshot(*roots: Path) -> dict[Path, tuple[int, int]]:
    return {f: (f.stat().st_size, f.stat().st_mtime_ns) for r in roots for f in r.rglob("*") if f.is_file()}


def _call(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    return rc, capsys.readouterr().err


# (verb and arguments with {placeholders} of `inputs` and {out}, words the error line must hold)
CASES = {
    # synth
    "synth-split-escapes": (["synth", "{out}/ds", "--split-names", "../escape", "--quiet"], ["--split-names", "../escape"]),
    "synth-scenes-0": (["synth", "{out}/ds", "--scenes", "0", "--quiet"], ["scenes", ">= 1"]),
    "synth-unwritable": (["synth", "{a_file}/ds", "--quiet"], ["not a folder"]),
    "synth-distractors-negative": (["synth", "{out}/ds", "--distractors", "-1", "--quiet"],
                                   ["distractors = -1", "in [0, 50]"]),
    "synth-distractors-no-shape-left": (["synth", "{out}/ds", "--objects", "shapes", "--distractors", "2", "--quiet"],
                                        ["--distractors", "every shape"]),
    # masks
    "masks-empty-split": (["masks", "{bop_empty}", "--split", "test", "--quiet"], ["no scene folders"]),
    "masks-depth-size": (["masks", "{bop_depth}", "--split", "test", "--force", "--quiet"], ["depth is 40x30", "80x60"]),
    "masks-delta-negative": (["masks", "{bop}", "--split", "test", "--delta", "-5", "--quiet"], ["delta"]),
    # segments
    "segments-points-0": (["segments", "{bop}", "--split", "test", "--out", "{out}/s.npz", "--points", "0"],
                          ["num_points = 0", ">= 1"]),
    "segments-unwritable": (["segments", "{bop}", "--split", "test", "--out", "{a_file}/s.npz"], ["not a folder"]),
    "segments-max-images-0": (["segments", "{bop}", "--split", "test", "--out", "{out}/s.npz", "--max-images", "0"],
                              ["max_images_per_scene"]),
    "segments-truncated-jpeg": (["segments", "{bop_jpeg}", "--split", "train_pbr", "--out", "{out}/s.npz",
                                 "--min-visible", "3", "--min-neighbors", "0", "--points", "8", "--quiet"], ["truncated JPEG"]),
    "segments-split-escapes": (["segments", "{bop}", "--split", "../bop/test", "--out", "{out}/s.npz", "--quiet"],
                               ["split name", "../bop/test"]),
    "segments-none-extracted": (["segments", "{bop}", "--split", "test", "--out", "{out}/s.npz",
                                 "--min-visible", "100000", "--quiet"], ["no segments"]),
    # keypoints
    "keypoints-fps-samples-0": (["keypoints", "fps", "{ds}", "--num", "3", "--samples", "0", "--out", "{out}/k.json"],
                                ["samples"]),
    "keypoints-truncated-ply": (["keypoints", "fps", "{ds_ply}", "--num", "3", "--samples", "200",
                                 "--out", "{out}/k.json"], ["truncated", "obj_000001.ply"]),
    "keypoints-unwritable": (["keypoints", "fps", "{ds}", "--num", "3", "--out", "{a_file}/k.json"], ["not a folder"]),
    "keypoints-seed-negative": (["keypoints", "fps", "{ds}", "--num", "3", "--seed", "-1", "--out", "{out}/k.json"],
                                ["--seed = -1", ">= 0"]),
    "keypoints-model-surface-0": (["keypoints", "fps", "{ds}", "--num", "3", "--model-surface", "0",
                                   "--out", "{out}/k.json"], ["--model-surface = 0", ">= 1"]),
    # analyze
    "analyze-string-coordinate": (["analyze", "{kp_string}", "--segments", "{seg}", "--out", "{out}/a", "--no-plots"],
                                  ["kp_string.json", "'12'"]),
    "analyze-seed-negative": (["analyze", "{kp}", "--segments", "{seg}", "--out", "{out}/a", "--no-plots",
                               "--seed", "-1"], ["--seed = -1", ">= 0"]),
    "analyze-max-segments-0": (["analyze", "{kp}", "--segments", "{seg}", "--out", "{out}/a", "--no-plots",
                                "--max-segments", "0"], ["max_segments", ">= 1"]),
    "analyze-damaged-cache": (["analyze", "{kp}", "--segments", "{damaged_seg}", "--out", "{out}/a", "--no-plots"],
                              ["damaged.npz", "damaged"]),
    # export
    "export-name-escapes": (["export", "{kp}", "--format", "pvnet", "--out", "{out}/e", "--names", "1=..,2=b"],
                            ["'..'"]),
    "export-names-file-escapes": (["export", "{kp}", "--format", "pvnet", "--out", "{out}/e", "--names",
                                   "{names_escape}"], ["names.json", "'..'"]),
    "export-unwritable": (["export", "{kp}", "--format", "pvnet", "--out", "{a_file}/e"], ["not a folder"]),
    # train (each would have trained something else than asked, or crashed later)
    "train-num-keypoints-0": (["train", "--segments", "{seg}", "--out", "{out}/r", "--num-keypoints", "0"],
                              ["num_keypoints = 0", ">= 3"]),
    "train-lr-0": (["train", "--segments", "{seg}", "--out", "{out}/r", "--lr", "0"], ["lr = 0", "> 0"]),
    "train-bound-radius": (["train", "--segments", "{seg}", "--out", "{out}/r", "--bound-radius", "-1"],
                           ["bound_radius = -1"]),
    "train-micro-batch": (["train", "--segments", "{seg}", "--out", "{out}/r", "--micro-batch", "-3"],
                          ["micro_batch = -3"]),
    "train-gamma": (["train", "--segments", "{seg}", "--out", "{out}/r", "--gamma", "-1"], ["gamma = -1"]),
    "train-dispersion-weight": (["train", "--segments", "{seg}", "--out", "{out}/r", "--dispersion-weight", "-1"],
                                ["dispersion_weight = -1"]),
    "train-lr-nan": (["train", "--segments", "{seg}", "--out", "{out}/r", "--lr", "nan"], ["lr = nan"]),
    "train-bad-int": (["train", "--segments", "{seg}", "--out", "{out}/r", "--epochs", "three"], ["--epochs"]),
    "train-empty-cache": (["train", "--segments", "{empty_seg}", "--out", "{out}/r", "--preset", "cpu"],
                          ["empty.npz", "no segments"]),
    "train-unwritable": (["train", "--segments", "{seg}", "--out", "{a_file}/r"], ["not a folder"]),
    # readout
    "readout-no-run": (["readout", "{out}/none", "--mode", "model", "--out", "{out}/k.json"], ["best.pt", "not found"]),
    "readout-device": (["readout", "{out}/none", "--mode", "model", "--out", "{out}/k.json", "--device", "bogus"],
                       ["--device bogus", "unknown device"]),
    # optimize
    "optimize-gamma": (["optimize", "--segments", "{seg}", "--vote", "radial", "--num-keypoints", "3", "--out",
                        "{out}/k.json", "--gamma", "-1"], ["gamma = -1"]),
    "optimize-device": (["optimize", "--segments", "{seg}", "--vote", "radial", "--num-keypoints", "3", "--out",
                         "{out}/k.json", "--device", "bogus"], ["--device bogus", "unknown device"]),
    # compare
    "compare-device": (["compare", "--segments", "{seg}", "--out", "{out}/c", "--device", "bogus"],
                       ["--device bogus", "unknown device"]),
    "compare-val-fraction": (["compare", "--segments", "{seg}", "--out", "{out}/c", "--val-fraction", "1"],
                             ["val_fraction", "in [0, 1)"]),
    "compare-num-keypoints": (["compare", "--segments", "{seg}", "--out", "{out}/c", "--num-keypoints", "2"],
                              ["num_keypoints = 2"]),
    # pose-train (its own config's ranges belong to the regressor; the data and output checks are here)
    "pose-train-empty-cache": (["pose-train", "--segments", "{empty_seg}", "--keypoints", "{kp}", "--out", "{out}/p",
                                "--no-progress"], ["empty.npz", "no segments"]),
    "pose-train-val-fraction": (["pose-train", "--segments", "{seg}", "--keypoints", "{kp}", "--out", "{out}/p",
                                 "--val-fraction", "1.5"], ["--val-fraction = 1.5", "in [0, 1)"]),
    "pose-train-unwritable": (["pose-train", "--segments", "{seg}", "--keypoints", "{kp}", "--out", "{a_file}/p"],
                              ["not a folder"]),
    # pose-estimate: oracle and voting ranges
    **{f"pose-estimate-{flag[2:]}-{value}": (
        ["pose-estimate", "--segments", "{seg}", "--oracle", "--keypoints", "{kp}", "--scheme", "radial", "--out",
         "{out}/est.csv", "--no-progress", flag, value], [field])
       for flag, value, field in (("--noise-mm", "-1", "noise_mm = -1"), ("--noise-mm", "nan", "noise_mm = nan"),
                                  ("--outliers", "1.5", "outlier_fraction = 1.5"),
                                  ("--noise-shared", "2", "shared = 2"), ("--bandwidth-mm", "0", "bandwidth_mm = 0"),
                                  ("--hypotheses", "0", "hypotheses = 0"),
                                  ("--resolution-mm", "0", "resolution_mm = 0"),
                                  ("--inlier-cos", "2", "inlier_cos = 2"))},
    "pose-estimate-flags-before-data": (["pose-estimate", "--segments", "{out}/missing.npz", "--oracle", "--keypoints",
                                         "{kp}", "--out", "{out}/est.csv", "--inlier-cos", "1"], ["inlier_cos = 1"]),
    "pose-estimate-empty-cache": (["pose-estimate", "--segments", "{empty_seg}", "--oracle", "--keypoints", "{kp}",
                                   "--out", "{out}/est.csv"], ["empty.npz", "no segments"]),
    "pose-estimate-unwritable": (["pose-estimate", "--segments", "{seg}", "--oracle", "--keypoints", "{kp}",
                                  "--out", "{a_file}/est.csv"], ["not a folder"]),
    # bank, select
    "bank-per-shell-negative": (["bank", "{ds}", "--out", "{out}/b.json", "--per-shell", "-1"], ["per_shell = -1"]),
    "bank-extra-malformed": (["bank", "{ds}", "--out", "{out}/b.json", "--extra", "nonsense"],
                             ["--extra", "NAME=KP.json"]),
    "bank-unknown-object": (["bank", "{ds}", "--out", "{out}/b.json", "--objects", "7"], ["--objects", "[7]"]),
    "bank-unwritable": (["bank", "{ds}", "--out", "{a_file}/b.json"], ["not a folder"]),
    "select-oracle-needs-scheme": (["select", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle",
                                    "--num-keypoints", "2", "--out", "{out}/s.json", "--no-progress"],
                                   ["--oracle needs --scheme"]),
    "select-beam-0": (["select", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle", "--scheme", "offset",
                       "--num-keypoints", "2", "--beam", "0", "--out", "{out}/s.json"], ["beam = 0"]),
    "select-more-than-the-bank": (["select", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle", "--scheme",
                                   "offset", "--num-keypoints", "9", "--out", "{out}/s.json", "--no-progress"],
                                  ["num_keypoints = 9", "4 candidates"]),
    "select-objective": (["select", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle", "--scheme", "offset",
                          "--num-keypoints", "2", "--objective", "ar", "--out", "{out}/s.json"], ["--objective"]),
    "select-baseline-unknown": (["select", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle", "--scheme",
                                 "offset", "--num-keypoints", "2", "--baseline", "nope", "--out", "{out}/s.json",
                                 "--no-progress"], ["--baseline 'nope'", "families of --num-keypoints 2"]),
    "select-holdout-1": (["select", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle", "--scheme", "offset",
                          "--num-keypoints", "2", "--holdout", "1", "--out", "{out}/s.json"], ["--holdout = 1"]),
    "error-model-bins-1": (["error-model", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle", "--scheme",
                            "offset", "--bins", "1", "--out", "{out}/em"], ["--bins = 1"]),
    "error-model-noise-model-missing": (["error-model", "--segments", "{seg}", "--keypoints", "{kp}", "--oracle",
                                         "--scheme", "offset", "--noise-model", "{out}/none.json", "--out", "{out}/em"],
                                        ["none.json", "not found"]),
    "pose-estimate-noise-model-not-one": (["pose-estimate", "--segments", "{seg}", "--oracle", "--keypoints", "{kp}",
                                           "--noise-model", "{kp}", "--out", "{out}/est.csv"],
                                          ["kp.json", "not a keygnet noise model"]),
    # eval-poses
    "eval-poses-vsd-delta": (["eval-poses", "{csv_unknown}", "--dataset", "{bop}", "--out", "{out}/ev",
                              "--vsd-delta", "-5", "--no-progress"], ["vsd_delta = -5"]),
    "eval-poses-unknown-scene": (["eval-poses", "{csv_unknown}", "--dataset", "{bop}", "--out", "{out}/ev",
                                  "--no-progress"], ["unknown.csv", "scene 42 image 0"]),
    "eval-poses-unwritable": (["eval-poses", "{csv_unknown}", "--dataset", "{bop}", "--out", "{a_file}/ev"],
                              ["not a folder"]),
    # download (nothing is fetched: each is refused before any connection), models, learn
    "download-retries": (["download", "lmo", "--out", "{out}/d", "--retries", "-1", "--no-progress"],
                         ["--retries = -1", ">= 0"]),
    "download-unknown-part": (["download", "lmo", "--out", "{out}/d", "--parts", "nonsense", "--no-progress"],
                              ["--parts", "'nonsense'"]),
    "models-no-folder": (["models", "{out}/none", "--out", "{out}/m"], ["mesh folder not found"]),
    "models-no-meshes": (["models", "{ds}", "--out", "{out}/m"], ["no mesh files"]),
    "learn-num-keypoints-0": (["learn", "{ds}", "--scheme", "radial", "--num-keypoints", "0", "--out", "{out}/l"],
                              ["num_keypoints 0"]),
    "learn-unknown-export": (["learn", "{ds}", "--scheme", "radial", "--num-keypoints", "3", "--out", "{out}/l",
                              "--export", "foo"], ["'foo'"]),
    # bench, demo
    "bench-unwritable": (["bench", "--preset", "tiny", "--out", "{a_file}/b", "--quiet"], ["not a folder"]),
    "bench-seeds": (["bench", "--preset", "tiny", "--out", "{out}/b", "--seeds", "0", "--quiet"], ["--seeds"]),
    "demo-unwritable": (["demo", "--out", "{a_file}/d"], ["not a folder"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_one_line_exit_2_and_changes_nothing(case, inputs, tmp_path, capsys):
    argv, needles = CASES[case]
    values = {k: str(v) for k, v in inputs.items()} | {"out": str(tmp_path / "out")}
    argv = [a.format(**values) for a in argv]
    before = _snapshot(inputs["base"], tmp_path)
    rc, err = _call(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"keygnet {argv[0]}: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert _snapshot(inputs["base"], tmp_path) == before  # no output written, no input touched
    assert not (tmp_path / "out" / "s.npz.parts").exists()


def test_every_verb_has_a_case():
    """Every verb `keygnet --help` lists is driven above with bad inputs."""
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    verbs = set(sub.choices)
    assert len(verbs) >= len(COMMAND_MODULES)
    assert verbs == {argv[0] for argv, _ in CASES.values()}


def test_an_error_under_an_open_progress_bar_starts_a_line_of_its_own(tmp_path, capsys, monkeypatch):
    """The bar is closed before the error is printed, so the line is not glued onto the bar's."""
    import keygnet.cli.demo as demo
    from tqdm import tqdm

    from keygnet.errors import DataError

    def run(args):
        bar = tqdm(total=10, desc="working")
        bar.update(3)
        raise DataError("x.npz", "damaged")

    monkeypatch.setattr(demo, "run", run)
    rc, err = _call(["demo", "--out", str(tmp_path / "d")], capsys)
    assert rc == 2 and "working" in err
    assert "keygnet demo: error: x.npz: damaged" in err.split("\n"), repr(err)


def test_segments_error_with_its_bar_shown(inputs, tmp_path, capsys):
    """A truncated JPEG met mid-extraction, progress bar on: the error is a line of its own, nothing is left."""
    rc, err = _call(["segments", str(inputs["bop_jpeg"]), "--split", "train_pbr", "--out", str(tmp_path / "s.npz"),
                     "--min-visible", "3", "--min-neighbors", "0", "--points", "8"], capsys)
    assert rc == 2 and "Traceback" not in err
    assert any(ln.startswith("keygnet segments: error: ") and "truncated JPEG" in ln for ln in err.split("\n")), err
    assert not (tmp_path / "s.npz").exists() and not (tmp_path / "s.npz.parts").exists()


def test_outputs_respect_the_umask(inputs, tmp_path, capsys):
    """Files written atomically get 0o666 minus the umask (not mkstemp's 0o600)."""
    import os

    for umask, mode in ((0o022, 0o644), (0o077, 0o600)):
        old = os.umask(umask)
        try:
            out = tmp_path / f"k{umask:o}.json"
            rc, err = _call(["keypoints", "fps", str(inputs["ds"]), "--num", "3", "--samples", "200", "--out",
                             str(out)], capsys)
        finally:
            os.umask(old)
        assert rc == 0, err
        assert out.stat().st_mode & 0o777 == mode, oct(out.stat().st_mode)

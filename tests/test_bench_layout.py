"""keygnet.bench.layout: the run folder's names (fixed: run folders written before must resume), and the globs the
cost table reads."""

from pathlib import Path

from keygnet.bench.layout import RunLayout, unit_name


def test_names_are_the_run_folders_names(tmp_path):
    L = RunLayout(tmp_path)
    assert L.keypoint_file("radial", "bbox") == tmp_path / "keypoints" / "radial_bbox.json"
    assert L.keygnet_run("offset") == tmp_path / "keygnet" / "offset"
    assert L.keygnet_run("offset", tight=True) == tmp_path / "keygnet" / "offset-tight"
    net = L.network_dir("offset", "fps", "mimo", "dedicated", 2)
    assert net == tmp_path / "nets" / "synth__offset__fps__mimo__dedicated__t2"
    assert RunLayout.refiner_dir(net).name == "synth__offset__fps__mimo__dedicated__t2__refiner"
    assert L.bank_dir("vector", 0) == tmp_path / "nets" / "bank__vector__mimo__t0"
    name = unit_name("real", "offset", "fps", "siso") + "__paired__t0"
    assert L.unit_file(name) == tmp_path / "units" / "real__offset__fps__siso__paired__t0.json"
    assert L.unit_file(name, icp=True).name == "real__offset__fps__siso__paired__t0__icp.json"
    assert L.estimate_file(name, icp=True) == tmp_path / "estimates" / "real__offset__fps__siso__paired__t0__icp.csv"
    assert isinstance(RunLayout(str(tmp_path)).root, Path)


def test_set_globs_keep_one_set_and_drop_icp_and_oracle_units(tmp_path):
    L = RunLayout(tmp_path)
    L.make_dirs()
    for label in ("keygnet", "keygnet-tight"):
        for suffix in ("", "__refiner"):
            d = L.network_dir("radial", label, "mimo", "dedicated", 0)
            d = RunLayout.refiner_dir(d) if suffix else d
            d.mkdir()
            (d / "history.json").write_text("{}")
    for name in ("synth__radial__keygnet__mimo__dedicated__t0", "real__radial__keygnet__mimo__dedicated__t0",
                 "synth__radial__keygnet__mimo__dedicated__t0__icp", "synth__radial__keygnet__oracle",
                 "synth__radial__keygnet-tight__mimo__dedicated__t0"):
        (L.units / f"{name}.json").write_text("{}")
    assert [p.parent.name for p in L.set_histories("radial", "keygnet")] == [
        "synth__radial__keygnet__mimo__dedicated__t0", "synth__radial__keygnet__mimo__dedicated__t0__refiner"]
    assert [p.stem for p in L.set_units("radial", "keygnet")] == [
        "real__radial__keygnet__mimo__dedicated__t0", "synth__radial__keygnet__mimo__dedicated__t0"]

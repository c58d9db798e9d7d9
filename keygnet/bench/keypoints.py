"""The benchmark's keypoint sets per scheme, computed once and cached as keypoint JSON in DIR/keypoints/.

- heuristic: the anchor's own (RCVPose: 3 of its x2 bbox corners, `layout="rcvpose"`; PVNet / PVN3D: 8 FPS);
- keygnet: KeyGNet (keygnet.train) trained for the scheme's vote type, read out per object on the full model;
- keygnet-shared: the same network's single shared set (read-out "shared"; the paper's one set for all objects);
- keygnet-tight: KeyGNet trained the same way with the tighter bound of `BenchPreset.keygnet_tight` (bound_radius 0.6:
  keypoints within 0.6 half-diagonals of the box centre instead of 2), read out per object;
- optimize: the KeyGNet loss minimised directly over each object's keypoints (keygnet.optimize).

The anchor's centre (PVNet, PVN3D) is added later (`keygnet.pose.vote_targets.scheme_keypoints`), not stored here.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..keypoints.io import KeypointSet, load_keypoints, save_keypoints
from ..pose.schemes import get_scheme
from ..segments import SegmentSet
from .layout import RunLayout
from .presets import BenchPreset


def set_name(scheme: str, kind: str) -> str:
    """Display name of a keypoint set: the heuristic's own name (bbox, fps) or the kind."""
    return get_scheme(scheme).heuristic if kind == "heuristic" else kind


def _per_object_subset(seg: SegmentSet, n: int, seed: int) -> SegmentSet:
    """At most n segments per object (seeded)."""
    rng = np.random.default_rng([seed, 11])
    keep = []
    for o in seg.object_ids:
        idx = np.flatnonzero(seg.obj_ids == o)
        keep.append(idx if len(idx) <= n else np.sort(rng.choice(idx, n, replace=False)))
    return seg.subset(np.sort(np.concatenate(keep)))


def keygnet_config(preset: BenchPreset, vote: str, k: int, tight: bool = False):
    """The KeyGNet TrainConfig of a preset: the training preset `keygnet_base` with the benchmark's overrides (and,
    tight, the `keygnet_tight` overrides on top)."""
    from ..model.dgcnn import DGCNNConfig
    from ..train.config import ScheduleConfig, preset as train_preset
    from ..train.loss import LossConfig

    base = train_preset(preset.keygnet_base)
    over = dict(preset.keygnet)
    if tight:
        over.update(preset.keygnet_tight)
    epochs = int(over.get("epochs", base.epochs))
    model = replace(base.model, **preset.keygnet_model) if preset.keygnet_model else base.model
    assert isinstance(model, DGCNNConfig)
    # a budget shorter than the preset's alpha/beta swap swaps halfway, so both phases of the loss are trained
    swap = base.schedule.swap_epoch if epochs > base.schedule.swap_epoch else max(1, epochs // 2)
    return replace(base, num_keypoints=k, loss=LossConfig(vote_type=vote), model=model,
                   schedule=ScheduleConfig(swap_epoch=swap), seed=preset.data.seed, **over).validate()


def _train_keygnet(out: Path, ds, train: SegmentSet, preset: BenchPreset, scheme: str, progress: bool,
                   tight: bool = False) -> Path:
    """Train (or resume) KeyGNet for the scheme's vote type; returns the run directory (best.pt / checkpoint.pt):
    DIR/keygnet/<scheme> (DIR/keygnet/<scheme>-tight with the tighter bound)."""
    from ..train.trainer import train as train_keygnet

    run = RunLayout(out).keygnet_run(scheme, tight)
    sch = get_scheme(scheme)
    if sch.vote_type is None:
        raise ConfigError(f"voting scheme {scheme!r} names no KeyGNet vote type: its keypoints cannot be learned")
    cfg = keygnet_config(preset, sch.vote_type, sch.num_keypoints, tight)
    sub = _per_object_subset(train, preset.keygnet_segments, preset.data.seed)
    dev = "cpu" if preset.device == "cpu" else preset.device
    train_keygnet(cfg, sub, run, dataset_root=ds.root, resume=True, device=dev, progress=progress,
                  write_keypoints=True)
    return run


def _shared_readout(run: Path, ds, preset: BenchPreset) -> dict[int, np.ndarray]:
    """The single shared set of a trained KeyGNet run (read-out "shared" of its best checkpoint)."""
    from ..train.readout import model_loader, read_out
    from ..train.trainer import load_checkpoint, model_from_checkpoint

    src = run / "best.pt" if (run / "best.pt").is_file() else run / "checkpoint.pt"
    net, cfg = model_from_checkpoint(load_checkpoint(src))
    ro = read_out(net, "shared", model_loader(ds.root), ds.obj_ids, points=cfg.readout_points or cfg.points,
                  seed=cfg.seed)
    return ro.keypoints


def keypoint_sets(out: str | Path, ds, train: SegmentSet, preset: BenchPreset, progress: bool = True,
                  timings: dict[str, float] | None = None) -> dict[tuple[str, str], dict[int, np.ndarray]]:
    """{(scheme, kind): {obj_id: (K, 3) mm}} for every scheme and kind the preset uses but `selected`, cached in
    OUT/keypoints/."""
    import time

    from ..keypoints.heuristics import make_bbox_set, make_fps_set
    from ..optimize import OptimizeConfig, optimize_keypoints, optimized_keypoint_set
    from ..train.loss import LossConfig

    out = Path(out)
    layout = RunLayout(out)
    layout.keypoints.mkdir(parents=True, exist_ok=True)
    # the selected set needs the validation split and a bank network: keygnet.bench.selected makes it
    kinds = [k for k in preset.used_kinds if k != "selected"]
    obj_ids = train.object_ids
    seed = preset.data.seed
    sets: dict[tuple[str, str], dict[int, np.ndarray]] = {}
    timings = {} if timings is None else timings
    for scheme in preset.schemes:
        sch = get_scheme(scheme)
        k = sch.num_keypoints
        for kind in kinds:
            path = layout.keypoint_file(scheme, set_name(scheme, kind))
            if path.is_file():
                sets[(scheme, kind)] = dict(load_keypoints(path, known_obj_ids=None).keypoints)
                continue
            t0 = time.perf_counter()
            if kind == "heuristic":
                if sch.heuristic == "bbox":
                    kp = make_bbox_set(ds, k, obj_ids, layout="rcvpose", seed=seed)
                elif sch.heuristic == "fps":
                    kp = make_fps_set(ds, k, obj_ids, seed=seed)
                else:
                    raise ConfigError(f"scheme {scheme!r}: the benchmark knows the heuristics bbox and fps, "
                                      f"not {sch.heuristic!r}")
            elif kind in ("keygnet", "keygnet-shared", "keygnet-tight"):
                run = _train_keygnet(out, ds, train, preset, scheme, progress, tight=kind == "keygnet-tight")
                if kind in ("keygnet", "keygnet-tight"):
                    kp = load_keypoints(run / "keypoints.json")
                    kp = KeypointSet({o: kp.keypoints[o] for o in obj_ids}, "keygnet", sch.vote_type, seed,
                                     str(ds.root), dict(kp.params))
                else:
                    shared = _shared_readout(run, ds, preset)
                    kp = KeypointSet({o: shared[o] for o in obj_ids}, "keygnet", sch.vote_type, seed,
                                     str(ds.root), {"readout": "shared", "run": str(run)})
            elif kind == "optimize":
                cfg = OptimizeConfig(num_keypoints=k, loss=LossConfig(vote_type=sch.vote_type), seed=seed,
                                     **preset.optimize)
                res = optimize_keypoints(ds, train, cfg, obj_ids, progress=progress)
                kp = optimized_keypoint_set(ds, res, cfg)
            else:  # pragma: no cover - presets are validated
                raise ValueError(kind)
            timings[f"{scheme}_{set_name(scheme, kind)}"] = time.perf_counter() - t0
            save_keypoints(path, kp)
            sets[(scheme, kind)] = dict(load_keypoints(path).keypoints)
    return sets

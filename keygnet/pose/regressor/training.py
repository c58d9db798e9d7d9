"""Training: `train_regressor` (SISO / MIMO networks, per-epoch checkpoints and resume, validation history),
`time_to_error` and the constant-vote floor `constant_baseline_error`."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from ...devices import resolve_device
from ...errors import ConfigError, DataError
from ...fileio import copy_file_atomic, write_json
from ...segments import SegmentSet
from ..augment import point_subsets, sample_augmentation
from ..schemes import Scheme, get_scheme
from ..vote_targets import gt_keypoints_camera, segment_points_camera, stack_keypoints
from ..augment import random_rotations
from .batches import TrainingData, fit_target_stats, make_batch, pose_noise, prepare_data
from .config import RegressorConfig
from .inference import VoteRegressor
from .network import PointVoteNet, autocast, vote_error, vote_loss
from .schedule import lr_factor
from .storage import (REUSED_FILE, finished_checkpoint, load_training_checkpoint, reused_networks,
                      save_training_checkpoint)


@dataclass
class RegressorTrainResult:
    """The trained regressor; per network, the history rows (epoch, step, train_loss, lr, elapsed_s, cpu_s, and with
    validation data val_loss, val_err); and the networks copied from a finished checkpoint elsewhere instead of
    trained ({name: source checkpoint}, `train_regressor(reuse=...)`; their history is the source's)."""

    regressor: VoteRegressor
    history: dict[str, list[dict[str, float]]] = field(default_factory=dict)
    reused: dict[str, str] = field(default_factory=dict)


def time_to_error(history: Sequence[Mapping[str, float]], target: float, key: str = "val_err"
                  ) -> dict[str, float] | None:
    """The first history row whose `key` (validation vote error) is <= target, as {step, elapsed_s, cpu_s, epoch}
    (None when never reached): the benchmark's "training time to a fixed validation error"."""
    for row in history:
        if key in row and row[key] <= target:
            return {k: float(row[k]) for k in ("epoch", "step", "elapsed_s", "cpu_s", key) if k in row}
    return None


def constant_baseline_error(train: SegmentSet, val: SegmentSet, keypoints: Mapping[int, np.ndarray],
                            scheme: str | Scheme) -> float:
    """Validation vote error (mm / deg, as vote_error) of a constant vote per object and keypoint: the median
    training vote (radial, offset components) or the normalised mean direction (vector). The floor a regressor
    must beat; the mean over objects of each object's mean error."""
    sch = get_scheme(scheme)
    errs = []
    for o in sorted({int(x) for x in val.obj_ids}):
        tr, va = train.of_object(o), val.of_object(o)
        if len(tr) == 0:
            continue
        a = sch.gt_votes(segment_points_camera(tr), gt_keypoints_camera(tr, keypoints), tr.K)
        b = sch.gt_votes(segment_points_camera(va), gt_keypoints_camera(va, keypoints), va.K)
        c = np.broadcast_to(sch.constant_vote(a)[None, :, None], b.shape)
        errs.append(sch.vote_error(c, b))
    return float(np.mean(errs)) if errs else float("nan")


def _checkpoint_path(out_dir: Path | None, name: str) -> Path | None:
    return None if out_dir is None else out_dir / name / "checkpoint.pt"


def _budget(config: RegressorConfig, num_segments: int) -> tuple[int, int]:
    """(steps per epoch, total steps) of a network trained on num_segments segments: full batches only (BatchNorm,
    and equal step sizes), epochs of them, capped by max_steps."""
    steps_per_epoch = max(1, num_segments // min(config.batch_size, num_segments))
    total = config.epochs * steps_per_epoch
    return steps_per_epoch, total if config.max_steps is None else min(total, int(config.max_steps))


def _evaluate(net: PointVoteNet, data: TrainingData, config: RegressorConfig,
              batch_size: int = 64) -> tuple[float, float]:
    """Validation loss and vote error (mm or deg) on the first train_points points of every segment (no augmentation)."""
    was = net.training
    net.eval()
    losses, errs, n = 0.0, 0.0, 0
    S = data.points.shape[0]
    P = min(config.train_points, data.points.shape[1])
    # a refiner is validated on hypotheses perturbed as in training, the same ones at every epoch
    hyp = None if pose_noise(config) is None else \
        random_rotations(np.random.default_rng([config.seed, 104729]), S, config.pose_noise_deg).astype(np.float32)
    with torch.no_grad():
        for b in range(0, S, batch_size):
            rows = np.arange(b, min(S, b + batch_size))
            cols = np.tile(np.arange(P), (len(rows), 1))
            aug = None if hyp is None else {"roll": np.zeros(len(rows), np.float32), "hypothesis": hyp[rows]}
            inp, v, oi = make_batch(data, rows, cols, config, aug)
            with autocast(config, data.points.device):
                pred = net(inp.x, oi, inp.centroid).float()
            losses += float(vote_loss(pred, net.encode(v, oi, inp), config)) * len(rows)
            pv = net.decode(pred, oi, inp).cpu().numpy()
            errs += vote_error(pv, v.cpu().numpy(), config.scheme) * len(rows)
            n += len(rows)
    net.train(was)
    return losses / max(n, 1), errs / max(n, 1)


def _data_id(train: SegmentSet, val: SegmentSet | None, keypoints: Mapping[int, np.ndarray],
             obj_ids: Sequence[int]) -> str:
    """The identity of one network's training data: its segments, validation segments and objects' keypoints."""
    import hashlib

    h = hashlib.sha1(train.fingerprint().encode())
    h.update(b"val:" + (val.fingerprint().encode() if val is not None else b"-"))
    for o in obj_ids:
        h.update(f"kp{int(o)}:".encode() + np.ascontiguousarray(keypoints[int(o)], np.float64).tobytes())
    return h.hexdigest()


def _train_one(name: str, train: TrainingData, val: TrainingData | None, num_objects: int,
               config: RegressorConfig, ckpt: Path | None, resume: bool, progress: bool,
               max_epochs_this_call: int | None = None, data_id: str | None = None
               ) -> tuple[PointVoteNet, list[dict[str, float]]]:
    """Train one network (with per-epoch checkpoints and resume); returns it and its history. data_id: the identity
    of its training data (segments, validation segments, keypoints), kept in the checkpoint; a resume on other data
    is an error."""
    from tqdm import tqdm

    device = train.points.device
    with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching the caller's RNG
        torch.manual_seed(config.seed)
        net = PointVoteNet(config, num_objects).to(device)
    fit_target_stats(net, train, config)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict[str, float]] = []
    start_epoch, step, elapsed, cpu = 0, 0, 0.0, 0.0
    if ckpt is not None and resume and ckpt.is_file():
        st = load_training_checkpoint(ckpt, config, device)
        if data_id is not None and st.get("data_id") not in (None, data_id):
            raise ConfigError(f"checkpoint {ckpt} was trained on other segments or keypoints; use another output "
                              "folder or do not resume")
        net.load_state_dict(st["state_dict"])
        opt.load_state_dict(st["optimizer"])
        start_epoch, step, elapsed, history = st["epoch"], st["step"], st["elapsed_s"], st["history"]
        cpu = st.get("cpu_s", 0.0)
    S, N = train.points.shape[:2]
    P = min(config.train_points, N)
    B = min(config.batch_size, S)
    steps_per_epoch, total_steps = _budget(config, S)
    total_epochs = int(math.ceil(total_steps / steps_per_epoch))
    bar = tqdm(total=total_steps, initial=step, desc=f"train {config.scheme} {name}", unit="step",
               disable=not progress)
    net.train()
    last = total_epochs if max_epochs_this_call is None else min(total_epochs, start_epoch + int(max_epochs_this_call))
    stop = step >= total_steps or (config.max_time_s is not None and elapsed >= config.max_time_s)
    for epoch in range(start_epoch, last):
        if stop:
            break
        t0, c0 = time.perf_counter(), time.process_time()
        rng = np.random.default_rng([config.seed, epoch])
        order = rng.permutation(S)
        tot, cnt = 0.0, 0
        for b in range(steps_per_epoch):
            if step >= total_steps:
                stop = True
                break
            rows = order[b * B:(b + 1) * B]
            cols = point_subsets(rng, len(rows), N, P)
            aug = sample_augmentation(rng, len(rows), config.augment_roll_deg, config.color_jitter, pose_noise(config))
            lr = config.lr * lr_factor(config, step, total_steps, epoch)
            for g in opt.param_groups:
                g["lr"] = lr
            inp, v, oi = make_batch(train, rows, cols, config, aug)
            with autocast(config, device):
                pred = net(inp.x, oi, inp.centroid)
            loss = vote_loss(pred.float(), net.encode(v, oi, inp), config)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
            opt.step()
            tot += float(loss.detach()) * len(rows)
            cnt += len(rows)
            step += 1
            bar.update(1)
            if config.max_time_s is not None and elapsed + time.perf_counter() - t0 >= config.max_time_s:
                stop = True
                break
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
        row = {"epoch": epoch + 1, "step": step, "train_loss": tot / max(cnt, 1), "lr": lr, "elapsed_s": elapsed,
               "cpu_s": cpu}
        if val is not None and val.points.shape[0]:
            row["val_loss"], row["val_err"] = _evaluate(net, val, config)
        history.append(row)
        if ckpt is not None:
            save_training_checkpoint(ckpt, {"config": config.to_json(), "state_dict": net.state_dict(),
                                            "optimizer": opt.state_dict(), "epoch": epoch + 1, "step": step,
                                            "elapsed_s": elapsed, "cpu_s": cpu, "history": history,
                                            **({} if data_id is None else {"data_id": data_id})})
        bar.set_postfix(loss=f"{row['train_loss']:.4f}", **({"val": f"{row['val_err']:.2f}"} if "val_err" in row else {}))
    bar.close()
    net.eval()
    return net, history


def train_regressor(train: SegmentSet, keypoints: Mapping[int, np.ndarray], config: RegressorConfig,
                    out_dir: str | Path | None = None, val: SegmentSet | None = None, resume: bool = False,
                    progress: bool = True, obj_ids: Sequence[int] | None = None,
                    max_epochs_this_call: int | None = None,
                    reuse: Sequence[str | Path] = ()) -> RegressorTrainResult:
    """Train the vote regressor of config.scheme on `train` segments for the model keypoints (K, 3) mm per object.

    keypoints must already include the anchor's centre where it uses one (`targets.scheme_keypoints`).
    SISO trains one network per object present (each on its own segments), MIMO one network on all.
    With out_dir, every network checkpoints after each epoch (out_dir/<net>/checkpoint.pt) and, with resume,
    continues from there (as keygnet.train does: a different configuration is an error); the final regressor is
    written to out_dir/regressor.pt. max_epochs_this_call stops each network after that many more epochs (as if the
    run were killed; a time-boxed job calls again with resume=True to go on).
    obj_ids fixes the objects a MIMO network knows (default: those in `train`), and so its embedding table.
    reuse: output folders of other runs (with out_dir only). A network that has no checkpoint here yet and whose
    namesake there has finished with the same settings on the same data (`finished_checkpoint`: same segments,
    validation segments and keypoints of its objects, so the same seed gives the same network) is copied instead
    of trained, and listed in out_dir/reused.json and the result's `reused`. A SISO set that shares some objects'
    keypoints with another set trains only the other objects' networks.
    """
    if len(train) == 0:
        raise DataError(None, "no training segments")
    obj_ids = sorted({int(o) for o in train.obj_ids}) if obj_ids is None else [int(o) for o in obj_ids]
    kk = stack_keypoints(keypoints, train.obj_ids).shape[1]
    if kk != config.num_keypoints:
        raise ConfigError(f"config.num_keypoints is {config.num_keypoints} but the keypoints have {kk} per object")
    device = resolve_device(config.device)
    out = None if out_dir is None else Path(out_dir)
    nets: dict[str, PointVoteNet] = {}
    history: dict[str, list[dict[str, float]]] = {}
    if reuse and out is None:
        raise ConfigError("reuse needs out_dir: a copied network is a checkpoint in the run's own folder")
    reused = reused_networks(out) if out is not None else {}
    if config.mode == "mimo":
        groups = [("mimo", train, val, obj_ids)]
    else:
        groups = [(f"obj_{o:06d}", train.of_object(o), None if val is None else val.of_object(o), [o])
                  for o in obj_ids if np.any(train.obj_ids == o)]
    threads = torch.get_num_threads()
    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    try:
        for name, tr, va, ids in groups:
            data_id = _data_id(tr, va, keypoints, ids)
            ckpt = _checkpoint_path(out, name)
            copied = False
            if out is not None and not (resume and ckpt.is_file()):  # nothing of its own to go on from
                total = _budget(config, len(tr))[1]
                src = next((Path(d) / name / "checkpoint.pt" for d in reuse
                            if finished_checkpoint(Path(d) / name / "checkpoint.pt", config, data_id, total)), None)
                copied = src is not None
                if copied:
                    copy_file_atomic(src, ckpt)
                    reused[name] = str(src)
                if copied or reused.pop(name, None) is not None:
                    write_json(out / REUSED_FILE, reused)
            data_tr = prepare_data(tr, keypoints, ids, device, config)
            data_va = None if va is None or len(va) == 0 else prepare_data(va, keypoints, ids, device, config)
            net, hist = _train_one(name, data_tr, data_va, len(ids), config, ckpt, resume or copied,
                                   progress, max_epochs_this_call, data_id)
            nets[name] = net
            history[name] = hist
    finally:
        torch.set_num_threads(threads)
    used = {int(o): np.asarray(keypoints[int(o)], np.float64) for o in obj_ids if int(o) in keypoints}
    reg = VoteRegressor(config, obj_ids, nets, used, history)
    if out is not None:
        reg.save(out / "regressor.pt")
    return RegressorTrainResult(reg, history, {k: v for k, v in reused.items() if k in nets})


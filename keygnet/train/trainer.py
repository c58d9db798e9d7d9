"""Training KeyGNet: one code path for 1 process, several GPUs and several nodes (torchrun + DDP).

The run in four steps, each a function: `prepare_run` (config, segments and dataset, tensors on the device),
`start_or_resume` (network, optimiser, RUN/checkpoint.pt when resuming), `train_epoch` + `record_epoch` (one epoch,
its log row and checkpoint), `write_run_keypoints` (the read-out); `train` chains them.

RUN/ holds: config.yaml, log.csv (one row per epoch), checkpoint.pt (after every epoch), best.pt (lowest validation
loss), keypoints.json (the read-out, written at the end of every run), tensorboard/ (when tensorboard is installed).

Determinism: every random choice of epoch e and step s is drawn from generators seeded by (seed, e[, s]) -- the data
order, the point subsets, the dropout masks and the penalty's interpolation weights -- never from a running global
state. So `--resume` continues bit-for-bit from the last finished epoch, and the randomness of a global batch does not
depend on how it is split: each rank takes its slice of the same global batch, with the same noise rows, which is why
2 processes train the same model as 1 (LayerNorm has no cross-sample coupling; BatchNorm does, per rank).
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import torch

from ..bop.dataset import BopDataset
from ..devices import resolve_device as _resolve_device
from ..errors import ConfigError, DataError
from ..fileio import atomic_path, copy_file_atomic
from ..keypoints.io import KeypointSet, save_keypoints
from ..model.keygnet import KeyGNet, ObjectFrames
from ..segments import SegmentSet, dataset_root_of
from ..vote_fields import needs_pose as vote_needs_pose
from .checkpoint import CHECKPOINT_FORMAT, load_checkpoint, model_from_checkpoint, new_network, save_run_checkpoint
from .config import TrainConfig, config_from_dict, save_config
from .loss import LossTerms, input_gradient_penalty, keygnet_loss, loss_weights, pair_indices
from .readout import keypoint_params, model_clouds, model_loader, read_out

__all__ = ["CHECKPOINT_FORMAT", "LOG_FIELDS", "BatchPlan", "PreparedRun", "RunProgress", "TrainResult", "batch_plan",
           "build_model", "evaluate", "init_distributed", "keypoint_params", "load_checkpoint", "model_from_checkpoint",
           "prepare_run", "record_epoch", "resolve_device", "start_or_resume", "train", "train_epoch", "train_step",
           "write_run_keypoints"]
LOG_FIELDS = ["epoch", "lr", "alpha", "beta", "train_loss", "train_vote", "train_dispersion", "train_penalty",
              "val_loss", "val_vote", "val_dispersion", "val_min_dist", "seconds", "segments_per_s"]


# ----------------------------------------------------------------------------- distributed set-up

@dataclass
class Dist:
    """This process's place in the job."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialised_here: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    """Join the torchrun job described by RANK / WORLD_SIZE / LOCAL_RANK (gloo on CPU, nccl on CUDA), if any."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if dist.is_initialized():
        return Dist(dist.get_rank(), dist.get_world_size(), local, False)
    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    backend = "nccl" if cuda else "gloo"
    dist.init_process_group(backend=backend, rank=rank, world_size=world)
    return Dist(rank, world, local, True)


def resolve_device(device: str | None, d: Dist) -> torch.device:
    """'cpu', 'cuda', 'cuda:N' or 'auto' (CUDA when available); under torchrun each rank takes cuda:LOCAL_RANK."""
    return _resolve_device(device, local_rank=d.local_rank, world=d.world)


def _all_reduce_sum(values: torch.Tensor, d: Dist) -> torch.Tensor:
    if d.world > 1:
        import torch.distributed as dist

        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def _barrier(d: Dist) -> None:
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()


# ----------------------------------------------------------------------------- data on the device

@dataclass
class SegmentTensors:
    """A segment set as tensors on the training device."""

    points: torch.Tensor  # (S, N, 3) float32 mm
    colors: torch.Tensor  # (S, N, 3)
    rows: torch.Tensor  # (S,) object row in the frames table
    unit: torch.Tensor  # (S,) mm: loss unit of each segment's object
    diameter: torch.Tensor  # (S,) mm
    R: torch.Tensor  # (S, 3, 3)
    t: torch.Tensor  # (S, 3) mm
    K: torch.Tensor  # (S, 3, 3)
    half_sizes: torch.Tensor | None = None  # (S, 3) mm: half the model-box size of each segment's object
    floor: torch.Tensor | None = None  # (S,) mm: separation floor of each segment's object (None: no per-object floor)
    # (O, M, 3) mm and (O, M, 3) rgb: each object's model cloud in frames row order (keypoints_from "model" only)
    cloud_points: torch.Tensor | None = None
    cloud_colors: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def segment_tensors(seg: SegmentSet, frames: ObjectFrames, units: str, device: torch.device,
                    floors: dict[int, float] | None = None) -> SegmentTensors:
    """The segments as tensors; floors {obj_id: mm} gives each segment its object's separation floor (0 if absent)."""
    rows = frames.index(seg.obj_ids)
    diam = frames.diameters[rows]
    unit = diam / 2.0 if units == "object" else np.full(len(rows), frames.dataset_scale)
    f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)  # noqa: E731
    half = frames.half_sizes[rows] if frames.half_sizes is not None else np.ones((len(rows), 3))
    floor = f([floors.get(int(o), 0.0) for o in seg.obj_ids]) if floors else None
    return SegmentTensors(f(seg.points), f(seg.colors), torch.as_tensor(rows, device=device), f(unit), f(diam),
                          f(seg.R_m2c), f(seg.t_m2c), f(seg.K), f(half), floor)


def _generator(*key: int) -> torch.Generator:
    """A CPU generator seeded by a tuple of integers (stable across runs and machines)."""
    h = 0x9E3779B97F4A7C15
    for k in key:
        h = (h ^ (int(k) & 0xFFFFFFFFFFFFFFFF)) * 0x100000001B3 & 0xFFFFFFFFFFFFFFFF
    return torch.Generator().manual_seed(h & 0x7FFFFFFFFFFFFFFF)


@dataclass
class BatchNoise:
    """The randomness of one global batch (rows follow the batch)."""

    point_index: torch.Tensor | None  # (B, n) indices into the cached points, or None (use all)
    dropout: torch.Tensor  # (B, D) uniform
    gp_eps: torch.Tensor  # (B, P, n) uniform


def batch_noise(seed: int, epoch: int, step: int, batch: int, cached_points: int, points: int, dropout_width: int,
                num_keypoints: int) -> BatchNoise:
    g = _generator(seed, 1, epoch, step)
    n = min(points, cached_points)
    idx = None
    if cached_points > points:
        idx = torch.argsort(torch.rand(batch, cached_points, generator=g), dim=1)[:, :points]
    drop = torch.rand(batch, max(dropout_width, 1), generator=g)
    p = len(pair_indices(num_keypoints).i)
    eps = torch.rand(batch, p, n, generator=g)
    return BatchNoise(idx, drop, eps)


def _take(data: SegmentTensors, ids: torch.Tensor, point_index: torch.Tensor | None):
    pts, cols = data.points[ids], data.colors[ids]
    if point_index is not None:
        pi = point_index.to(pts.device)
        pts = torch.gather(pts, 1, pi[..., None].expand(-1, -1, 3))
        cols = torch.gather(cols, 1, pi[..., None].expand(-1, -1, 3))
    return pts, cols


# ----------------------------------------------------------------------------- one step

@dataclass
class StepSums:
    """Sums over segments of the per-segment loss terms (float64), for epoch means."""

    n: float = 0.0
    loss: float = 0.0
    vote: float = 0.0
    dispersion: float = 0.0
    penalty: float = 0.0
    min_dist: float = 0.0

    def as_tensor(self) -> torch.Tensor:
        return torch.tensor([self.n, self.loss, self.vote, self.dispersion, self.penalty, self.min_dist],
                            dtype=torch.float64)

    @classmethod
    def from_tensor(cls, t: torch.Tensor) -> StepSums:
        return cls(*[float(v) for v in t.tolist()])

    def mean(self, name: str) -> float:
        return getattr(self, name) / self.n if self.n else float("nan")


class BatchLoss(NamedTuple):
    """The loss of one batch of segments and the keypoints it was computed with.

    terms: the LossTerms (per-segment (B,) tensors and their mean)
    keypoints: (B, K, 3) mm, object frame, the keypoints each segment was scored with
    """

    terms: LossTerms
    keypoints: torch.Tensor


def compute_loss(net: torch.nn.Module, core: KeyGNet, config: TrainConfig, data: SegmentTensors, ids: torch.Tensor,
                 noise_rows: BatchNoise, alpha: float, beta: float, train: bool) -> BatchLoss:
    """Loss terms of segments ids (local rows of data) with their slice of the batch noise."""
    pts, cols = _take(data, ids, noise_rows.point_index)
    lc = config.loss
    drop = noise_rows.dropout.to(pts.device) if train else None
    rows = data.rows[ids]
    color = config.model.use_color
    inputs, in_rows, to_segments = (pts, cols), rows, None
    if config.keypoints_from == "model":
        inputs, in_rows, to_segments, drop = _object_clouds(data, rows, drop)
    kps = net(inputs[0], inputs[1] if color else None, in_rows, drop)
    input_pen = None
    if train and lc.gp_form == "input" and lc.gp_lambda > 0:
        input_pen = input_gradient_penalty(lambda p, c: core.raw(p, c, drop), inputs[0], inputs[1] if color else None)
    if to_segments is not None:
        kps = kps[to_segments]
        input_pen = input_pen[to_segments] if input_pen is not None else None
    elif config.keypoints_from == "object-mean":
        kps = object_mean_keypoints(kps, rows)
    needs_pose = vote_needs_pose(lc.vote_type)
    terms = keygnet_loss(kps, pts, data.unit[ids], data.diameter[ids], lc, alpha, beta,
                         data.R[ids] if needs_pose else None, data.t[ids] if needs_pose else None,
                         data.K[ids] if needs_pose else None, noise_rows.gp_eps.to(pts.device), input_pen,
                         data.half_sizes[ids] if data.half_sizes is not None else None,
                         data.floor[ids] if data.floor is not None else None)
    return BatchLoss(terms, kps)


def _object_clouds(data: SegmentTensors, rows: torch.Tensor, drop: torch.Tensor | None):
    """((points, colours) of the U objects in rows (B,), their rows (U,), segment -> object index (B,), dropout (U, D)):
    the model clouds to feed instead of the segments; each cloud takes its object's first segment's dropout row."""
    if data.cloud_points is None or data.cloud_colors is None:
        raise ConfigError("keypoints_from 'model' needs the objects' model clouds (segment_tensors + readout.model_clouds)")
    uniq, inv = torch.unique(rows, return_inverse=True)
    first = torch.full((len(uniq),), len(rows), device=rows.device).scatter_reduce(
        0, inv, torch.arange(len(rows), device=rows.device), "amin")
    return (data.cloud_points[uniq], data.cloud_colors[uniq]), uniq, inv, None if drop is None else drop[first]


def object_mean_keypoints(kps: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Each segment's keypoints (B, K, 3) replaced by the mean over the segments of its object (rows (B,)) in kps."""
    uniq, inv = torch.unique(rows, return_inverse=True)
    sums = torch.zeros((len(uniq),) + kps.shape[1:], dtype=kps.dtype, device=kps.device).index_add(0, inv, kps)
    counts = torch.bincount(inv, minlength=len(uniq)).to(kps.dtype)
    return (sums / counts.view(-1, 1, 1))[inv]


def _min_pair_distance(kps: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    i, j = pair_indices(kps.shape[1], kps.device)
    d = torch.linalg.norm(kps[:, i] - kps[:, j], dim=-1)
    return d.min(-1).values / diameter


def _slice_noise(noise: BatchNoise, sl: slice) -> BatchNoise:
    return BatchNoise(None if noise.point_index is None else noise.point_index[sl], noise.dropout[sl],
                      noise.gp_eps[sl])


# ----------------------------------------------------------------------------- the run

@dataclass
class TrainResult:
    """What a finished run produced."""

    run_dir: Path
    keypoints_path: Path | None
    best_epoch: int
    best_val: float
    epochs_done: int
    history: list[dict[str, Any]]


def build_model(config: TrainConfig, frames: ObjectFrames, device: torch.device) -> KeyGNet:
    """The run's network on `device`, initialised from torch's RNG seeded with config.seed (as train builds it)."""
    torch.manual_seed(config.seed)
    return new_network(config, frames).to(device)


_build = build_model  # the older private name, kept for benchmarks/bench_train.py


def _optimizer(config: TrainConfig, params) -> tuple[torch.optim.Optimizer, Any]:
    o = config.optim
    if o.name == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(params, lr=o.lr, momentum=o.momentum,
                                                     weight_decay=o.weight_decay)
    else:
        opt = torch.optim.Adam(params, lr=o.lr, weight_decay=o.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=o.step_size, gamma=o.gamma) if o.step_size > 0 else None
    return opt, sched


def _comparable(a: dict, b: dict) -> bool:
    """Whether two configs (dicts) describe the same run but for epochs and model.recompute (which changes the memory
    a step takes, not its numbers); older field names read as today's."""
    try:
        a, b = config_from_dict(a).to_dict(), config_from_dict(b).to_dict()
    except ConfigError:
        return False
    for d in (a, b):
        d.pop("epochs", None)
        d["model"].pop("recompute", None)
    return a == b


@dataclass
class PreparedRun:
    """A run's fixed inputs: where it runs, its data as tensors on the device, and its dataset."""

    config: TrainConfig
    dist: Dist
    device: torch.device
    out: Path
    segments: SegmentSet
    dataset_root: Path
    dataset: BopDataset
    frames: ObjectFrames
    load_model: Callable[[int], Any]  # obj_id -> ObjectModel
    train: SegmentTensors
    val: SegmentTensors | None

    data_id: str  # the segments' identity (SegmentSet.fingerprint), recorded in every checkpoint, compared on resume


@dataclass
class RunProgress:
    """A run's mutable state: network (core, and net = core or its DDP wrapper), optimiser, epochs done, the best."""

    core: KeyGNet
    net: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: Any
    start_epoch: int = 0
    best_val: float = math.inf
    best_epoch: int = -1
    history: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class BatchPlan:
    """How an epoch is cut: global batch (all ranks), this rank's share, steps, micro-batch, validation weights."""

    b_global: int
    b_local: int
    steps: int
    micro: int
    alpha_final: float
    beta_final: float


def prepare_run(config: TrainConfig, segments: str | Path | SegmentSet, out_dir: str | Path,
                dataset_root: str | Path | None = None, device: str | None = None) -> PreparedRun:
    """Validate the config, join the torchrun job (if any), read the segments and the dataset, and put the training
    and validation segments (and, for keypoints_from "model", the model clouds) on the device."""
    config.validate()
    d = init_distributed(device or "auto")
    dev = resolve_device(device, d)
    seg = segments if isinstance(segments, SegmentSet) else SegmentSet.load(segments)
    source = None if isinstance(segments, SegmentSet) else segments
    if not len(seg):
        raise DataError(source, "segment cache holds no segments")
    root = dataset_root_of(seg, dataset_root, source)
    ds = BopDataset(root)
    infos = ds.models_info
    missing = sorted(set(seg.object_ids) - set(infos))
    if missing:
        raise DataError(ds.root, f"segments of objects {missing} but models_info.json has no such objects")
    frames = ObjectFrames.from_models_info(infos)
    load_model = model_loader(root)
    if config.batch_size % d.world:
        raise ConfigError(f"batch_size {config.batch_size} must be divisible by the number of processes {d.world}")

    tr_seg, val_seg = seg.split(config.val_fraction, config.seed) if config.val_fraction > 0 else (seg, seg.subset([]))
    units = config.loss.units
    floors = config.separation_floors
    unknown = sorted(set(floors) - set(infos))
    if unknown:
        raise ConfigError(f"separation_floors name objects {unknown} that models_info.json does not have")
    tr = segment_tensors(tr_seg, frames, units, dev, floors)
    va = segment_tensors(val_seg, frames, units, dev, floors) if len(val_seg) else None
    if config.keypoints_from == "model":  # the read-out's clouds: training scores exactly what is read out
        cp, cc = model_clouds(frames, load_model, config.readout_points or config.points, config.seed,
                              set(seg.object_ids))
        for part in (tr, va):
            if part is not None:
                part.cloud_points = torch.as_tensor(cp, device=dev)
                part.cloud_colors = torch.as_tensor(cc, device=dev)
    return PreparedRun(config, d, dev, Path(out_dir), seg, root, ds, frames, load_model, tr, va, seg.fingerprint())


def start_or_resume(run: PreparedRun, resume: bool) -> RunProgress:
    """The network (seeded), its DDP wrapper under torchrun and the optimiser; with `resume`, the state of
    RUN/checkpoint.pt (refused when its config differs but for epochs); without it, a RUN/ that holds a run is
    refused. The main rank then writes RUN/config.yaml."""
    config, d, dev, out = run.config, run.dist, run.device, run.out
    core = build_model(config, run.frames, dev)
    net: torch.nn.Module = core
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(core, device_ids=[dev.index] if dev.type == "cuda" else None)
    opt, sched = _optimizer(config, core.parameters())
    prog = RunProgress(core, net, opt, sched)

    ckpt_path = out / "checkpoint.pt"
    if resume and ckpt_path.is_file():
        state = load_checkpoint(ckpt_path, dev)
        if not _comparable(state["config"], config.to_dict()):
            raise ConfigError(f"{ckpt_path}: --resume with a different configuration than the run's "
                              f"(only epochs may change); use a new --out")
        if state.get("data") not in (None, run.data_id):  # None: a checkpoint written before it was recorded
            raise ConfigError(f"{ckpt_path}: --resume with other segments than the run was trained on (their "
                              f"content differs: another cache, split or extraction); use a new --out")
        core.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        if sched is not None and state.get("sched") is not None:
            sched.load_state_dict(state["sched"])
        torch.set_rng_state(state["rng"]["torch"].cpu())
        prog.start_epoch, prog.best_val, prog.best_epoch = state["epoch"] + 1, state["best_val"], state["best_epoch"]
        prog.history = list(state.get("history", []))
    elif ckpt_path.is_file():
        raise ConfigError(f"{out} already holds a run (checkpoint.pt): pass --resume to continue it, "
                          f"or choose another --out")
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        save_config(out / "config.yaml", config)
    return prog


def batch_plan(config: TrainConfig, n_train: int, d: Dist) -> BatchPlan:
    """The global batch (at most the training set, a multiple of the world size), its per-rank share and the steps
    per epoch; raises DataError when the training segments cannot be split over the processes."""
    b_global = min(config.batch_size, n_train - n_train % d.world) if n_train < config.batch_size \
        else config.batch_size
    b_global -= b_global % d.world
    if b_global < d.world:
        raise DataError(None, f"{n_train} training segments cannot be split over {d.world} processes")
    b_local = b_global // d.world
    steps = max(n_train // b_global, 1)
    micro = config.micro_batch if config.micro_batch > 0 else b_local
    alpha_f, beta_f = loss_weights(10 ** 9, config.schedule.alpha, config.schedule.beta, config.schedule.swap_epoch)
    return BatchPlan(b_global, b_local, steps, micro, alpha_f, beta_f)


def train_epoch(run: PreparedRun, prog: RunProgress, plan: BatchPlan, epoch: int, progress: bool) -> dict[str, Any]:
    """One epoch: the optimiser steps over a seeded permutation of the training segments, the schedule's step, the
    validation sums; appends the log row (LOG_FIELDS) to prog.history, updates the best, and returns the row."""
    config, d, tr, core, net = run.config, run.dist, run.train, prog.core, prog.net
    t0 = time.perf_counter()
    alpha, beta = loss_weights(epoch, config.schedule.alpha, config.schedule.beta, config.schedule.swap_epoch)
    net.train()
    perm = torch.randperm(len(tr), generator=_generator(config.seed, 0, epoch))
    sums = StepSums()
    bar = _progress(plan.steps, f"epoch {epoch + 1}/{config.epochs}", progress and d.main)
    for step in range(plan.steps):
        ids_global = perm[step * plan.b_global: (step + 1) * plan.b_global]
        noise = batch_noise(config.seed, epoch, step, len(ids_global), tr.points.shape[1], config.points,
                            core.dropout_width, config.num_keypoints)
        train_step(net, core, prog.opt, config, tr, ids_global, noise, alpha, beta, d, plan.micro, sums)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{sums.mean('loss'):.4f}")
    if bar is not None:
        bar.close()
    if prog.sched is not None:
        prog.sched.step()
    train_sums = StepSums.from_tensor(_all_reduce_sum(sums.as_tensor().to(run.device), d).cpu())
    va = run.val
    val_sums = evaluate(net, core, config, va, plan.alpha_final, plan.beta_final, d) if va is not None else None
    val_loss = val_sums.mean("loss") if val_sums is not None else train_sums.mean("loss")
    seconds = time.perf_counter() - t0
    row = {"epoch": epoch, "lr": prog.opt.param_groups[0]["lr"], "alpha": alpha, "beta": beta,
           "train_loss": train_sums.mean("loss"), "train_vote": train_sums.mean("vote"),
           "train_dispersion": train_sums.mean("dispersion"), "train_penalty": train_sums.mean("penalty"),
           "val_loss": val_loss, "val_vote": val_sums.mean("vote") if val_sums else float("nan"),
           "val_dispersion": val_sums.mean("dispersion") if val_sums else float("nan"),
           "val_min_dist": val_sums.mean("min_dist") if val_sums else float("nan"),
           "seconds": seconds, "segments_per_s": train_sums.n / seconds}
    prog.history.append(row)
    if val_loss < prog.best_val:
        prog.best_val, prog.best_epoch = val_loss, epoch
    return row


def record_epoch(run: PreparedRun, prog: RunProgress, row: dict[str, Any], writer) -> None:
    """On the main rank: the row into log.csv (and tensorboard), the state into checkpoint.pt, and into best.pt when
    this epoch is the best so far; then every rank waits for it."""
    d, out, epoch = run.dist, run.out, row["epoch"]
    if d.main:
        _log_csv(out / "log.csv", row, fresh=(epoch == 0))
        if writer is not None:
            for k, v in row.items():
                if k != "epoch":
                    writer.add_scalar(k, v, epoch)
        ckpt_path = out / "checkpoint.pt"
        sched = prog.sched
        state = {"epoch": epoch, "model": prog.core.state_dict(),
                 "optim": prog.opt.state_dict(), "sched": sched.state_dict() if sched is not None else None,
                 "best_val": prog.best_val, "best_epoch": prog.best_epoch, "config": run.config.to_dict(),
                 "frames": run.frames.to_json(), "rng": {"torch": torch.get_rng_state()}, "history": prog.history,
                 "dataset": str(Path(run.dataset_root).resolve()), "data": run.data_id}
        save_run_checkpoint(ckpt_path, state)
        if prog.best_epoch == epoch:
            copy_file_atomic(ckpt_path, out / "best.pt")
    _barrier(d)


def write_run_keypoints(run: PreparedRun, prog: RunProgress) -> Path:
    """Load the best checkpoint (else the last) into the network, read the keypoints out (config.readout) and
    write RUN/keypoints.json."""
    config, out = run.config, run.out
    best_path, ckpt_path = out / "best.pt", out / "checkpoint.pt"
    src = best_path if best_path.is_file() else ckpt_path
    if src.is_file():
        prog.core.load_state_dict(load_checkpoint(src, run.device)["model"])
    ro = read_out(prog.core, config.readout, run.load_model, run.dataset.obj_ids, run.segments,
                  points=config.readout_points or config.points, seed=config.seed, device=run.device)
    kpset = KeypointSet(ro.keypoints, method="keygnet", vote_type=config.vote_type, seed=config.seed,
                        dataset=str(Path(run.dataset_root).resolve()),
                        params=keypoint_params(config, ro, prog.best_epoch, prog.best_val, len(prog.history)))
    return save_keypoints(out / "keypoints.json", kpset)


def train(config: TrainConfig, segments: str | Path | SegmentSet, out_dir: str | Path,
          dataset_root: str | Path | None = None, resume: bool = False, device: str | None = None,
          progress: bool = True, write_keypoints: bool = True, max_epochs_this_call: int | None = None) -> TrainResult:
    """Train KeyGNet on a segment cache and write RUN/ (see the module docstring).

    dataset_root (default: the cache's meta "dataset") supplies models_info (bound, units) and the models (read-out).
    max_epochs_this_call stops after that many epochs (as if the run were killed), for tests and time-boxed jobs.
    """
    run = prepare_run(config, segments, out_dir, dataset_root, device)
    prog = start_or_resume(run, resume)
    d = run.dist
    writer = _tensorboard(run.out) if d.main else None
    plan = batch_plan(config, len(run.train), d)
    epochs_run = 0
    for epoch in range(prog.start_epoch, config.epochs):
        if max_epochs_this_call is not None and epochs_run >= max_epochs_this_call:
            break
        row = train_epoch(run, prog, plan, epoch, progress)
        record_epoch(run, prog, row, writer)
        epochs_run += 1

    done = len(prog.history)
    kp_path = None
    if write_keypoints and d.main and (done >= config.epochs or max_epochs_this_call is None):
        kp_path = write_run_keypoints(run, prog)
    if writer is not None:
        writer.close()
    _barrier(d)
    if d.initialised_here:
        import torch.distributed as dist

        dist.destroy_process_group()
    return TrainResult(run.out, kp_path, prog.best_epoch, prog.best_val, done, prog.history)


def train_step(net, core: KeyGNet, opt: torch.optim.Optimizer, config: TrainConfig, data: SegmentTensors,
               ids_global: torch.Tensor, noise: BatchNoise, alpha: float, beta: float, d: Dist = Dist(),
               micro: int = 0, sums: StepSums | None = None) -> None:
    """One optimiser step on this rank's slice of a global batch, in micro-batches of `micro` (0 = all at once)."""
    b_local = len(ids_global) // d.world
    micro = micro if micro > 0 else b_local
    lo = d.rank * b_local
    opt.zero_grad(set_to_none=True)
    for c0 in range(0, b_local, micro):
        sl = slice(lo + c0, lo + min(c0 + micro, b_local))
        ids = ids_global[sl].to(data.points.device)
        terms, kps = _forward_backward(net, core, config, data, ids, _slice_noise(noise, sl), alpha, beta,
                                       scale=1.0 / b_local, sync=(c0 + micro >= b_local), d=d)
        if sums is not None:
            _accumulate(sums, terms, kps, data.diameter[ids])
    opt.step()


def _forward_backward(net, core, config, data, ids, noise, alpha, beta, scale, sync, d):
    ctx = net.no_sync() if (d.world > 1 and not sync) else contextlib.nullcontext()
    with ctx:
        terms, kps = compute_loss(net, core, config, data, ids, noise, alpha, beta, train=True)
        (terms.per_segment.sum() * scale).backward()
    return terms, kps


def _accumulate(sums: StepSums, terms, kps: torch.Tensor, diameter: torch.Tensor,
                exclude_penalty: bool = False) -> None:
    with torch.no_grad():
        sums.n += float(terms.per_segment.numel())
        loss = terms.per_segment.double()
        if exclude_penalty:  # validation: the loss without the penalty (no gradient, or needs the input gradient)
            loss = loss - terms.alpha * terms.penalty.double()
        sums.loss += float(loss.sum())
        sums.vote += float(terms.vote.double().sum())
        sums.dispersion += float(terms.dispersion.double().sum())
        sums.penalty += float(terms.penalty.double().sum())
        sums.min_dist += float(_min_pair_distance(kps.detach(), diameter).double().sum())


@torch.no_grad()
def evaluate(net, core: KeyGNet, config: TrainConfig, data: SegmentTensors, alpha: float, beta: float,
             d: Dist = Dist(), batch: int = 32) -> StepSums:
    """Validation sums with the final alpha/beta (comparable across epochs), fixed noise, the loss without the
    gradient penalty (it adds no gradient in the "votes" form and needs the input gradient in the "input" form);
    sharded over ranks."""
    net.eval()
    sums = StepSums()
    n = len(data)
    for s in range(d.rank * batch, n, batch * d.world):
        ids = torch.arange(s, min(s + batch, n), device=data.points.device)
        noise = batch_noise(config.seed, -1, s, len(ids), data.points.shape[1], config.points, core.dropout_width,
                            config.num_keypoints)
        terms, kps = compute_loss(core, core, config, data, ids, noise, alpha, beta, train=False)
        _accumulate(sums, terms, kps, data.diameter[ids], exclude_penalty=True)
    return StepSums.from_tensor(_all_reduce_sum(sums.as_tensor().to(data.points.device), d).cpu())


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", leave=False)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed
        return None
    return SummaryWriter(str(out / "tensorboard"))


def _log_csv(path: Path, row: dict, fresh: bool) -> None:
    rows = []
    if path.is_file() and not fresh:
        with open(path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if int(r["epoch"]) < int(row["epoch"])]
    rows.append({k: row[k] for k in LOG_FIELDS})
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=LOG_FIELDS)
            w.writeheader()
            w.writerows(rows)

"""Per-point vote regressor: a small point network that predicts one scheme's votes for every keypoint.

Input: one segment in the camera frame, i.e. the visible surface of one object instance back-projected from the
depth inside its visible mask. Segmentation is taken as given (the GT visible mask); the network never sees the
pose. Per point: xyz centred on the segment's mean point and divided by a dataset-level constant `scale_mm`
(the estimator does not know the pose, so it cannot centre on the object), rgb in [0, 1] and, optionally, the
point's viewing ray (x/z, y/z) (the segment's place in the image, which the 2D vector field depends on).

Output per point and keypoint: radial distance (RCVPose), 3D offset k - p in the camera frame (PVN3D), or 2D
unit vector towards the keypoint's pixel (PVNet). Radii and offsets are regressed in units of scale_mm and
returned in mm; vectors are returned normalised. Loss: smooth L1 (beta = `loss_beta`, in those units) between
predicted and GT votes, averaged over points, keypoints and components.

Architecture (`PointVoteNet`, a DGCNN-lite for per-point outputs): three EdgeConv layers on the xyz kNN graph
(k neighbours; EdgeConv, PointLayer and knn come from keygnet.model.dgcnn), a per-point layer to `global_width`,
max + mean pooling to a global feature, then per point [local features, global feature, object embedding]
through two per-point layers to the head. LayerNorm throughout, no dropout.

SISO: one network per object, trained on that object's segments. MIMO: one network for all objects, the object
id entering as a learned embedding (`embed_dim`); with head="per_object" it also has one output head per object
(the paper's "single network for all keypoints of all objects"), with head="shared" all objects share the head.
Both use the same architecture and the same budget: `epochs` passes over the network's own training segments
(or `max_steps` steps), same batch size, same learning-rate schedule.

Training: `train_regressor` with a `RegressorConfig`; a checkpoint per network after every epoch
(`out_dir/<net>/checkpoint.pt`, written atomically) and resume from it (the batch order and point subsets of
epoch e depend only on (seed, e), so a resumed run reproduces an uninterrupted one); `--device` cpu/cuda/auto.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .. import version_string
from ..errors import ConfigError, DataError
from ..fileio import atomic_path
from ..model.dgcnn import EdgeConv, PointLayer, global_index, knn
from ..segments import SegmentSet
from .targets import (VOTE_DIMS, check_scheme, gt_keypoints_camera, gt_votes_torch, segment_points_camera,
                      stack_keypoints)

CHECKPOINT_FORMAT = "keygnet-vote-regressor"


@dataclass(frozen=True)
class RegressorConfig:
    """Vote regressor: scheme, mode (siso/mimo), architecture, training budget and schedule, seed, device."""

    scheme: str = "offset"
    mode: str = "mimo"  # "siso": one network per object; "mimo": one for all (object id as input)
    head: str = "shared"  # mimo only: "shared" head, or "per_object" heads
    num_keypoints: int = 9
    scale_mm: float = 100.0  # dataset-level constant (use dataset_scale: the largest model half-extent)
    k: int = 16
    widths: tuple[int, ...] = (64, 64)
    global_width: int = 256
    head_widths: tuple[int, ...] = (128, 64)
    embed_dim: int = 16
    use_color: bool = True
    use_rays: bool = True
    train_points: int = 512  # points per segment per step (random subset); prediction uses all, in chunks of this
    batch_size: int = 16
    epochs: int = 20
    max_steps: int | None = None  # stop after this many steps (per network) even within an epoch
    lr: float = 1e-3
    weight_decay: float = 0.0
    lr_schedule: str = "cosine"  # cosine | step | constant
    lr_step_epochs: int = 50
    lr_gamma: float = 0.1
    loss_beta: float = 0.01
    grad_clip: float = 10.0
    seed: int = 0
    device: str = "cpu"  # cpu | cuda | cuda:N | auto

    def __post_init__(self) -> None:
        check_scheme(self.scheme)
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "head_widths", tuple(int(w) for w in self.head_widths))
        if self.mode not in ("siso", "mimo"):
            raise ConfigError(f"mode must be 'siso' or 'mimo', got {self.mode!r}")
        if self.head not in ("shared", "per_object"):
            raise ConfigError(f"head must be 'shared' or 'per_object', got {self.head!r}")
        if self.lr_schedule not in ("cosine", "step", "constant"):
            raise ConfigError(f"lr_schedule must be cosine, step or constant, got {self.lr_schedule!r}")
        if self.num_keypoints < 1 or self.scale_mm <= 0 or self.train_points < 8 or self.batch_size < 1:
            raise ConfigError("num_keypoints >= 1, scale_mm > 0, train_points >= 8 and batch_size >= 1 are required")

    @property
    def vote_dim(self) -> int:
        """Numbers per vote: 1 radial, 3 offset, 2 vector."""
        return VOTE_DIMS[self.scheme]

    def to_json(self) -> dict[str, Any]:
        """The config as a JSON-able dict."""
        d = asdict(self)
        d["widths"], d["head_widths"] = list(self.widths), list(self.head_widths)
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> RegressorConfig:
        """Inverse of to_json (unknown keys are an error)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown regressor config keys {unknown}")
        return cls(**{k: (tuple(v) if k in ("widths", "head_widths") else v) for k, v in d.items()})


def dataset_scale(models_info: Mapping[int, Any], obj_ids: Sequence[int] | None = None) -> float:
    """The dataset-level normalisation constant (mm): the largest model half-extent max(size_xyz) / 2."""
    ids = list(models_info) if obj_ids is None else [int(o) for o in obj_ids]
    return float(max(np.max(np.asarray(models_info[o].size_xyz, float)) for o in ids) / 2.0)


def resolve_device(device: str) -> torch.device:
    """torch.device for 'cpu', 'cuda', 'cuda:N' or 'auto' (cuda when available); ConfigError when unavailable."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} requested but CUDA is not available")
    try:
        return torch.device(device)
    except RuntimeError as exc:
        raise ConfigError(f"unknown device {device!r}: {exc}") from None


class PointVoteNet(nn.Module):
    """Segment points (B, N, C_in) + object index (B,) -> per-point votes (B, N, K * D) in normalised units."""

    def __init__(self, config: RegressorConfig, num_objects: int):
        super().__init__()
        c = config
        self.config = c
        self.num_objects = max(1, int(num_objects))
        c_in = 3 + (3 if c.use_color else 0) + (2 if c.use_rays else 0)
        self.edges = nn.ModuleList()
        for w in c.widths:
            self.edges.append(EdgeConv(c_in, w, "layer"))
            c_in = w
        local = sum(c.widths)
        self.point = PointLayer(local, c.global_width, "layer")
        self.glob = nn.Sequential(nn.Linear(2 * c.global_width, c.global_width), nn.LayerNorm(c.global_width),
                                  nn.LeakyReLU(0.2))
        self.embed = nn.Embedding(self.num_objects, c.embed_dim) if c.embed_dim > 0 else None
        h0 = c.head_widths[0] if c.head_widths else c.global_width
        # first head layer on [local, global, embedding]: the per-sample part is computed once per sample
        self.head_local = nn.Linear(local, h0, bias=False)
        self.head_global = nn.Linear(c.global_width + max(c.embed_dim, 0), h0, bias=False)
        self.head_norm = nn.LayerNorm(h0)
        dims = [h0, *c.head_widths[1:]]
        self.head_layers = nn.ModuleList(PointLayer(dims[i], dims[i + 1], "layer") for i in range(len(dims) - 1))
        self.heads = self.num_objects if (c.mode == "mimo" and c.head == "per_object") else 1
        self.out_dim = c.num_keypoints * c.vote_dim
        self.out = nn.Linear(dims[-1], self.out_dim * self.heads)

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, C_in): normalised xyz first; obj_index (B,) long, index into the network's objects."""
        B, N, _ = x.shape
        if obj_index is None:
            obj_index = torch.zeros(B, dtype=torch.long, device=x.device)
        gidx = global_index(knn(x[..., :3], self.config.k))
        feats, h = [], x
        for layer in self.edges:
            h = layer(h, gidx)
            feats.append(h)
        local = torch.cat(feats, -1)
        g = self.point(local)
        g = self.glob(torch.cat([g.amax(1), g.mean(1)], -1))  # (B, global_width)
        if self.embed is not None:
            g = torch.cat([g, self.embed(obj_index)], -1)
        h = F.leaky_relu(self.head_norm(self.head_local(local) + self.head_global(g)[:, None, :]), 0.2)
        for layer in self.head_layers:
            h = layer(h)
        out = self.out(h)
        if self.heads > 1:
            out = out.view(B, N, self.heads, self.out_dim)
            out = out[torch.arange(B, device=x.device), :, obj_index]  # (B, N, out_dim)
        return out


def network_inputs(points_cam: torch.Tensor, colors: torch.Tensor, config: RegressorConfig) -> torch.Tensor:
    """Per-point network input (B, N, C_in) from camera-frame points (B, N, 3) mm and colours (B, N, 3)."""
    centre = points_cam.mean(1, keepdim=True)
    parts = [(points_cam - centre) / config.scale_mm]
    if config.use_color:
        parts.append(colors)
    if config.use_rays:
        parts.append(points_cam[..., :2] / points_cam[..., 2:3].clamp_min(1e-6))
    return torch.cat(parts, -1)


def normalise_votes(votes: torch.Tensor, config: RegressorConfig) -> torch.Tensor:
    """GT votes (B, K, N[, D]) in mm/unit -> network targets (B, N, K * D)."""
    if config.scheme != "vector":
        votes = votes / config.scale_mm
    if votes.dim() == 3:
        votes = votes[..., None]
    B, K, N, D = votes.shape
    return votes.permute(0, 2, 1, 3).reshape(B, N, K * D)


def denormalise_votes(out: torch.Tensor, config: RegressorConfig) -> torch.Tensor:
    """Network outputs (B, N, K * D) -> votes (B, K, N[, D]) in mm (radial, offset) or unit vectors (vector)."""
    B, N, _ = out.shape
    v = out.view(B, N, config.num_keypoints, config.vote_dim).permute(0, 2, 1, 3)
    if config.scheme == "vector":
        return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    v = v * config.scale_mm
    return v[..., 0] if config.scheme == "radial" else v


def vote_loss(pred: torch.Tensor, target: torch.Tensor, config: RegressorConfig) -> torch.Tensor:
    """Smooth L1 between network outputs and normalised targets (B, N, K * D), mean over everything."""
    return F.smooth_l1_loss(pred, target, beta=config.loss_beta)


def vote_error(pred_votes: np.ndarray, gt: np.ndarray, scheme: str) -> float:
    """Mean vote error: mm (|radius| error, offset vector error) or degrees (vector angle)."""
    if scheme == "radial":
        return float(np.mean(np.abs(pred_votes - gt)))
    if scheme == "offset":
        return float(np.mean(np.linalg.norm(pred_votes - gt, axis=-1)))
    cos = np.clip((pred_votes * gt).sum(-1), -1.0, 1.0)
    return float(np.degrees(np.mean(np.arccos(cos))))


@dataclass
class _Data:
    """Training arrays of one network (float32 torch, on the device)."""

    points: torch.Tensor  # (S, N, 3) camera mm
    colors: torch.Tensor  # (S, N, 3)
    keypoints: torch.Tensor  # (S, K, 3) camera mm (GT-posed)
    K: torch.Tensor  # (S, 3, 3)
    obj_index: torch.Tensor  # (S,)


def _prepare(segments: SegmentSet, keypoints: Mapping[int, np.ndarray], obj_ids: Sequence[int],
             device: torch.device) -> _Data:
    lut = {int(o): i for i, o in enumerate(obj_ids)}
    idx = np.array([lut[int(o)] for o in segments.obj_ids], np.int64)
    f = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=device)  # noqa: E731
    return _Data(f(segment_points_camera(segments)), f(segments.colors), f(gt_keypoints_camera(segments, keypoints)),
                 f(segments.K), torch.as_tensor(idx, device=device))


def _targets(data: _Data, rows: torch.Tensor, cols: torch.Tensor | None, config: RegressorConfig
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inputs (B, P, C), normalised targets (B, P, K * D) and object index (B,) of segments `rows`, points `cols` (B, P)."""
    pts = data.points[rows]
    col = data.colors[rows]
    if cols is not None:
        pts = torch.gather(pts, 1, cols[..., None].expand(-1, -1, 3))
        col = torch.gather(col, 1, cols[..., None].expand(-1, -1, 3))
    kp = data.keypoints[rows]
    with torch.no_grad():
        v = gt_votes_torch(config.scheme, pts, kp, data.K[rows])
    return network_inputs(pts, col, config), normalise_votes(v, config), data.obj_index[rows]


def _lr_factor(config: RegressorConfig, epoch: int, total_epochs: int) -> float:
    if config.lr_schedule == "constant":
        return 1.0
    if config.lr_schedule == "step":
        return config.lr_gamma ** (epoch // max(1, config.lr_step_epochs))
    return 0.5 * (1.0 + math.cos(math.pi * epoch / max(1, total_epochs)))


class VoteRegressor:
    """Trained vote network(s) of one scheme: SISO (one per object) or MIMO (one for all); a VoteSource.

    `predict(segments)` needs only what an estimator observes: the camera-frame points, colours, object ids
    (the segmentation's class) and K; keypoints, if passed, are only checked for their count.
    """

    def __init__(self, config: RegressorConfig, obj_ids: Sequence[int], nets: Mapping[str, PointVoteNet],
                 keypoints: Mapping[int, np.ndarray] | None = None, history: Mapping[str, list] | None = None):
        self.config = config
        self.obj_ids = [int(o) for o in obj_ids]
        self.nets = dict(nets)
        self.keypoints = {int(k): np.asarray(v, np.float64) for k, v in (keypoints or {}).items()}
        self.history = {k: list(v) for k, v in (history or {}).items()}

    @property
    def scheme(self) -> str:
        """The voting scheme the networks predict."""
        return self.config.scheme

    def net_for(self, obj_id: int) -> tuple[str, PointVoteNet, int]:
        """(name, network, object index into the network) serving an object."""
        if self.config.mode == "mimo":
            if int(obj_id) not in self.obj_ids:
                raise KeyError(f"object {obj_id} is not one of the regressor's objects {self.obj_ids}")
            return "mimo", self.nets["mimo"], self.obj_ids.index(int(obj_id))
        name = f"obj_{int(obj_id):06d}"
        if name not in self.nets:
            raise KeyError(f"no SISO network for object {obj_id} (have {sorted(self.nets)})")
        return name, self.nets[name], 0

    @torch.no_grad()
    def predict(self, segments: SegmentSet, keypoints: Mapping[int, np.ndarray] | None = None,
                batch_size: int = 32) -> np.ndarray:
        """Votes (S, K, N[, D]) in mm / unit vectors for every point of every segment (camera frame)."""
        c = self.config
        if keypoints is not None and len(segments):
            kk = stack_keypoints(keypoints, segments.obj_ids).shape[1]
            if kk != c.num_keypoints:
                raise ValueError(f"the regressor votes for {c.num_keypoints} keypoints, {kk} were given")
        S, N = len(segments), segments.num_points
        shape = (S, c.num_keypoints, N) + (() if c.scheme == "radial" else (c.vote_dim,))
        out = np.zeros(shape, np.float32)
        if S == 0:
            return out
        pts_all = segment_points_camera(segments).astype(np.float32)
        P = min(c.train_points, N)
        chunks = int(math.ceil(N / P))
        for oid in sorted({int(o) for o in segments.obj_ids}):
            name, net, oi = self.net_for(oid)
            net.eval()
            dev = next(net.parameters()).device
            rows = np.flatnonzero(segments.obj_ids == oid)
            for b in range(0, len(rows), batch_size):
                r = rows[b:b + batch_size]
                # each segment's points split into chunks of P (the training density), the last padded by repeats
                perm = np.stack([np.random.default_rng([c.seed, int(segments.scene_ids[i]), int(segments.im_ids[i]),
                                                        int(segments.gt_ids[i])]).permutation(N) for i in r])
                pad = chunks * P - N
                if pad:
                    perm = np.concatenate([perm, perm[:, :pad]], 1)
                cols = perm.reshape(len(r), chunks, P)
                pts = torch.as_tensor(pts_all[r[:, None, None], cols].reshape(-1, P, 3), device=dev)
                col = torch.as_tensor(segments.colors[r[:, None, None], cols].reshape(-1, P, 3), device=dev)
                obj = torch.full((pts.shape[0],), oi, dtype=torch.long, device=dev)
                v = denormalise_votes(net(network_inputs(pts, col, c), obj), c).cpu().numpy()
                v = v.reshape(len(r), chunks, *v.shape[1:])  # (B, chunks, K, P[, D])
                for bi, i in enumerate(r):
                    for ch in range(chunks):
                        out[i][:, cols[bi, ch]] = v[bi, ch]
        return out

    def save(self, path: str | Path) -> Path:
        """Write the regressor (config, object ids, keypoints, weights, history) to one file, atomically."""
        path = Path(path)
        state = {"format": CHECKPOINT_FORMAT, "version": version_string(), "config": self.config.to_json(),
                 "obj_ids": self.obj_ids, "keypoints": {str(k): v.tolist() for k, v in self.keypoints.items()},
                 "nets": {k: {"num_objects": n.num_objects, "state_dict": n.state_dict()} for k, n in self.nets.items()},
                 "history": self.history}
        with atomic_path(path) as tmp:
            torch.save(state, tmp)
        return path

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> VoteRegressor:
        """Read a regressor written by save (or the final model of train_regressor)."""
        path = Path(path)
        if not path.is_file():
            raise DataError(path, "vote regressor file not found")
        try:
            state = torch.load(path, map_location=resolve_device(device), weights_only=False)
        except Exception as exc:  # noqa: BLE001 - torch raises many kinds
            raise DataError(path, f"cannot read vote regressor: {exc}") from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise DataError(path, "not a keygnet vote regressor file")
        config = replace(RegressorConfig.from_json(state["config"]), device=device)
        nets = {}
        for name, d in state["nets"].items():
            net = PointVoteNet(config, d["num_objects"]).to(resolve_device(device))
            net.load_state_dict(d["state_dict"])
            nets[name] = net
        return cls(config, state["obj_ids"], nets, {int(k): np.array(v) for k, v in state["keypoints"].items()},
                   state.get("history"))


@dataclass
class TrainResult:
    """The trained regressor and, per network, the history rows (epoch, step, train_loss, val_loss, val_err, elapsed_s)."""

    regressor: VoteRegressor
    history: dict[str, list[dict[str, float]]] = field(default_factory=dict)


def _checkpoint_path(out_dir: Path | None, name: str) -> Path | None:
    return None if out_dir is None else out_dir / name / "checkpoint.pt"


def _evaluate(net: PointVoteNet, data: _Data, config: RegressorConfig, batch_size: int = 32) -> tuple[float, float]:
    """Validation loss and vote error (mm or deg) on the first train_points points of every segment."""
    net.eval()
    losses, errs, n = 0.0, 0.0, 0
    S = data.points.shape[0]
    P = min(config.train_points, data.points.shape[1])
    with torch.no_grad():
        for b in range(0, S, batch_size):
            rows = torch.arange(b, min(S, b + batch_size), device=data.points.device)
            cols = torch.arange(P, device=data.points.device).expand(len(rows), P)
            x, y, oi = _targets(data, rows, cols, config)
            pred = net(x, oi)
            losses += float(vote_loss(pred, y, config)) * len(rows)
            pv = denormalise_votes(pred, config).cpu().numpy()
            gv = denormalise_votes(y, config).cpu().numpy()
            errs += vote_error(pv, gv, config.scheme) * len(rows)
            n += len(rows)
    net.train()
    return losses / max(n, 1), errs / max(n, 1)


def _train_one(name: str, train: _Data, val: _Data | None, num_objects: int, config: RegressorConfig,
               ckpt: Path | None, resume: bool, progress: bool, max_epochs_this_call: int | None = None
               ) -> tuple[PointVoteNet, list[dict[str, float]]]:
    """Train one network (with per-epoch checkpoints and resume); returns it and its history."""
    from tqdm import tqdm

    device = train.points.device
    with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching the caller's RNG
        torch.manual_seed(config.seed)
        net = PointVoteNet(config, num_objects).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict[str, float]] = []
    start_epoch, step, elapsed = 0, 0, 0.0
    if ckpt is not None and resume and ckpt.is_file():
        try:
            st = torch.load(ckpt, map_location=device, weights_only=False)
        except Exception as exc:  # noqa: BLE001
            raise DataError(ckpt, f"cannot read checkpoint: {exc}") from None
        saved = {k: v for k, v in st.get("config", {}).items() if k != "device"}
        now = {k: v for k, v in config.to_json().items() if k != "device"}
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise ConfigError(f"checkpoint {ckpt} was written with other settings ({', '.join(diff)}); "
                              "use another output folder or do not resume")
        net.load_state_dict(st["state_dict"])
        opt.load_state_dict(st["optimizer"])
        start_epoch, step, elapsed, history = st["epoch"], st["step"], st["elapsed_s"], st["history"]
    S, N = train.points.shape[:2]
    P = min(config.train_points, N)
    steps_per_epoch = max(1, int(math.ceil(S / config.batch_size)))
    total_epochs = config.epochs
    if config.max_steps is not None:
        total_epochs = min(total_epochs, int(math.ceil(config.max_steps / steps_per_epoch)))
    bar = tqdm(total=total_epochs, initial=start_epoch, desc=f"train {config.scheme} {name}", unit="epoch",
               disable=not progress)
    net.train()
    last = total_epochs if max_epochs_this_call is None else min(total_epochs, start_epoch + int(max_epochs_this_call))
    for epoch in range(start_epoch, last):
        if config.max_steps is not None and step >= config.max_steps:
            break
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = config.lr * _lr_factor(config, epoch, total_epochs)
        rng = np.random.default_rng([config.seed, epoch])
        order = rng.permutation(S)
        tot, cnt = 0.0, 0
        for b in range(0, S, config.batch_size):
            if config.max_steps is not None and step >= config.max_steps:
                break
            rows_np = order[b:b + config.batch_size]
            cols_np = np.stack([rng.choice(N, size=P, replace=False) for _ in rows_np])
            rows = torch.as_tensor(rows_np, device=device)
            cols = torch.as_tensor(cols_np, device=device)
            x, y, oi = _targets(train, rows, cols, config)
            loss = vote_loss(net(x, oi), y, config)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
            opt.step()
            tot += float(loss.detach()) * len(rows_np)
            cnt += len(rows_np)
            step += 1
        elapsed += time.perf_counter() - t0
        row = {"epoch": epoch + 1, "step": step, "train_loss": tot / max(cnt, 1), "elapsed_s": elapsed,
               "lr": config.lr * _lr_factor(config, epoch, total_epochs)}
        if val is not None and val.points.shape[0]:
            row["val_loss"], row["val_err"] = _evaluate(net, val, config)
        history.append(row)
        if ckpt is not None:
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(ckpt) as tmp:
                torch.save({"config": config.to_json(), "state_dict": net.state_dict(), "optimizer": opt.state_dict(),
                            "epoch": epoch + 1, "step": step, "elapsed_s": elapsed, "history": history}, tmp)
        bar.update(1)
        bar.set_postfix(loss=f"{row['train_loss']:.4f}", **({"val": f"{row['val_err']:.2f}"} if "val_err" in row else {}))
    bar.close()
    net.eval()
    return net, history


def train_regressor(train: SegmentSet, keypoints: Mapping[int, np.ndarray], config: RegressorConfig,
                    out_dir: str | Path | None = None, val: SegmentSet | None = None, resume: bool = False,
                    progress: bool = True, obj_ids: Sequence[int] | None = None,
                    max_epochs_this_call: int | None = None) -> TrainResult:
    """Train the vote regressor of config.scheme on `train` segments for the model keypoints (K, 3) mm per object.

    keypoints must already include the anchor's centre where it uses one (`targets.scheme_keypoints`).
    SISO trains one network per object present (each on its own segments), MIMO one network on all.
    With out_dir, every network checkpoints after each epoch (out_dir/<net>/checkpoint.pt) and, with resume,
    continues from there (as keygnet.train does: a different configuration is an error); the final regressor is
    written to out_dir/regressor.pt. max_epochs_this_call stops each network after that many more epochs (as if the
    run were killed; a time-boxed job calls again with resume=True to go on).
    obj_ids fixes the objects a MIMO network knows (default: those in `train`), and so its embedding table.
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
    if config.mode == "mimo":
        groups = [("mimo", train, val, obj_ids)]
    else:
        groups = [(f"obj_{o:06d}", train.of_object(o), None if val is None else val.of_object(o), [o])
                  for o in obj_ids if np.any(train.obj_ids == o)]
    for name, tr, va, ids in groups:
        data_tr = _prepare(tr, keypoints, ids, device)
        data_va = None if va is None or len(va) == 0 else _prepare(va, keypoints, ids, device)
        net, hist = _train_one(name, data_tr, data_va, len(ids), config, _checkpoint_path(out, name), resume, progress,
                               max_epochs_this_call)
        nets[name] = net
        history[name] = hist
    used = {int(o): np.asarray(keypoints[int(o)], np.float64) for o in obj_ids if int(o) in keypoints}
    reg = VoteRegressor(config, obj_ids, nets, used, history)
    if out is not None:
        reg.save(out / "regressor.pt")
    return TrainResult(reg, history)

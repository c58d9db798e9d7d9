"""Vote regressor configuration: `RegressorConfig` (validated), the named presets and the dataset scale."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np

from ...errors import ConfigError
from ..schemes import Scheme, get_scheme

ARCHS = ("pointnet", "dgcnn")
NORMS = ("batch", "layer", "none")
LOSSES = ("l1", "smooth_l1", "l2")
SCHEDULES = ("onecycle", "cosine", "step", "constant")
TARGET_NORMS = ("keypoint", "scale")
FRAMES = ("camera", "normal", "pca", "pose")
#: config keys that do not change what a run computes (beyond float rounding): ignored by the resume check
RUNTIME_KEYS = ("device", "num_threads", "max_time_s")


#: numeric fields and their allowed ranges: (name, low, high, low open, high open); None = unbounded
_RANGES: tuple[tuple[str, float | None, float | None, bool, bool], ...] = (
    ("num_keypoints", 1, None, False, False),
    ("scale_mm", 0.0, None, True, False),
    ("k", 1, None, False, False),
    ("global_width", 1, None, False, False),
    ("embed_dim", 0, None, False, False),
    ("normal_k", 3, None, False, False),
    ("loss_beta", 0.0, None, True, False),
    ("train_points", 8, None, False, False),
    ("batch_size", 1, None, False, False),
    ("epochs", 1, None, False, False),
    ("max_steps", 1, None, False, False),
    ("lr", 0.0, None, True, False),
    ("weight_decay", 0.0, None, False, False),
    ("warmup", 0.0, 1.0, False, True),
    ("lr_step_epochs", 1, None, False, False),
    ("lr_gamma", 0.0, None, True, False),
    ("grad_clip", 0.0, None, False, False),
    ("augment_roll_deg", 0.0, 180.0, False, False),
    ("color_jitter", 0.0, 1.0, False, True),
    ("pose_noise_deg", 0.0, 180.0, False, False),
    ("num_threads", 0, None, False, False),
    ("max_time_s", 0.0, None, True, False),
)
_OPTIONAL = ("max_steps", "max_time_s")


def _in_range(value: Any, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or value != value:
        return False
    if lo is not None and (value <= lo if lo_open else value < lo):
        return False
    return not (hi is not None and (value >= hi if hi_open else value > hi))


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if hi is None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


@dataclass(frozen=True)
class RegressorConfig:
    """Vote regressor: scheme, mode (siso/mimo), architecture, targets, training budget and schedule, seed, device."""

    scheme: str = "offset"
    mode: str = "mimo"  # "siso": one network per object; "mimo": one for all (object id as input)
    head: str = "shared"  # mimo only: "shared" head, or "per_object" heads
    num_keypoints: int = 9
    scale_mm: float = 100.0  # dataset-level constant (use dataset_scale: the largest model half-extent)
    arch: str = "pointnet"  # pointnet | dgcnn
    k: int = 16  # dgcnn: neighbours
    widths: tuple[int, ...] = (64, 128)  # per-point layers before pooling (pointnet MLP / dgcnn EdgeConv)
    global_width: int = 256
    head_widths: tuple[int, ...] = (128, 64)
    embed_dim: int = 16
    norm: str = "batch"  # batch | layer | none
    use_color: bool = True
    use_rays: bool = True
    use_centroid: bool = True  # the segment centroid's ray and depth enter the global feature
    use_normals: bool = True  # per-point surface normal (towards the camera) and curvature from the segment's kNN
    normal_k: int = 16  # neighbours for the normals (computed once per segment, on all its points)
    # camera | normal | pca | pose: the frame the network sees the segment and predicts votes in; "pose": the axes of a
    # pose hypothesis (a refiner: trained on GT rotations perturbed by pose_noise_deg, run on a first estimate's pose)
    frame: str = "camera"
    pose_noise_deg: float = 20.0  # frame "pose": rotation noise of the training hypotheses (angle scale, degrees)
    target_norm: str = "keypoint"  # keypoint: per object and keypoint mean/std; scale: mean / scale_mm
    offset_residual: bool = True  # offset: predict k - c, vote = that - (p - c)
    loss: str = "l1"  # l1 | smooth_l1 | l2
    loss_beta: float = 0.1  # smooth_l1 only, standardised units
    train_points: int = 256  # points per segment per step (random subset); prediction uses all, in chunks of this
    batch_size: int = 32
    epochs: int = 30
    max_steps: int | None = None  # stop after this many steps (per network) even within an epoch
    lr: float = 3e-3
    weight_decay: float = 0.0
    lr_schedule: str = "onecycle"  # onecycle | cosine | step | constant (per step)
    warmup: float = 0.1  # onecycle: fraction of the steps spent warming up from lr / 25
    lr_step_epochs: int = 50
    lr_gamma: float = 0.1
    grad_clip: float = 10.0
    augment_roll_deg: float = 180.0  # roll of segment + keypoints about the optical axis, uniform in +-this
    color_jitter: float = 0.1  # colour gain 1 +- this per channel, brightness +- this / 2
    seed: int = 0
    device: str = "cpu"  # cpu | cuda | cuda:N | auto
    num_threads: int = 0  # torch threads while training (0: leave torch's setting)
    precision: str = "float32"  # float32 | bfloat16 (autocast matmuls; fast on CPUs with AMX / AVX512-BF16, GPUs)
    max_time_s: float | None = None  # stop a network once its training time passes this (not reproducible)

    def __post_init__(self) -> None:
        get_scheme(self.scheme)
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "head_widths", tuple(int(w) for w in self.head_widths))
        choices = {"mode": ("siso", "mimo"), "head": ("shared", "per_object"), "arch": ARCHS, "norm": NORMS,
                   "loss": LOSSES, "lr_schedule": SCHEDULES, "target_norm": TARGET_NORMS,
                   "precision": ("float32", "bfloat16"), "frame": FRAMES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        for name, lo, hi, lo_open, hi_open in _RANGES:
            value = getattr(self, name)
            if value is None and name in _OPTIONAL:
                continue
            if not _in_range(value, lo, hi, lo_open, hi_open):
                raise ConfigError(f"{name} must be {_range_text(lo, hi, lo_open, hi_open)}; got {value!r}")
        for name in ("widths", "head_widths"):
            bad = [w for w in getattr(self, name) if w < 1]
            if bad:
                raise ConfigError(f"{name} must all be >= 1; got {list(getattr(self, name))}")
        if not self.widths:
            raise ConfigError("widths needs at least one per-point layer; got ()")

    @property
    def scheme_type(self) -> Scheme:
        """The registered Scheme of `scheme`."""
        return get_scheme(self.scheme)

    @property
    def vote_dim(self) -> int:
        """Numbers per vote (`Scheme.vote_dim`): 1 radial, 3 offset, 2 vector."""
        return self.scheme_type.vote_dim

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


#: Named presets (architecture, points, batch, budget); see regressor_preset and docs/pose.md ("Regressor").
PRESETS: dict[str, dict[str, Any]] = {
    # CI: seconds on a CPU; checks the chain, learns little
    "tiny": dict(widths=(32, 64), global_width=128, head_widths=(64,), embed_dim=8, train_points=128,
                 batch_size=16, max_steps=60, epochs=1000, lr=3e-3),
    # this 2-core machine: ~5 min for one MIMO network on ~2000 segments (see docs/pose.md for the measurements)
    "small": dict(widths=(64, 128), global_width=256, head_widths=(128, 64), embed_dim=16, train_points=256,
                  batch_size=32, max_steps=3000, epochs=1000, lr=3e-3),
    # a GPU: wider, more points, longer
    "paper": dict(widths=(64, 128, 256), global_width=1024, head_widths=(256, 128), embed_dim=32,
                  train_points=1024, batch_size=32, max_steps=30000, epochs=10000, lr=1e-3, device="auto"),
}


def regressor_preset(name: str, **overrides: Any) -> RegressorConfig:
    """A RegressorConfig from a named preset (tiny, small, paper) with overrides (scheme, num_keypoints, scale_mm, ...)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown regressor preset {name!r}; expected one of {', '.join(PRESETS)}")
    return RegressorConfig(**{**PRESETS[name], **overrides})


def dataset_scale(models_info: Mapping[int, Any], obj_ids: Sequence[int] | None = None) -> float:
    """The dataset-level normalisation constant (mm): the largest model half-extent max(size_xyz) / 2."""
    ids = list(models_info) if obj_ids is None else [int(o) for o in obj_ids]
    return float(max(np.max(np.asarray(models_info[o].size_xyz, float)) for o in ids) / 2.0)


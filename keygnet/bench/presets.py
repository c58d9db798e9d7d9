"""Benchmark presets: data sizes, keypoint sets, KeyGNet / optimiser / regressor budgets, oracle noise, targets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from ..errors import ConfigError
from ..pose.schemes import SCHEMES as REGISTRY
from ..pose.schemes import get_scheme
from .data import DataConfig

#: the schemes a preset runs by default: every scheme registered when the benchmark is imported (keygnet.pose.schemes;
#: each says its anchor's keypoint count and heuristic, `Scheme.num_keypoints` / `Scheme.heuristic`)
SCHEMES: tuple[str, ...] = tuple(REGISTRY)
#: keypoint-set kinds: the anchor's heuristic, KeyGNet per object, KeyGNet's single shared set, direct optimisation
SET_KINDS: tuple[str, ...] = ("heuristic", "keygnet", "keygnet-shared", "optimize")
MODES: tuple[str, ...] = ("siso", "mimo")


@dataclass(frozen=True)
class BenchPreset:
    """Everything one benchmark run does (sizes and budgets); see docs/bench.md."""

    name: str
    data: DataConfig
    schemes: tuple[str, ...] = SCHEMES
    oracle_sets: tuple[str, ...] = SET_KINDS  # keypoint sets scored with oracle votes
    net_sets: tuple[str, ...] = ("heuristic", "keygnet")  # keypoint sets with trained vote networks
    modes: tuple[str, ...] = MODES
    # KeyGNet (keygnet.train): TrainConfig fields over the training preset `keygnet_base` (cpu | paper); trained on
    # at most `keygnet_segments` segments per object
    keygnet_base: str = "cpu"
    keygnet: dict[str, Any] = field(default_factory=dict)
    keygnet_model: dict[str, Any] = field(default_factory=dict)  # DGCNNConfig overrides
    keygnet_segments: int = 60
    # direct optimisation (keygnet.optimize.OptimizeConfig fields)
    optimize: dict[str, Any] = field(default_factory=dict)
    # vote regressor (keygnet.pose.regressor.RegressorConfig fields); `epochs` passes over each network's own data
    regressor: dict[str, Any] = field(default_factory=dict)
    val_fraction: float = 0.1
    # oracle votes (keygnet.pose.oracle.OracleConfig)
    oracle_noise_mm: float = 2.0
    oracle_noise_per_100mm: float = 3.0
    oracle_shared: float = 0.5
    oracle_outliers: float = 0.1
    # validation vote error (mm; degrees for vector) whose training time is reported
    target_error: dict[str, float] = field(default_factory=lambda: {"radial": 22.0, "offset": 50.0, "vector": 45.0})
    model_points: int = 2000  # eval-model vertices used by the radial mirror tie-break
    real_lmo: bool = True  # also score on the real LM-O frame shipped in the package (an error where it is missing)
    eval_errors: tuple[str, ...] = ("vsd", "mssd", "mspd")
    device: str = "cpu"
    num_threads: int = 0  # torch threads for the whole run (0: leave torch's default); runtime only, like device

    def target_error_of(self, scheme: str) -> float:
        """The validation vote error whose training time is reported: the preset's, else the scheme's own."""
        return float(self.target_error.get(scheme, get_scheme(scheme).target_error))

    def with_overrides(self, **kw: Any) -> BenchPreset:
        """A copy with some fields replaced (schemes, device, seed via data)."""
        return replace(self, **kw)

    def to_json(self) -> dict[str, Any]:
        """JSON-able settings (recorded in DIR/preset.json and checked on resume)."""
        d = asdict(self)
        d["data"] = self.data.to_json()
        return d


_REG_CPU = dict(frame="pca", target_norm="scale", train_points=256, batch_size=32, lr=3e-3, precision="bfloat16",
                epochs=20)

PRESETS: dict[str, BenchPreset] = {
    # CI: the whole chain in well under 3 minutes on 2 cores; learns next to nothing
    "tiny": BenchPreset(
        name="tiny",
        data=DataConfig(scenes=2, images=4, objects=("1", "5", "6"), points=256, min_objects=2, max_objects=3,
                        test_scenes=2, test_images=4),
        keygnet=dict(epochs=1, batch_size=8, points=128, val_fraction=0.2),
        keygnet_model=dict(k=8, widths=(16, 16, 32, 32), emb_dims=64, mlp=(64, 32)),
        keygnet_segments=8,
        optimize=dict(steps=10, random_starts=1, max_segments=8, points=64, fps_samples=5000),
        regressor=dict(widths=(32, 64), global_width=64, head_widths=(32,), embed_dim=8, train_points=64,
                       batch_size=8, epochs=2, lr=3e-3, frame="pca", target_norm="scale", normal_k=8),
        val_fraction=0.2, model_points=300, eval_errors=("mssd", "mspd")),
    # this 2-core machine: ~40-60 minutes, all 8 LM-O objects
    "small": BenchPreset(
        name="small",
        data=DataConfig(scenes=20, images=25, points=512, min_objects=4, max_objects=6, test_scenes=4, test_images=15),
        keygnet=dict(epochs=4, batch_size=16, points=256),
        keygnet_segments=48,
        optimize=dict(steps=150, inits=("fps", "bbox"), random_starts=0, max_segments=48, points=128),
        regressor=dict(_REG_CPU, epochs=16),
        num_threads=1),  # on 2 cores shared with other jobs one torch thread is ~4x faster per step than two
    # the paper's sizes, for a GPU (not run on this machine)
    "paper": BenchPreset(
        name="paper",
        data=DataConfig(scenes=50, images=100, points=1024, min_objects=4, max_objects=8, test_scenes=10,
                        test_images=50),
        keygnet_base="paper", keygnet=dict(epochs=150, batch_size=32, points=1024),
        keygnet_segments=100_000,
        optimize=dict(steps=300),
        regressor=dict(widths=(64, 128, 256), global_width=1024, head_widths=(256, 128), embed_dim=32,
                       train_points=1024, batch_size=32, epochs=100, lr=1e-3, frame="pca", target_norm="scale"),
        device="auto"),
}


def get_preset(name: str, seed: int | None = None, schemes: tuple[str, ...] | None = None,
               device: str | None = None) -> BenchPreset:
    """A named preset (tiny, small, paper) with the seed (of the data and every random choice), schemes, device."""
    if name not in PRESETS:
        raise ConfigError(f"unknown benchmark preset {name!r}; expected one of {', '.join(PRESETS)}")
    p = PRESETS[name]
    if seed is not None:
        p = replace(p, data=replace(p.data, seed=int(seed)))
    if schemes:
        bad = [s for s in schemes if s not in REGISTRY]
        if bad:
            raise ConfigError(f"unknown schemes {bad}; expected some of {', '.join(REGISTRY)}")
        p = replace(p, schemes=tuple(s for s in REGISTRY if s in schemes))
    if device is not None:
        p = replace(p, device=device)
    return p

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
#: keypoint-set kinds: the anchor's heuristic, KeyGNet per object, KeyGNet's single shared set, KeyGNet with the
#: tighter bound (`keygnet_tight` overrides, bound_radius 0.6), direct optimisation, and the subset of a keypoint
#: bank chosen by validation pose error (keygnet.bench.selected; it trains a bank network, so no preset scores it
#: unless it names it)
SET_KINDS: tuple[str, ...] = ("heuristic", "keygnet", "keygnet-shared", "keygnet-tight", "optimize", "selected")
#: the kinds the oracle scores by default (every kind but the selected one)
ORACLE_KINDS: tuple[str, ...] = SET_KINDS[:5]
MODES: tuple[str, ...] = ("siso", "mimo")


@dataclass(frozen=True)
class BenchPreset:
    """Everything one benchmark run does (sizes and budgets); see docs/bench.md."""

    name: str
    data: DataConfig
    schemes: tuple[str, ...] = SCHEMES
    oracle_sets: tuple[str, ...] = ORACLE_KINDS  # keypoint sets scored with oracle votes
    net_sets: tuple[str, ...] = ("heuristic", "keygnet")  # keypoint sets with trained vote networks
    # training seeds of the vote networks (initialisation, batch order, augmentation); the data, the keypoint sets and
    # the oracle keep the data seed (`data.seed`). Network units run once per training seed.
    seeds: tuple[int, ...] = (0,)
    # paired design: one network per (scheme, mode, training seed) predicts the votes of every set in net_sets at once
    # (same features, same training: a paired comparison); False trains a dedicated network per set
    paired: bool = True
    # (scheme, mode) pairs whose net_sets also get dedicated networks (one per set and seed) with the regressor
    # overrides of `confirm_regressor` (a constant lr), scored in their own rows (keypoints "<set>/dedicated",
    # design "confirm"): they confirm the paired contrast and measure the time to a fixed validation error with a
    # schedule that does not depend on the total step count
    confirm: tuple[tuple[str, str], ...] = ()
    confirm_sets: tuple[str, ...] = ("heuristic", "keygnet")  # the sets that get the confirming networks
    confirm_regressor: dict[str, Any] = field(default_factory=lambda: {"lr_schedule": "constant", "lr": 1e-3})
    modes: tuple[str, ...] = MODES
    # KeyGNet (keygnet.train): TrainConfig fields over the training preset `keygnet_base` (cpu | paper); trained on
    # at most `keygnet_segments` segments per object
    keygnet_base: str = "cpu"
    keygnet: dict[str, Any] = field(default_factory=dict)
    keygnet_model: dict[str, Any] = field(default_factory=dict)  # DGCNNConfig overrides
    keygnet_segments: int = 60
    # the `keygnet-tight` set: the same KeyGNet training with these TrainConfig overrides on top
    keygnet_tight: dict[str, Any] = field(default_factory=lambda: {"bound_radius": 0.6})
    # direct optimisation (keygnet.optimize.OptimizeConfig fields)
    optimize: dict[str, Any] = field(default_factory=dict)
    # the `selected` set (keygnet.bench.selected): the bank (keygnet.keypoints.bank.BankConfig fields; its seed is
    # the data seed) and the search (keygnet.pose.selection.SelectConfig fields; num_keypoints defaults to the
    # scheme's count). One MIMO network per scheme with the preset's regressor, trained on the bank with the data
    # seed, votes the bank on the validation segments; the subset per object is chosen there.
    bank: dict[str, Any] = field(default_factory=dict)
    select: dict[str, Any] = field(default_factory=dict)
    # kinds whose sets (of the scheme's size) join the bank as families "set:<kind>" and compete with the search as
    # its baselines (keygnet.pose.selection: swap starts; with select["holdout"], kept unless the search beats them on
    # the held-out validation segments)
    select_baselines: tuple[str, ...] = ()
    # vote regressor (keygnet.pose.regressor.RegressorConfig fields); `epochs` passes over each network's own data
    regressor: dict[str, Any] = field(default_factory=dict)
    # a refiner network per vote network (keygnet.pose.iterative): RegressorConfig overrides over `regressor` (frame
    # "pose" implied), trained like it; the units' poses are its `refiner_iterations` passes from the first network's
    # poses (the rows keep the first network's ADD(S) as add_s_stage1). None: no refiner.
    refiner: dict[str, Any] | None = None
    refiner_iterations: int = 2
    # per-scheme pass counts over `refiner_iterations` (radial voting costs ~8x offset's per pass on this CPU)
    refiner_iterations_by_scheme: dict[str, int] = field(default_factory=dict)
    refiner_flips: bool = False  # the first refiner pass also tries the 3 flips about the model axes (best fit kept)
    # also score every network unit's poses after point-to-plane ICP on the segment's depth (rows "<set>+icp"): ICP
    # compresses the differences between keypoint sets, so it is reported apart
    icp: bool = False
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

    def __post_init__(self) -> None:
        from ..validation import check_number

        for name in ("oracle_sets", "net_sets", "confirm_sets"):
            bad = [k for k in getattr(self, name) if k not in SET_KINDS]
            if bad:
                raise ConfigError(f"BenchPreset.{name}: unknown keypoint-set kinds {bad}; expected some of "
                                  f"{', '.join(SET_KINDS)}")
        bad = [k for k in self.select_baselines if k not in SET_KINDS or k == "selected"]
        if bad or len(set(self.select_baselines)) != len(self.select_baselines):
            raise ConfigError(f"BenchPreset.select_baselines: distinct kinds of {', '.join(SET_KINDS[:-1])}; got "
                              f"{list(self.select_baselines)!r}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"BenchPreset.seeds must be distinct training seeds, at least one; got {self.seeds!r}")
        for s in self.seeds:
            check_number("BenchPreset", "seeds", s, 0, integer=True)
        check_number("BenchPreset", "refiner_iterations", self.refiner_iterations, 1, integer=True)
        for scheme, n in self.refiner_iterations_by_scheme.items():
            if scheme not in REGISTRY:
                raise ConfigError(f"BenchPreset.refiner_iterations_by_scheme: unknown scheme {scheme!r}; expected "
                                  f"some of {', '.join(REGISTRY)}")
            check_number("BenchPreset", f"refiner_iterations_by_scheme[{scheme}]", n, 1, integer=True)
        from ..keypoints.bank import BankConfig
        from ..pose.selection import SelectConfig

        for name, cls in (("bank", BankConfig), ("select", SelectConfig)):
            given = getattr(self, name)
            if not isinstance(given, dict) or "seed" in given:
                raise ConfigError(f"BenchPreset.{name}: a dict of {cls.__name__} fields other than seed (the data "
                                  f"seed is used); got {given!r}")
            try:
                cls(**given)
            except (TypeError, ConfigError) as e:
                raise ConfigError(f"BenchPreset.{name}: {e}") from None
        for pair in self.confirm:
            if len(pair) != 2 or pair[1] not in MODES:
                raise ConfigError(f"BenchPreset.confirm: (scheme, mode) pairs with mode in {MODES}; got {pair!r}")
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "confirm", tuple((str(a), str(b)) for a, b in self.confirm))
        object.__setattr__(self, "select_baselines", tuple(str(k) for k in self.select_baselines))

    def refiner_iterations_of(self, scheme: str) -> int:
        """The refiner passes of a scheme's units: its entry in `refiner_iterations_by_scheme`, else
        `refiner_iterations`."""
        return int(self.refiner_iterations_by_scheme.get(scheme, self.refiner_iterations))

    def target_error_of(self, scheme: str) -> float:
        """The validation vote error whose training time is reported: the preset's, else the scheme's own."""
        return float(self.target_error.get(scheme, get_scheme(scheme).target_error))

    @property
    def used_kinds(self) -> tuple[str, ...]:
        """The keypoint-set kinds the run makes (SET_KINDS order): the oracle's, the networks', and the confirming
        networks' when the preset confirms anything."""
        used = {*self.oracle_sets, *self.net_sets, *(self.confirm_sets if self.confirm else ())}
        if "selected" in used:  # the selection's baselines are made before it
            used |= set(self.select_baselines)
        return tuple(k for k in SET_KINDS if k in used)

    def regressor_config(self, scheme: str, mode: str, k: int, scale: float, seed: int,
                         overrides: dict[str, Any] | None = None):
        """The RegressorConfig of one of the run's vote networks: the preset's regressor (+ overrides), its scheme,
        mode, keypoint count (centre included), scale (mm) and training seed."""
        from ..pose.regressor import RegressorConfig

        return RegressorConfig(**{**self.regressor, **(overrides or {}), "scheme": scheme, "mode": mode,
                                  "num_keypoints": int(k), "scale_mm": float(scale), "seed": int(seed),
                                  "device": self.device})

    def with_overrides(self, **kw: Any) -> BenchPreset:
        """A copy with some fields replaced (schemes, device, seed via data)."""
        return replace(self, **kw)

    def to_json(self) -> dict[str, Any]:
        """JSON-able settings (recorded in DIR/preset.json and checked on resume)."""
        d = asdict(self)
        d["data"] = self.data.to_json()
        return d


_REG_CPU = dict(frame="pca", target_norm="scale", train_points=256, batch_size=32, lr=3e-3, precision="float32",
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
        val_fraction=0.2, model_points=300, eval_errors=("mssd", "mspd"),
        refiner=dict(epochs=2), refiner_iterations=1, icp=True, seeds=(0, 1), confirm=(("offset", "mimo"),)),
    # this 2-core machine: all 8 LM-O objects, one training seed, < 90 minutes
    "small": BenchPreset(
        name="small",
        # test scenes through the depth-sensor model, with 2 distractor shapes per image (train stays clean)
        data=DataConfig(scenes=20, images=25, points=512, min_objects=4, max_objects=6, test_scenes=4, test_images=15,
                        test_sensor=True, test_distractors=2),
        net_sets=("heuristic", "keygnet", "keygnet-tight", "optimize"),
        # 12 epochs: the cpu preset's alpha/beta swap at epoch 8 is reached (4 epochs after it)
        keygnet=dict(epochs=12, batch_size=16, points=256),
        keygnet_segments=48,
        optimize=dict(steps=150, inits=("fps", "bbox"), random_starts=0, max_segments=48, points=128),
        regressor=dict(_REG_CPU, epochs=16),
        # a refiner of the same budget, trained on GT rotations perturbed by |N(0, 45 deg)|, 4 passes
        # (docs/pose.md "Competence": 47.2 -> 53.9 % ADD(S) for offset MIMO; 20 deg and 2 passes: 50.4 %)
        # radial: 1 pass (its voting is ~180 ms per segment here against ~25 ms for offset and vector)
        refiner=dict(epochs=16, pose_noise_deg=45.0), refiner_iterations=4, refiner_iterations_by_scheme={"radial": 1},
        icp=True, confirm=(("offset", "mimo"),),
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
        net_sets=("heuristic", "keygnet", "keygnet-tight", "optimize"),
        refiner=dict(epochs=100, pose_noise_deg=45.0), refiner_iterations=4, icp=True,
        seeds=(0, 1, 2), confirm=(("radial", "mimo"), ("offset", "mimo"), ("vector", "mimo")),
        device="auto"),
}


# the verdict: `small` over three training seeds, the paired contrast confirmed by dedicated networks for offset and
# radial in MIMO
PRESETS["verdict"] = replace(PRESETS["small"], name="verdict", seeds=(0, 1, 2),
                             confirm=(("offset", "mimo"), ("radial", "mimo")))


# keypoints chosen for the pose (keygnet.bench.selected): the bank's selected subset against the heuristic and KeyGNet,
# each with its own networks (no paired network), SISO and MIMO, three training seeds; the rest as in `small`
PRESETS["select"] = replace(PRESETS["small"], name="select", net_sets=("heuristic", "keygnet", "selected"),
                            oracle_sets=("heuristic", "keygnet", "selected"), paired=False, seeds=(0, 1, 2),
                            confirm=())
# the same with the heuristic and KeyGNet sets in the bank as baselines and 30 % of each object's validation segments
# held out: the search's subset is kept only where it beats both there (keygnet.pose.selection)
PRESETS["select-guarded"] = replace(PRESETS["select"], name="select-guarded", select={"holdout": 0.3},
                                    select_baselines=("heuristic", "keygnet"))


def get_preset(name: str, seed: int | None = None, schemes: tuple[str, ...] | None = None,
               device: str | None = None, train_seeds: tuple[int, ...] | None = None) -> BenchPreset:
    """A named preset (tiny, small, verdict, select, paper) with the data seed (of the data, the keypoint sets and the
    oracle), schemes, device and the networks' training seeds."""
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
    if train_seeds is not None:
        p = replace(p, seeds=tuple(int(s) for s in train_seeds))
    return p

"""The benchmark's data: a synthetic BOP dataset of the 8 real LM-O models and its segment caches (reused)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

from ..bop.sensor import SensorConfig
from ..bop.synth import SynthConfig, default_lmo_root, generate_dataset
from ..errors import ConfigError
from ..segments import SegmentConfig, SegmentSet, cached_segments


def _sensor_config(value: bool | SensorConfig) -> SensorConfig | None:
    """A split's sensor flag as a model: a SensorConfig as given, True the default one, False none."""
    if isinstance(value, SensorConfig):
        return value
    return SensorConfig() if value else None


@dataclass(frozen=True)
class DataConfig:
    """Sizes of the benchmark's synthetic dataset and segments."""

    scenes: int = 4  # per split
    images: int = 25  # per scene
    seed: int = 0
    points: int = 512  # per segment
    min_visible: int = 200
    min_objects: int = 4
    max_objects: int = 6
    depth_noise: float = 0.0  # mm
    objects: tuple[str, ...] = ("lmo",)
    test_scenes: int | None = None  # None: `scenes`; else the test split is generated apart (OUT/dataset_test)
    test_images: int | None = None  # None: `images`
    # the test split only (then generated apart, OUT/dataset_test): a depth-sensor model (True: the default
    # keygnet.bop.sensor.SensorConfig, or a SensorConfig) and distractor shapes per image; training stays clean
    test_sensor: bool | SensorConfig = False
    test_distractors: int = 0
    # the same for the training split (every preset keeps it exact; experiments/train_noise.py measures the other)
    train_sensor: bool | SensorConfig = False
    train_distractors: int = 0

    def __post_init__(self) -> None:
        from ..validation import check_number

        for name in ("test_sensor", "train_sensor"):
            v = getattr(self, name)
            if not isinstance(v, (bool, SensorConfig)):
                raise ConfigError(f"DataConfig.{name} = {v!r}: must be True, False or a SensorConfig")
        check_number("DataConfig", "test_distractors", self.test_distractors, 0, 50, integer=True)
        check_number("DataConfig", "train_distractors", self.train_distractors, 0, 50, integer=True)

    @property
    def test_sensor_config(self) -> SensorConfig | None:
        """The test split's sensor model (None: exact depth)."""
        return _sensor_config(self.test_sensor)

    @property
    def train_sensor_config(self) -> SensorConfig | None:
        """The training split's sensor model (None: exact depth)."""
        return _sensor_config(self.train_sensor)

    def to_json(self) -> dict:
        """JSON-able fields; the sensors and distractors only when set (older records still match)."""
        d = asdict(self)
        for name in ("test_sensor", "train_sensor"):
            if getattr(self, name) is False:
                d.pop(name)
        for name in ("test_distractors", "train_distractors"):
            if getattr(self, name) == 0:
                d.pop(name)
        return d


@dataclass
class BenchData:
    """The dataset root and the train/test segments of the benchmark."""

    root: Path
    train: SegmentSet
    test: SegmentSet
    test_root: Path | None = None  # the dataset holding the test split (None: root)

    @property
    def test_dataset_root(self) -> Path:
        """Where the test split lives."""
        return self.test_root or self.root


def prepare_data(out: str | Path, config: DataConfig, workers: int = 1, progress: bool = True) -> BenchData:
    """Generate (or reuse) OUT/dataset (and OUT/dataset_test when the test split has its own sizes) and
    OUT/segments_{train_pbr,test}.npz; both steps resume when interrupted."""
    out = Path(out)
    if "lmo" in config.objects and default_lmo_root() is None:
        raise ConfigError("the benchmark renders the real LM-O models, which are not in this install "
                          "(keygnet/data/lmo-sample is missing): set KEYGNET_LMO_SAMPLE to an lmo-sample folder "
                          "(models/, models_eval/) or use objects=('shapes',)")
    root = out / "dataset"
    common = dict(seed=config.seed, objects=config.objects, min_objects=config.min_objects,
                  max_objects=config.max_objects, depth_noise=config.depth_noise)
    separate = (config.test_scenes is not None or config.test_images is not None or bool(config.test_sensor)
                or config.test_distractors > 0 or bool(config.train_sensor) or config.train_distractors > 0)
    if separate:
        test_root = out / "dataset_test"
        sensor, tsensor = config.test_sensor_config, config.train_sensor_config
        # under a sensor model the split takes the sensor's own noise, not depth_noise
        test_common = {**common, "depth_noise": 0.0} if sensor is not None else common
        train_common = {**common, "depth_noise": 0.0} if tsensor is not None else common
        generate_dataset(root, SynthConfig(scenes=config.scenes, images=config.images, splits=("train_pbr",),
                                           sensor=tsensor, distractors=config.train_distractors, **train_common),
                         workers=workers, progress=progress)
        generate_dataset(test_root, SynthConfig(scenes=config.test_scenes or config.scenes,
                                                images=config.test_images or config.images, splits=("test",),
                                                sensor=sensor, distractors=config.test_distractors,
                                                **test_common),
                         workers=workers, progress=progress)
    else:
        test_root = root
        generate_dataset(root, SynthConfig(scenes=config.scenes, images=config.images, splits=("train_pbr", "test"),
                                           **common), workers=workers, progress=progress)
    seg_cfg = SegmentConfig(num_points=config.points, min_visible=config.min_visible, seed=config.seed)
    segs = {split: cached_segments(sroot, split, seg_cfg, out / f"segments_{split}.npz", workers, progress)
            for split, sroot in (("train_pbr", root), ("test", test_root))}
    return BenchData(root, segs["train_pbr"], segs["test"], test_root if separate else None)


class SplitData(NamedTuple):
    """A run's data as its networks use it.

    data: the BenchData (dataset roots, train and test segments)
    dataset: a BopDataset over data.root (models, models_info)
    obj_ids: the objects of the training segments, sorted
    train, val: the training segments split for the regressors (val_fraction, the data seed)
    scale: the regressors' input scale for these objects, mm (keygnet.pose.regressor.dataset_scale)
    """

    data: BenchData
    dataset: Any
    obj_ids: list[int]
    train: SegmentSet
    val: SegmentSet
    scale: float


def split_data(out: str | Path, config: DataConfig, val_fraction: float, workers: int = 1,
               progress: bool = True) -> SplitData:
    """prepare_data, then the regressors' train / validation split: what the runner and the selection share."""
    from ..bop.dataset import BopDataset
    from ..pose.regressor import dataset_scale

    data = prepare_data(out, config, workers=workers, progress=progress)
    ds = BopDataset(data.root)
    obj_ids = sorted(int(o) for o in data.train.object_ids)
    trn, val = data.train.split(val_fraction, config.seed)
    return SplitData(data, ds, obj_ids, trn, val, float(dataset_scale(ds.models_info, obj_ids)))

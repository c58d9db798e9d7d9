"""The benchmark's data: a synthetic BOP dataset of the 8 real LM-O models and its segment caches (reused)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from ..bop.synth import SynthConfig, default_lmo_root, generate_dataset
from ..errors import ConfigError
from ..segments import SegmentConfig, SegmentSet, extract_segments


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


@dataclass
class BenchData:
    """The dataset root and the train/test segments of the benchmark."""

    root: Path
    train: SegmentSet
    test: SegmentSet


def prepare_data(out: str | Path, config: DataConfig, workers: int = 1, progress: bool = True) -> BenchData:
    """Generate (or reuse) OUT/dataset and OUT/segments_{train_pbr,test}.npz; both steps resume when interrupted."""
    out = Path(out)
    if "lmo" in config.objects and default_lmo_root() is None:
        raise ConfigError("the benchmark renders the real LM-O models: set KEYGNET_LMO_SAMPLE to the lmo-sample "
                          "folder (models/, models_eval/) or use objects=('shapes',)")
    root = out / "dataset"
    synth = SynthConfig(scenes=config.scenes, images=config.images, seed=config.seed, objects=config.objects,
                        splits=("train_pbr", "test"), min_objects=config.min_objects, max_objects=config.max_objects,
                        depth_noise=config.depth_noise)
    generate_dataset(root, synth, workers=workers, progress=progress)
    seg_cfg = SegmentConfig(num_points=config.points, min_visible=config.min_visible, seed=config.seed)
    segs = {}
    for split in ("train_pbr", "test"):
        path = out / f"segments_{split}.npz"
        if path.is_file():
            seg = SegmentSet.load(path)
            if seg.meta.get("config") == asdict(seg_cfg) and seg.meta.get("dataset") == str(root.resolve()):
                segs[split] = seg
                continue
        segs[split] = extract_segments(root, split, seg_cfg, out=path, workers=workers, progress=progress)
    return BenchData(root, segs["train_pbr"], segs["test"])


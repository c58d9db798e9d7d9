"""The downstream benchmark: keypoint-voting pose estimation with heuristic vs learned keypoints.

`run_bench(out, get_preset("small"))` runs (or resumes) everything; see docs/bench.md.
"""

from .data import BenchData, DataConfig, prepare_data
from .presets import PRESETS, BenchPreset, get_preset
from .runner import BenchResult, run_bench

__all__ = ["BenchData", "DataConfig", "prepare_data", "PRESETS", "BenchPreset", "get_preset", "BenchResult",
           "run_bench"]

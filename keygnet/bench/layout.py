"""The layout of a benchmark run folder, defined once: the runner writes these paths, the selection and the cost
table read them back.

    DIR/keypoints/<scheme>_<set>.json                 every compared keypoint set (keygnet.bench.keypoints, .selected)
    DIR/keygnet/<scheme>[-tight]/                     the KeyGNet training runs behind the learned sets
    DIR/nets/synth__<scheme>__<label>__<mode>__<design>__t<seed>[__refiner]/   a unit group's network (label: the
                                                      set's name, or "paired" for the network of every set at once)
    DIR/nets/bank__<scheme>__mimo__t<seed>/           the keypoint bank's network (keygnet.bench.selected)
    DIR/units/<unit>.json, <unit>__icp.json           one unit's rows, its ICP-refined rows
    DIR/estimates/<unit>.csv, <unit>__icp.csv         its pose estimates in the BOP19 CSV format

A unit's name is <test>__<scheme>__<set>__<mode>, with __<design>__t<seed> for the network modes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


def unit_name(test: str, scheme: str, kp: str, mode: str) -> str:
    """File-safe unit id, e.g. synth__offset__fps__mimo."""
    return f"{test}__{scheme}__{kp}__{mode}"


@dataclass(frozen=True)
class RunLayout:
    """The paths of one benchmark run folder `root` (nothing is created here but by `make_dirs`)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def keypoints(self) -> Path:
        return self.root / "keypoints"

    @property
    def nets(self) -> Path:
        return self.root / "nets"

    @property
    def units(self) -> Path:
        return self.root / "units"

    @property
    def estimates(self) -> Path:
        return self.root / "estimates"

    def make_dirs(self) -> None:
        """Create the folders the units write into."""
        for d in (self.units, self.estimates, self.nets):
            d.mkdir(parents=True, exist_ok=True)

    def keypoint_file(self, scheme: str, set_name: str) -> Path:
        """DIR/keypoints/<scheme>_<set>.json."""
        return self.keypoints / f"{scheme}_{set_name}.json"

    def keygnet_run(self, scheme: str, tight: bool = False) -> Path:
        """The KeyGNet run of a scheme (tight: the bound-0.6 one): DIR/keygnet/<scheme>[-tight]."""
        return self.root / "keygnet" / (f"{scheme}-tight" if tight else scheme)

    def network_dir(self, scheme: str, label: str, mode: str, design: str, seed: int | None) -> Path:
        """A unit group's network: DIR/nets/synth__<scheme>__<label>__<mode>__<design>__t<seed>."""
        return self.nets / f"synth__{scheme}__{label}__{mode}__{design}__t{seed}"

    @staticmethod
    def refiner_dir(network_dir: Path) -> Path:
        """The refiner beside a network: <network>__refiner."""
        return network_dir.with_name(network_dir.name + "__refiner")

    def bank_dir(self, scheme: str, seed: int) -> Path:
        """The bank network of a scheme: DIR/nets/bank__<scheme>__mimo__t<seed>."""
        return self.nets / f"bank__{scheme}__mimo__t{seed}"

    def unit_file(self, name: str, icp: bool = False) -> Path:
        """DIR/units/<unit>.json (icp: <unit>__icp.json)."""
        return self.units / f"{name}{'__icp' if icp else ''}.json"

    def estimate_file(self, name: str, icp: bool = False) -> Path:
        """DIR/estimates/<unit>.csv (icp: <unit>__icp.csv)."""
        return self.estimates / f"{name}{'__icp' if icp else ''}.csv"

    def set_histories(self, scheme: str, set_name: str) -> list[Path]:
        """The training histories of a set's own networks and refiners (every mode, design and seed)."""
        return sorted(self.nets.glob(f"synth__{scheme}__{set_name}__*/history.json"))

    def set_units(self, scheme: str, set_name: str) -> list[Path]:
        """A set's network units, without their ICP twins (every test, mode, design and seed)."""
        return sorted(p for p in self.units.glob(f"*__{scheme}__{set_name}__*.json")
                      if not p.name.endswith("__icp.json") and "__oracle" not in p.name)

"""A bank of candidate keypoints per object, from which subsets are chosen by what they do to the pose.

The candidates span the placements the heuristics and the learned sets use, at several distances from the object:
`fps` points on the model surface (PVNet's FPS), `shell_<r>` points on spheres of r object diameters about the box
centre (a Fibonacci lattice turned by a seeded rotation per object, so that shells do not align with one another
or with the box), and `box_x<s>` the box corners scaled by s about the centre (s = 2: RCVPose-like far corners).
Named extra sets (FPS-8, the RCVPose corners, KeyGNet's, ...) can be appended, so that a vote network trained on
the bank votes for them too. Every object gets the same number of candidates in the same family order, so one MIMO
network predicts all of them; `KeypointBank.families[j]` names candidate j's family.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from ..errors import ConfigError


@dataclass(frozen=True)
class BankConfig:
    """How many candidates of each family: fps surface points, `per_shell` points on each shell (radii in object
    diameters about the box centre), the 8 box corners at each scale; `samples` surface samples for FPS; seed."""

    fps: int = 16
    shells: tuple[float, ...] = (0.25, 0.5, 1.0, 1.5)
    per_shell: int = 8
    box_scales: tuple[float, ...] = (1.0, 2.0)
    samples: int = 20_000
    seed: int = 0

    def __post_init__(self) -> None:
        from ..validation import check_number

        check_number("BankConfig", "fps", self.fps, 0, 4096, integer=True)
        check_number("BankConfig", "per_shell", self.per_shell, 0, 4096, integer=True)
        check_number("BankConfig", "samples", self.samples, max(1, self.fps), integer=True)
        check_number("BankConfig", "seed", self.seed, 0, integer=True)
        for r in self.shells:
            check_number("BankConfig", "shells", r, 0.0, 100.0, lo_open=True)
        for s in self.box_scales:
            check_number("BankConfig", "box_scales", s, 0.0, 100.0, lo_open=True)
        object.__setattr__(self, "shells", tuple(float(r) for r in self.shells))
        object.__setattr__(self, "box_scales", tuple(float(s) for s in self.box_scales))
        if self.size == 0:
            raise ConfigError("BankConfig: the bank has no candidates (fps, per_shell x shells and box_scales are 0)")

    @property
    def size(self) -> int:
        """Candidates per object from the families (without extra sets)."""
        return self.fps + self.per_shell * len(self.shells) + 8 * len(self.box_scales)

    def to_json(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class KeypointBank(NamedTuple):
    """Candidates per object and their families.

    keypoints: {obj_id: (M, 3) mm, model frame}, the same M and family order for every object
    families: (M,) the family of each candidate ("fps", "shell_0.5", "box_x2", or an extra set's name)
    """

    keypoints: dict[int, np.ndarray]
    families: tuple[str, ...]

    def indices(self, family: str) -> np.ndarray:
        """The candidate indices of one family, ascending."""
        return np.flatnonzero(np.asarray(self.families) == family)

    def family_counts(self) -> dict[str, int]:
        """{family: its number of candidates}, in the order the families first appear."""
        return dict(Counter(self.families))


def untrained_object(network_keypoints: Mapping[int, np.ndarray], keypoints: Mapping[int, np.ndarray],
                     obj_ids: Sequence[int], exact: bool = False) -> int | None:
    """The first of obj_ids whose network keypoints {obj_id: (K, 3) mm} do not start with `keypoints` {obj_id:
    (M, 3) mm} (exact: are not exactly them, K = M), to 1e-6 mm; None when the network was trained on them all."""
    for o in obj_ids:
        have = network_keypoints.get(int(o))
        want = np.asarray(keypoints[int(o)], np.float64)
        if have is None:
            return int(o)
        have = np.asarray(have, np.float64)
        if len(have) < len(want) or (exact and len(have) != len(want)) or \
                not np.allclose(have[:len(want)], want, atol=1e-6):
            return int(o)
    return None


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (n, 3) (the Fibonacci lattice; deterministic)."""
    if n <= 0:
        return np.zeros((0, 3))
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3, 3) (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def shell_family(radius: float) -> str:
    """The family name of the shell at `radius` diameters ("shell_0.5")."""
    return f"shell_{radius:g}"


def box_family(scale: float) -> str:
    """The family name of the box corners scaled by `scale` ("box_x2")."""
    return f"box_x{scale:g}"


def bank_candidates(model: Any, info: Any, config: BankConfig, obj_id: int) -> tuple[np.ndarray, list[str]]:
    """One object's candidates (M, 3) mm and their families: model an ObjectModel, info its ModelInfo (diameter)."""
    from .heuristics import bbox_corners, fps_keypoints, model_box

    box = model_box(model, info)
    c = np.asarray(box.center, np.float64)
    parts, fams = [], []
    if config.fps:
        parts.append(fps_keypoints(model, config.fps, config.samples, config.seed, c))
        fams += ["fps"] * config.fps
    if config.per_shell and config.shells:
        diameter = float(info.diameter) if info is not None else float(np.linalg.norm(box.size))
        rot = _rotation(np.random.default_rng([config.seed, int(obj_id), 7919]))
        dirs = fibonacci_sphere(config.per_shell) @ rot.T
        for k, r in enumerate(config.shells):
            # each shell turned once more about the first, so that directions differ between shells
            turn = _rotation(np.random.default_rng([config.seed, int(obj_id), 7919, k + 1]))
            parts.append(c + r * diameter * (dirs @ turn.T))
            fams += [shell_family(r)] * config.per_shell
    for s in config.box_scales:
        parts.append(bbox_corners(box, s, "center"))
        fams += [box_family(s)] * 8
    return np.concatenate(parts, 0), fams


def build_bank(ds: Any, obj_ids: Sequence[int], config: BankConfig = BankConfig(),
               extra: Mapping[str, Mapping[int, np.ndarray]] | None = None) -> KeypointBank:
    """The bank of every object of a BopDataset: the families of `config`, then each extra set (name -> {obj_id:
    (K, 3) mm}, the same K for every object, every object present) appended in the given order."""
    extra = dict(extra or {})
    own = {"fps", *map(shell_family, config.shells), *map(box_family, config.box_scales)}
    for name, sets in extra.items():
        if name in own:
            raise ConfigError(f"build_bank: extra set {name!r} has the name of a bank family; name it apart")
        missing = [o for o in obj_ids if int(o) not in {int(k) for k in sets}]
        if missing:
            raise ConfigError(f"build_bank: extra set {name!r} has no keypoints for objects {missing}")
        ks = {np.asarray(sets[int(o)]).reshape(-1, 3).shape[0] for o in obj_ids}
        if len(ks) != 1:
            raise ConfigError(f"build_bank: extra set {name!r} has different keypoint counts per object {sorted(ks)}")
    kps: dict[int, np.ndarray] = {}
    families: tuple[str, ...] | None = None
    for o in sorted(int(x) for x in obj_ids):
        pts, fams = bank_candidates(ds.model(o), ds.models_info.get(o), config, o)
        for name, sets in extra.items():
            e = np.asarray(sets[o], np.float64).reshape(-1, 3)
            pts = np.concatenate([pts, e], 0)
            fams = fams + [name] * len(e)
        kps[o] = pts
        families = tuple(fams) if families is None else families
    return KeypointBank(kps, families or ())


def bank_keypoint_set(bank: KeypointBank, config: BankConfig, dataset: str | None = None,
                      extra_names: Sequence[str] = ()) -> Any:
    """The bank as a keypoint file (KeypointSet, method "bank"; params hold the families and the config)."""
    from .io import KeypointSet

    return KeypointSet(dict(bank.keypoints), "bank", None, config.seed, dataset,
                       {"families": list(bank.families), "bank": config.to_json(), "extra": list(extra_names)})


def bank_from_keypoint_set(kp: Any) -> KeypointBank:
    """A KeypointBank from a keypoint file written by `bank_keypoint_set` (families from its params; a plain keypoint
    file becomes a bank whose candidates all have its method as family)."""
    fams = kp.params.get("families") if isinstance(kp.params, dict) else None
    m = kp.num_keypoints
    if m < 1:
        raise ConfigError("a keypoint bank needs the same number of candidates for every object")
    if fams is None:
        fams = [str(kp.method)] * m
    if len(fams) != m:
        raise ConfigError(f"keypoint bank: {len(fams)} families for {m} candidates")
    return KeypointBank({int(o): np.asarray(v, np.float64) for o, v in kp.keypoints.items()}, tuple(map(str, fams)))


__all__ = ["BankConfig", "KeypointBank", "bank_candidates", "bank_from_keypoint_set", "bank_keypoint_set",
           "box_family", "build_bank", "fibonacci_sphere", "shell_family"]

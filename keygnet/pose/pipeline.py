"""Segments -> votes (a regressor or the oracle) -> voted keypoints -> poses, keypoint errors and a BOP results CSV.

Segmentation is taken as given: each segment is the visible surface of one GT instance (from the visible
mask and the depth), in the camera frame. A segment cache stores its points in the object frame; the
camera-frame points (the measurement) are restored with the GT pose, and nothing else of the GT reaches the
estimator (the oracle vote source reads the GT on purpose).

Pose from the voted keypoints: Kabsch/Horn (proper rotation) on the 3D keypoints for radial and offset votes,
PnP (EPnP + Levenberg-Marquardt, or RANSAC) on the 2D keypoints for vector votes. Then the refinement of
`PipelineConfig.refine` (keygnet.pose.refine): the scheme's own (`Scheme.refine_pose`; radial: the robust least
squares of the pose on all radii, on by default, so the radial pose fit is trilateration + Kabsch + that), then,
when asked for (`RefineConfig.icp`, with the models' points and normals), point-to-plane ICP for any scheme.

Keypoint error: radial/offset, the distance (mm) between each voted keypoint and the GT-posed keypoint; vector,
the pixel distance (kp_err_px) and, in mm, the distance between the GT-posed keypoint and the voted pixel's ray
point at the GT keypoint's depth (the lateral error at the keypoint).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from ..errors import ConfigError
from ..metrics.results import PoseEstimate, write_results
from ..segments import SegmentSet
from .fitting import PnPConfig
from .refine import RefineConfig, icp_point_to_plane
from .schemes import KeypointErrors, PoseFit, Scheme, get_scheme
from .vote_targets import gt_keypoints_camera, segment_points_camera, stack_keypoints
from .vote_accumulation import VotedKeypoints, VotingConfig


class VoteSource(Protocol):
    """Anything that predicts per-point votes of one scheme: a trained regressor or the oracle."""

    scheme: str

    def predict(self, segments: SegmentSet, keypoints: Mapping[int, np.ndarray]) -> np.ndarray:
        """Votes (S, K, N) radial mm, (S, K, N, 3) offset mm, (S, K, N, 2) vector unit, camera frame."""
        ...


@dataclass(frozen=True)
class PipelineConfig:
    """How votes become poses: the scheme, its voting settings, PnP settings, the radial mirror tie-break, and the
    pose refinement (radial least squares on by default, ICP off)."""

    scheme: str = "offset"
    voting: VotingConfig = VotingConfig()
    pnp: PnPConfig = PnPConfig()
    surface_check: bool = True  # radial: break mirror ties by the segment's fit to the posed model (model points)
    refine: RefineConfig = RefineConfig()

    def __post_init__(self) -> None:
        get_scheme(self.scheme)
        if not isinstance(self.refine, RefineConfig):
            raise ConfigError(f"PipelineConfig.refine = {self.refine!r}: must be a keygnet.pose.refine.RefineConfig")


def vote_keypoints(scheme: str | Scheme, points_cam: np.ndarray, votes: np.ndarray, K: np.ndarray,
                   model_keypoints: np.ndarray, voting: VotingConfig = VotingConfig(),
                   model_points: np.ndarray | None = None) -> VotedKeypoints:
    """Vote the keypoints of one segment: points (N, 3) camera mm, votes (K, N[, D]), K (3, 3), model keypoints (K, 3)
    (`Scheme.vote`)."""
    return get_scheme(scheme).vote(points_cam, votes, K, model_keypoints, voting, model_points)


def fit_pose(scheme: str | Scheme, voted: np.ndarray, model_keypoints: np.ndarray, K: np.ndarray,
             pnp: PnPConfig = PnPConfig()) -> PoseFit:
    """Pose (R, t mm, ok) from voted keypoints (K, 3) mm or (K, 2) px and model keypoints (K, 3) mm
    (`Scheme.fit_pose`: Kabsch in 3D, PnP from pixels)."""
    return get_scheme(scheme).fit_pose(voted, model_keypoints, K, pnp)


def keypoint_errors(scheme: str | Scheme, voted: np.ndarray, gt_cam: np.ndarray, K: np.ndarray) -> KeypointErrors:
    """Per-keypoint error (K,) mm and (K,) px (NaN px for 3D schemes) of voted keypoints against GT (K, 3) camera mm."""
    return get_scheme(scheme).keypoint_errors(voted, gt_cam, K)


@dataclass
class PoseResults:
    """Poses of S segments (model -> camera, mm) with voted keypoints and their errors, and timings (s)."""

    scheme: str
    scene_ids: np.ndarray  # (S,)
    im_ids: np.ndarray
    obj_ids: np.ndarray
    gt_ids: np.ndarray
    R: np.ndarray  # (S, 3, 3)
    t: np.ndarray  # (S, 3) mm
    ok: np.ndarray  # (S,) bool: a pose was found
    score: np.ndarray  # (S,) mean voter support of the keypoints in [0, 1]
    keypoints_voted: np.ndarray  # (S, K, 3) mm or (S, K, 2) px
    keypoints_gt: np.ndarray  # (S, K, 3) mm camera frame
    kp_err_mm: np.ndarray  # (S, K)
    kp_err_px: np.ndarray  # (S, K), NaN for radial/offset
    predict_s: np.ndarray  # (S,) vote prediction time (the network's share, or the oracle's)
    vote_s: np.ndarray  # (S,) voting + fitting (+ refinement) time
    meta: dict[str, Any] = field(default_factory=dict)
    #: which refinement gave each segment's pose: "scheme" (Scheme.refine_pose, e.g. the radial least squares) and
    #: "icp", (S,) bool each (False where it was off, failed, or the segment had no pose); keypoints stay the voted
    refined: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.obj_ids))

    def image_times(self) -> np.ndarray:
        """Time (S,) s of each segment's image: the sum over the image's segments (BOP wants one time per image)."""
        total = self.predict_s + self.vote_s
        key = self.scene_ids.astype(np.int64) * 1_000_000 + self.im_ids.astype(np.int64)
        out = np.zeros(len(self))
        for k in np.unique(key):
            m = key == k
            out[m] = total[m].sum()
        return out

    def estimates(self) -> list[PoseEstimate]:
        """BOP estimates (keygnet.metrics.results.PoseEstimate) of the segments with a pose; time per image (s)."""
        times = self.image_times()
        return [PoseEstimate(int(self.scene_ids[i]), int(self.im_ids[i]), int(self.obj_ids[i]), float(self.score[i]),
                             self.R[i].copy(), self.t[i].copy(), float(times[i])) for i in range(len(self)) if self.ok[i]]

    def write_bop_csv(self, path: str | Path) -> Path:
        """Write the poses as a BOP results CSV (scene_id,im_id,obj_id,score,R,t,time) with keygnet.metrics.results."""
        return write_results(path, self.estimates())

    def summary(self) -> dict[str, float]:
        """Mean keypoint error (mm, px), fraction of segments with a pose, mean time per segment (s)."""
        return {"segments": float(len(self)), "ok": float(np.mean(self.ok)) if len(self) else float("nan"),
                "kp_err_mm": float(np.nanmean(self.kp_err_mm)) if self.kp_err_mm.size else float("nan"),
                "kp_err_px": float(np.nanmean(self.kp_err_px)) if np.isfinite(self.kp_err_px).any() else float("nan"),
                "predict_s": float(np.mean(self.predict_s)) if len(self) else float("nan"),
                "vote_s": float(np.mean(self.vote_s)) if len(self) else float("nan")}


def tiebreak_model_points(dataset: Any, obj_ids: Sequence[int], n: int = 2000, seed: int = 0
                          ) -> dict[int, np.ndarray]:
    """The model points of the radial mirror tie-break: up to n eval-model vertices (V, 3) mm per object, a seeded
    subset (generator seeded by (seed, obj_id), kept in vertex order) when the model has more; all otherwise.

    dataset: a keygnet.bop.dataset.BopDataset (its `model(obj_id, eval=True).vertices`). The CLI and the benchmark
    both take their model points here, so they vote alike.
    """
    if n < 1:
        raise ConfigError(f"model points n must be >= 1, got {n}")
    out = {}
    for o in obj_ids:
        v = np.asarray(dataset.model(int(o), eval=True).vertices, float)
        if len(v) > n:
            v = v[np.sort(np.random.default_rng([seed, int(o)]).choice(len(v), n, replace=False))]
        out[int(o)] = v
    return out


def icp_model_points(dataset: Any, obj_ids: Sequence[int], n: int = 2000, seed: int = 0) -> dict[int, np.ndarray]:
    """The models of point-to-plane ICP: n area-uniform samples of each eval mesh with their face normals, (V, 6)
    = [x, y, z mm, nx, ny, nz] model frame per object (`trimesh.sample.sample_surface`, seeded by (seed, obj_id):
    same seed, same points).

    dataset: a keygnet.bop.dataset.BopDataset (its `model(obj_id, eval=True)` vertices and faces).
    """
    import trimesh

    if n < 1:
        raise ConfigError(f"ICP model points n must be >= 1, got {n}")
    out = {}
    for o in obj_ids:
        m = dataset.model(int(o), eval=True)
        mesh = trimesh.Trimesh(np.asarray(m.vertices, float), np.asarray(m.faces), process=False)
        pts, face = trimesh.sample.sample_surface(mesh, int(n), seed=np.random.default_rng([seed, int(o)]))
        out[int(o)] = np.hstack([np.asarray(pts, float), np.asarray(mesh.face_normals, float)[face]])
    return out


def icp_refined(segments: SegmentSet, poses: PoseResults, icp_models: Mapping[int, np.ndarray],
                config: RefineConfig = RefineConfig(icp=True)) -> PoseResults:
    """A copy of `poses` (of these segments, in order) with every found pose refined by point-to-plane ICP of the
    model (icp_models {obj_id: (V, 6)}, `icp_model_points`) onto the segment; a pose ICP cannot refine stays.
    refined["icp"] marks the refined ones; vote_s gains the ICP time; the keypoint errors stay the voted ones."""
    import copy

    out = copy.copy(poses)
    out.R, out.t, out.vote_s = poses.R.copy(), poses.t.copy(), poses.vote_s.copy()
    out.refined = {k: np.asarray(v).copy() for k, v in (poses.refined or {}).items()}
    by_icp = np.zeros(len(poses), bool)
    pts = segment_points_camera(segments)
    for s in np.flatnonzero(poses.ok):
        t0 = time.perf_counter()
        m = np.asarray(icp_models[int(segments.obj_ids[s])], np.float64)
        r = icp_point_to_plane(pts[s], m[:, :3], m[:, 3:6], poses.R[s], poses.t[s], config)
        if r.ok:
            out.R[s], out.t[s], by_icp[s] = r.R, r.t, True
        out.vote_s[s] += time.perf_counter() - t0
    out.refined["icp"] = by_icp
    return out


def estimate_poses(segments: SegmentSet, keypoints: Mapping[int, np.ndarray], source: VoteSource,
                   config: PipelineConfig = PipelineConfig(), model_points: Mapping[int, np.ndarray] | None = None,
                   progress: bool = False, icp_models: Mapping[int, np.ndarray] | None = None) -> PoseResults:
    """Poses of every segment from the votes of `source` (regressor or oracle) for the model keypoints (K, 3) mm per object.

    keypoints must be the ones `source` votes for (with the centre where the anchor adds it: `scheme_keypoints`).
    model_points {obj_id: (V, 3) mm} enable the radial mirror tie-break by surface fit (config.surface_check).
    icp_models {obj_id: (V, 6) points mm + unit normals, model frame} (`icp_model_points`) are needed for every
    object when config.refine.icp. The keypoint errors are those of the voted keypoints, refined or not.
    """
    scheme = config.scheme
    sch = get_scheme(scheme)
    if getattr(source, "scheme", scheme) != scheme:
        raise ValueError(f"the vote source predicts {source.scheme!r} votes but the pipeline votes {scheme!r}")
    rc = config.refine
    if rc.icp:
        if icp_models is None:
            raise ConfigError("RefineConfig.icp = True needs icp_models (model points + normals per object)")
        lacking = sorted({int(o) for o in segments.obj_ids} - {int(o) for o in icp_models})
        if lacking:
            raise ConfigError(f"RefineConfig.icp = True: no ICP model points for objects {lacking}")
        for o, m in icp_models.items():
            if np.ndim(m) != 2 or np.shape(m)[1] != 6 or len(m) < 3:
                raise ValueError(f"icp_models[{o}] must be (V, 6) points + normals with V >= 3, got {np.shape(m)}")
    S = len(segments)
    t0 = time.perf_counter()
    votes = source.predict(segments, keypoints)
    predict_each = (time.perf_counter() - t0) / max(S, 1)
    pts = segment_points_camera(segments)
    kp_model = stack_keypoints(keypoints, segments.obj_ids)
    kp_gt = gt_keypoints_camera(segments, keypoints)
    Kn = kp_model.shape[1] if S else 0
    D = sch.voted_dim
    R = np.repeat(np.eye(3)[None], S, 0)
    t = np.zeros((S, 3))
    ok = np.zeros(S, bool)
    score = np.zeros(S)
    voted = np.full((S, Kn, D), np.nan)
    err_mm = np.full((S, Kn), np.nan)
    err_px = np.full((S, Kn), np.nan)
    vote_s = np.zeros(S)
    by_scheme = np.zeros(S, bool)
    by_icp = np.zeros(S, bool)
    from tqdm import tqdm

    for s in tqdm(range(S), desc=f"voting {scheme}", unit="seg", disable=not progress):
        t1 = time.perf_counter()
        mp = None
        if sch.uses_model_points and config.surface_check and model_points is not None:
            mp = model_points.get(int(segments.obj_ids[s]))
        vk = sch.vote(pts[s], votes[s], segments.K[s], kp_model[s], config.voting, mp)
        R[s], t[s], ok[s] = sch.fit_pose(vk.keypoints, kp_model[s], segments.K[s], config.pnp)
        if ok[s]:
            ref = sch.refine_pose(pts[s], votes[s], kp_model[s], R[s], t[s], rc)
            if ref is not None and ref.ok:
                R[s], t[s], by_scheme[s] = ref.R, ref.t, True
            if rc.icp:
                model = np.asarray(icp_models[int(segments.obj_ids[s])], np.float64)
                ref = icp_point_to_plane(pts[s], model[:, :3], model[:, 3:6], R[s], t[s], rc)
                if ref.ok:
                    R[s], t[s], by_icp[s] = ref.R, ref.t, True
        vote_s[s] = time.perf_counter() - t1
        voted[s] = vk.keypoints
        score[s] = float(np.mean(vk.support))
        err_mm[s], err_px[s] = sch.keypoint_errors(vk.keypoints, kp_gt[s], segments.K[s])
    return PoseResults(scheme, segments.scene_ids.copy(), segments.im_ids.copy(), segments.obj_ids.copy(),
                       segments.gt_ids.copy(), R, t, ok, score, voted, kp_gt, err_mm, err_px,
                       np.full(S, predict_each), vote_s, meta={"config": repr(config)},
                       refined={"scheme": by_scheme, "icp": by_icp})

"""A trained regressor (`VoteRegressor`): which network serves an object, votes for every point of every segment, and
its file (`save` / `load`, keygnet.pose.regressor.storage)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch

from ...errors import ConfigError
from ...segments import SegmentSet
from ..vote_targets import segment_points_camera, stack_keypoints
from .config import RegressorConfig
from .features import network_inputs, segment_normals
from .network import PointVoteNet, autocast
from .storage import read_regressor, write_regressor


class ServingNet(NamedTuple):
    """The network that serves one object.

    name: the network's key in VoteRegressor.nets ("mimo", or "obj_{id:06d}" for SISO)
    net: the PointVoteNet
    index: the object's row in that network's per-object heads (0 for SISO)
    """

    name: str
    net: PointVoteNet
    index: int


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

    def net_for(self, obj_id: int) -> ServingNet:
        """The ServingNet (name, network, object index into the network) of an object."""
        if self.config.mode == "mimo":
            if int(obj_id) not in self.obj_ids:
                raise KeyError(f"object {obj_id} is not one of the regressor's objects {self.obj_ids}")
            return ServingNet("mimo", self.nets["mimo"], self.obj_ids.index(int(obj_id)))
        name = f"obj_{int(obj_id):06d}"
        if name not in self.nets:
            raise KeyError(f"no SISO network for object {obj_id} (have {sorted(self.nets)})")
        return ServingNet(name, self.nets[name], 0)

    @torch.no_grad()
    def predict(self, segments: SegmentSet, keypoints: Mapping[int, np.ndarray] | None = None,
                batch_size: int = 32, frames: np.ndarray | None = None) -> np.ndarray:
        """Votes (S, K, N[, D]) in mm / unit vectors for every point of every segment (camera frame).

        Each segment's points are split into chunks of train_points (the training density; the last chunk padded
        by repeats), in a per-segment seeded order, so a segment gets the same votes in any subset or order.
        frames (S, 3, 3): a refiner's (config.frame "pose") pose hypotheses, the rotations model -> camera of a first
        estimate; required for it, refused otherwise.
        """
        c = self.config
        if (c.frame == "pose") != (frames is not None):  # ConfigError: one line from the CLI (pose-estimate)
            raise ConfigError("this regressor is a refiner (frame 'pose'): it needs the pose hypotheses `frames` of a "
                              "first estimate (keygnet.pose.iterative.refine_poses)" if c.frame == "pose" else
                              "only a refiner (frame 'pose') takes pose hypotheses `frames`")
        if frames is not None and np.shape(frames) != (len(segments), 3, 3):
            raise ConfigError(f"frames must be (S, 3, 3) = ({len(segments)}, 3, 3); got {np.shape(frames)}")
        if keypoints is not None and len(segments):
            kk = stack_keypoints(keypoints, segments.obj_ids).shape[1]
            if kk != c.num_keypoints:
                raise ConfigError(f"the regressor votes for {c.num_keypoints} keypoints per object; the keypoints "
                                  f"given have {kk} (another keypoint file than the one it was trained on?)")
        S, N = len(segments), segments.num_points
        out = np.zeros(c.scheme_type.vote_shape(S, c.num_keypoints, N), np.float32)
        if S == 0:
            return out
        pts_all = segment_points_camera(segments).astype(np.float32)
        nrm_all = segment_normals(torch.as_tensor(pts_all), c.normal_k).numpy() if c.use_normals else None
        P = min(c.train_points, N)
        chunks = int(math.ceil(N / P))
        for oid in sorted({int(o) for o in segments.obj_ids}):
            name, net, oi = self.net_for(oid)
            net.eval()
            dev = next(net.parameters()).device
            rows = np.flatnonzero(segments.obj_ids == oid)
            for b in range(0, len(rows), batch_size):
                r = rows[b:b + batch_size]
                perm = np.stack([np.random.default_rng([c.seed, int(segments.scene_ids[i]), int(segments.im_ids[i]),
                                                        int(segments.gt_ids[i])]).permutation(N) for i in r])
                pad = chunks * P - N
                if pad:
                    perm = np.concatenate([perm, perm[:, :pad]], 1)
                cols = perm.reshape(len(r), chunks, P)
                pts = torch.as_tensor(pts_all[r[:, None, None], cols].reshape(-1, P, 3), device=dev)
                col = torch.as_tensor(segments.colors[r[:, None, None], cols].reshape(-1, P, 3), device=dev)
                nrm = None if nrm_all is None else \
                    torch.as_tensor(nrm_all[r[:, None, None], cols].reshape(-1, P, 4), device=dev)
                obj = torch.full((pts.shape[0],), oi, dtype=torch.long, device=dev)
                hyp = None if frames is None else \
                    torch.as_tensor(np.repeat(np.asarray(frames, np.float32)[r], chunks, 0), device=dev)
                inp = network_inputs(pts, col, c, nrm, hyp)
                with autocast(c, dev):
                    o = net(inp.x, obj, inp.centroid)
                v = net.decode(o.float(), obj, inp).cpu().numpy()
                v = v.reshape(len(r), chunks, *v.shape[1:])  # (B, chunks, K, P[, D])
                for bi, i in enumerate(r):
                    for ch in range(chunks):
                        out[i][:, cols[bi, ch]] = v[bi, ch]
        return out

    def save(self, path: str | Path) -> Path:
        """Write the regressor (config, object ids, keypoints, weights, history) to one file, atomically."""
        return write_regressor(path, self.config, self.obj_ids, self.nets, self.keypoints, self.history)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> VoteRegressor:
        """Read a regressor written by save (or the final model of train_regressor)."""
        return cls(*read_regressor(path, device))

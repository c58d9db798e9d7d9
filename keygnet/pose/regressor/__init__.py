"""Per-point vote regressor: a small point network that predicts one scheme's votes for every keypoint.

Input: one segment in the camera frame, i.e. the visible surface of one object instance back-projected from the
depth inside its visible mask. Segmentation is taken as given (the GT visible mask); the network never sees the
pose. Per point: xyz centred on the segment's mean point c and divided by a dataset-level constant `scale_mm`
(the estimator does not know the pose, so it cannot centre on the object), rgb in [0, 1] and, optionally, the
point's viewing ray (x/z, y/z); per segment (`use_centroid`): the centroid's ray and depth (c_x/c_z, c_y/c_z,
c_z / 1 m), which enter the global feature.

Output per point and keypoint: radial distance (RCVPose), 3D offset k - p in the camera frame (PVN3D), or 2D
unit vector towards the keypoint's pixel (PVNet). The network regresses *standardised* targets: per object and
keypoint, (target - mean) / std with the mean and std of the training targets (`target_norm="keypoint"`), or
(target - mean) / scale_mm (`"scale"`); vectors are regressed raw and returned normalised. With
`offset_residual`, the offset head predicts k - c (the keypoint relative to the segment centroid) and the vote
is that minus p - c, an exact skip connection: the per-point part of k - p that is a linear function of the input
costs the network nothing. Losses (`loss`): L1 (PVN3D), smooth L1 (PVNet; beta `loss_beta`) or L2, in the
standardised units, mean over points, keypoints and components.

Architectures (`PointVoteNet`, `arch`):
- "pointnet" (default; no neighbourhoods, so ~20x cheaper per point than EdgeConv on a CPU): a shared per-point
  MLP (`widths`, default 64, 128), a per-point layer to `global_width`, max + mean pooling to a global feature
  (+ the centroid features), then per point [local features, global feature, object embedding] through the
  per-point `head_widths` (128, 64) to the output (the first head layer is split into a per-point and a
  per-sample product, so the global part costs one product per segment).
- "dgcnn": the same with EdgeConv layers (kNN on xyz, k = `k`; keygnet.model.dgcnn) in place of the shared MLP.
Normalisation `norm`: "batch" (BatchNorm over points and batch, PointNet's), "layer" (LayerNorm per point), "none".

SISO: one network per object, trained on that object's segments. MIMO: one network for all objects, the object
id entering as a learned embedding (`embed_dim`); with head="per_object" it also has one output head per object
(the paper's "single network for all keypoints of all objects"), with head="shared" all objects share the head
(the target standardisation is per object in both). Both use the same architecture and the same budget: `epochs`
passes over the network's own training segments (or `max_steps` steps), same batch size, same schedule.

Training: `train_regressor` with a `RegressorConfig` (or a preset, `regressor_preset`); Adam with a one-cycle
(default), cosine, step or constant schedule, per step; augmentation (`keygnet.pose.augment`): a random roll of
segment and keypoints about the optical axis and colour jitter; a random subset of `train_points` points per
segment per step. A checkpoint per network after every epoch (`out_dir/<net>/checkpoint.pt`, written
atomically) and resume from it (batch order, point subsets and augmentation of epoch e depend only on (seed, e),
so a resumed run reproduces an uninterrupted one); `--device` cpu/cuda/auto. History per epoch: train loss,
validation loss and vote error (mm, deg for vectors), wall and CPU seconds; `time_to_error` reads off the
training time to a fixed validation error.

Modules: `config` (RegressorConfig, presets, dataset_scale), `features` (segment frames, normals, network inputs),
`network` (PointVoteNet, loss, vote error), `batches` (training data, augmented batches, target standardisation),
`schedule` (learning rate), `inference` (VoteRegressor: which network serves an object, prediction), `storage` (the
regressor file and the training checkpoints, through keygnet.checkpoints), `training` (train_regressor). The public
names are importable from here.
"""

from __future__ import annotations

from .batches import Batch, TrainingData, fit_target_stats, make_batch, prepare_data
from .config import (ARCHS, FRAMES, LOSSES, NORMS, PRESETS, RUNTIME_KEYS, SCHEDULES, TARGET_NORMS, RegressorConfig,
                     dataset_scale, regressor_preset)
from .features import (Inputs, image_rotations, input_channels, network_inputs, segment_channels, segment_frames,
                       segment_normals)
from .inference import ServingNet, VoteRegressor
from .network import MLPLayer, PointVoteNet, autocast, flat_votes, vote_error, vote_loss
from .schedule import lr_factor
from .storage import (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, REUSED_FILE, RegressorState, finished_checkpoint,
                      load_training_checkpoint, read_regressor, reused_networks, save_training_checkpoint,
                      write_regressor)
from .training import RegressorTrainResult, constant_baseline_error, time_to_error, train_regressor

__all__ = ["ARCHS", "Batch", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "FRAMES", "Inputs", "LOSSES", "MLPLayer", "NORMS",
           "PRESETS", "PointVoteNet", "REUSED_FILE", "RUNTIME_KEYS", "RegressorConfig", "RegressorState", "RegressorTrainResult",
           "SCHEDULES", "ServingNet", "TARGET_NORMS", "TrainingData", "VoteRegressor", "autocast", "constant_baseline_error",
           "dataset_scale", "finished_checkpoint", "fit_target_stats", "flat_votes", "image_rotations", "input_channels",
           "load_training_checkpoint", "lr_factor", "make_batch", "network_inputs", "prepare_data", "read_regressor",
           "regressor_preset", "reused_networks", "save_training_checkpoint", "segment_channels", "segment_frames", "segment_normals",
           "time_to_error", "train_regressor", "vote_error", "vote_loss", "write_regressor"]

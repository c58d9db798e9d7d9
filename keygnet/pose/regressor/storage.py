"""The regressor's files, through keygnet.checkpoints (tagged, weights-only): the final regressor (config, object
ids, keypoints, weights, history) and the per-epoch training checkpoint of one network (resume)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
import torch

from ... import version_string
from ...checkpoints import load_checkpoint, save_checkpoint
from ...devices import resolve_device
from ...errors import ConfigError, DataError
from .config import RUNTIME_KEYS, RegressorConfig
from .network import PointVoteNet

CHECKPOINT_FORMAT = "keygnet-vote-regressor"
CHECKPOINT_VERSION = 2  # 2: pointnet/dgcnn archs, target standardisation buffers (version 1 files are not readable)
TRAINING_FORMAT = CHECKPOINT_FORMAT + "-training"
#: in a training output folder: {network name: the finished checkpoint it was copied from} (`train_regressor(reuse=)`)
REUSED_FILE = "reused.json"


class RegressorState(NamedTuple):
    """What a regressor file holds: config, object ids, networks by name (on the device, eval mode), model keypoints
    (K, 3) mm per object, history rows per network."""

    config: RegressorConfig
    obj_ids: list[int]
    nets: dict[str, PointVoteNet]
    keypoints: dict[int, np.ndarray]
    history: dict[str, list] | None


def write_regressor(path: str | Path, config: RegressorConfig, obj_ids: Sequence[int],
                    nets: Mapping[str, PointVoteNet], keypoints: Mapping[int, np.ndarray],
                    history: Mapping[str, list]) -> Path:
    """Write a regressor to one file, atomically."""
    state = {"format_version": CHECKPOINT_VERSION, "version": version_string(),
             "config": config.to_json(), "obj_ids": list(obj_ids),
             "keypoints": {str(k): np.asarray(v).tolist() for k, v in keypoints.items()},
             "nets": {k: {"num_objects": n.num_objects, "state_dict": n.state_dict()} for k, n in nets.items()},
             "history": dict(history)}
    return save_checkpoint(Path(path), CHECKPOINT_FORMAT, state)


def read_regressor(path: str | Path, device: str = "cpu") -> RegressorState:
    """Read a regressor written by write_regressor (or the final model of train_regressor) onto a device."""
    path = Path(path)
    state = load_checkpoint(path, CHECKPOINT_FORMAT, resolve_device(device), what="vote regressor file")
    if state.get("format_version", 1) != CHECKPOINT_VERSION:
        raise DataError(path, f"vote regressor file format {state.get('format_version', 1)}, this keygnet reads "
                              f"{CHECKPOINT_VERSION}: retrain it")
    config = replace(RegressorConfig.from_json(state["config"]), device=device)
    nets = {}
    for name, d in state["nets"].items():
        net = PointVoteNet(config, d["num_objects"]).to(resolve_device(device))
        net.load_state_dict(d["state_dict"])
        net.eval()
        nets[name] = net
    return RegressorState(config, state["obj_ids"], nets, {int(k): np.array(v) for k, v in state["keypoints"].items()},
                          state.get("history"))


def save_training_checkpoint(path: Path, state: Mapping[str, Any]) -> Path:
    """Write one network's training checkpoint (config, weights, optimizer, epoch, step, times, history)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_checkpoint(path, TRAINING_FORMAT, dict(state))


def _settings(config: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in RUNTIME_KEYS}


def load_training_checkpoint(path: Path, config: RegressorConfig, device: torch.device) -> dict:
    """Read a training checkpoint; ConfigError when it was written with other settings (runtime keys aside)."""
    st = load_checkpoint(path, TRAINING_FORMAT, device)
    saved, now = _settings(st.get("config", {})), _settings(config.to_json())
    if saved != now:
        diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        raise ConfigError(f"checkpoint {path} was written with other settings ({', '.join(diff)}); "
                          "use another output folder or do not resume")
    return st


def finished_checkpoint(path: Path, config: RegressorConfig, data_id: str, total_steps: int) -> bool:
    """Whether `path` holds a training checkpoint of the same network that has finished: the same settings (runtime
    keys aside), the same training data (`data_id`: segments, validation segments, keypoints) and all `total_steps`
    steps done. Such a network is the one training would give again (same seed, same batches), so it can be
    copied instead. Unreadable or other files: False."""
    if not Path(path).is_file():
        return False
    try:
        st = load_checkpoint(path, TRAINING_FORMAT, torch.device("cpu"))
    except (DataError, ConfigError):
        return False
    return (_settings(st.get("config", {})) == _settings(config.to_json()) and st.get("data_id") == data_id
            and int(st.get("step", -1)) >= int(total_steps))


def reused_networks(out_dir: str | Path) -> dict[str, str]:
    """{network name: source checkpoint} of the networks `train_regressor(reuse=...)` copied into out_dir instead
    of training them (empty when none)."""
    from ...fileio import read_json

    path = Path(out_dir) / REUSED_FILE
    return {str(k): str(v) for k, v in read_json(path).items()} if path.is_file() else {}

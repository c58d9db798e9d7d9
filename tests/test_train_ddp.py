"""DistributedDataParallel: 2 CPU processes (gloo, launched by torchrun) train the same model as 1 process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest
import torch

from keygnet.train.config import save_config
from keygnet.model.keygnet import ObjectFrames
from keygnet.train.trainer import _build, load_checkpoint
from keygnet_tiny import make_dataset, make_segments
from test_train_trainer import tiny_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(nproc: int, cfg_path, seg_path, out, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(sys.path))
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", "--master_addr=127.0.0.1",
           f"--master_port={_free_port()}", "-m", "keygnet", "train", "--segments", str(seg_path), "--config",
           str(cfg_path), "--out", str(out), "--device", "cpu", "--no-progress"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


@pytest.mark.slow
def test_two_gloo_processes_train_the_same_model_as_one(tmp_path):
    root = make_dataset(tmp_path / "ds")
    seg = make_segments(root, per_object=10, points=64)
    seg.save(tmp_path / "seg.npz")
    cfg = tiny_config(epochs=2, batch_size=4)
    cfg.micro_batch = 1  # also exercises gradient accumulation with DDP's no_sync
    save_config(tmp_path / "cfg.yaml", cfg)
    _launch(1, tmp_path / "cfg.yaml", tmp_path / "seg.npz", tmp_path / "one", tmp_path)
    _launch(2, tmp_path / "cfg.yaml", tmp_path / "seg.npz", tmp_path / "two", tmp_path)
    a = load_checkpoint(tmp_path / "one" / "checkpoint.pt")["model"]
    b = load_checkpoint(tmp_path / "two" / "checkpoint.pt")["model"]
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert worst < 2e-6, worst
    # and training moved the weights: the two runs agree on a trained model, not on an untouched init
    init = _build(cfg, ObjectFrames.from_json(load_checkpoint(tmp_path / "one" / "checkpoint.pt")["frames"]),
                  torch.device("cpu")).state_dict()
    assert max(float((a[k] - init[k]).abs().max()) for k in a) > 1e-4
    assert (tmp_path / "two" / "keypoints.json").is_file() and not (tmp_path / "two" / "keypoints.json.tmp").exists()

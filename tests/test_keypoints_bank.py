"""keygnet.keypoints.bank: the candidate families, their geometry, determinism, extras and the keypoint file."""

from __future__ import annotations

import numpy as np
import pytest

from keygnet.bop.dataset import BopDataset
from keygnet.errors import ConfigError
from keygnet.keypoints.bank import (BankConfig, KeypointBank, bank_from_keypoint_set, bank_keypoint_set,
                                    build_bank, fibonacci_sphere, untrained_object)
from keygnet.keypoints.io import load_keypoints, save_keypoints


def test_fibonacci_sphere_is_unit_and_balanced():
    d = fibonacci_sphere(64)
    assert d.shape == (64, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.linalg.norm(d.mean(0)) < 0.05  # no hemisphere favoured
    assert fibonacci_sphere(0).shape == (0, 3)


def test_bank_families_geometry_and_determinism(lmo_root, tmp_path):
    ds = BopDataset(lmo_root)
    objs = ds.obj_ids[:2]
    cfg = BankConfig(fps=6, shells=(0.5, 1.5), per_shell=4, box_scales=(1.0, 2.0), samples=4000, seed=3)
    bank = build_bank(ds, objs, cfg)
    assert cfg.size == 6 + 8 + 16
    assert bank.families == ("fps",) * 6 + ("shell_0.5",) * 4 + ("shell_1.5",) * 4 + ("box_x1",) * 8 + \
        ("box_x2",) * 8
    for o in objs:
        info = ds.models_info[o]
        kp = bank.keypoints[o]
        assert kp.shape == (cfg.size, 3)
        c = info.bbox_center
        for fam, r in (("shell_0.5", 0.5), ("shell_1.5", 1.5)):
            np.testing.assert_allclose(np.linalg.norm(kp[bank.indices(fam)] - c, axis=1), r * info.diameter,
                                       rtol=1e-9)
        # box corners x1 are the box's corners; x2 twice as far from the centre
        x1, x2 = kp[bank.indices("box_x1")], kp[bank.indices("box_x2")]
        np.testing.assert_allclose(x2 - c, 2.0 * (x1 - c), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.abs(x1 - c), np.broadcast_to(info.size_xyz / 2, x1.shape), rtol=1e-9)
        # FPS points lie on the surface: within the box
        f = kp[bank.indices("fps")]
        assert np.all(f >= info.min_xyz - 1e-6) and np.all(f <= info.max_xyz + 1e-6)
    # the two objects' shells point different ways (seeded rotation per object)
    d0 = bank.keypoints[objs[0]][bank.indices("shell_0.5")] - ds.models_info[objs[0]].bbox_center
    d1 = bank.keypoints[objs[1]][bank.indices("shell_0.5")] - ds.models_info[objs[1]].bbox_center
    assert not np.allclose(d0 / np.linalg.norm(d0, axis=1, keepdims=True),
                           d1 / np.linalg.norm(d1, axis=1, keepdims=True), atol=1e-3)
    again = build_bank(ds, objs, cfg)
    for o in objs:
        assert np.array_equal(again.keypoints[o], bank.keypoints[o])
    other = build_bank(ds, objs, BankConfig(fps=6, shells=(0.5, 1.5), per_shell=4, samples=4000, seed=4))
    assert not np.allclose(other.keypoints[objs[0]][6:14], bank.keypoints[objs[0]][6:14])
    # extras are appended with their name as family; the keypoint file round-trips the families
    extra = {"fps8": {o: bank.keypoints[o][:3] for o in objs}}
    b2 = build_bank(ds, objs, cfg, extra)
    assert b2.families[-3:] == ("fps8",) * 3 and len(b2.families) == cfg.size + 3
    path = save_keypoints(tmp_path / "bank.json", bank_keypoint_set(b2, cfg, str(lmo_root), ["fps8"]))
    back = bank_from_keypoint_set(load_keypoints(path))
    assert back.families == b2.families
    for o in objs:
        np.testing.assert_allclose(back.keypoints[o], b2.keypoints[o])


def test_bank_config_and_extras_are_checked(lmo_root):
    with pytest.raises(ConfigError, match="fps"):
        BankConfig(fps=-1)
    with pytest.raises(ConfigError, match="shells"):
        BankConfig(shells=(0.0,))
    with pytest.raises(ConfigError, match="no candidates"):
        BankConfig(fps=0, per_shell=0, box_scales=())
    ds = BopDataset(lmo_root)
    objs = ds.obj_ids[:2]
    with pytest.raises(ConfigError, match="no keypoints for objects"):
        build_bank(ds, objs, BankConfig(fps=2, samples=1000), {"x": {objs[0]: np.zeros((2, 3))}})
    with pytest.raises(ConfigError, match="name of a bank family"):
        build_bank(ds, objs, BankConfig(fps=2, samples=1000), {"fps": {o: np.zeros((2, 3)) for o in objs}})
    with pytest.raises(ConfigError, match="different keypoint counts"):
        build_bank(ds, objs, BankConfig(fps=2, samples=1000), {"x": {objs[0]: np.zeros((2, 3)),
                                                                     objs[1]: np.zeros((3, 3))}})


def test_family_counts_and_which_object_a_network_was_not_trained_on():
    bank = KeypointBank({1: np.zeros((5, 3))}, ("fps", "fps", "shell_0.5", "fps", "set:heuristic"))
    assert bank.family_counts() == {"fps": 3, "shell_0.5": 1, "set:heuristic": 1}
    assert list(bank.family_counts()) == ["fps", "shell_0.5", "set:heuristic"]  # first appearance
    rng = np.random.default_rng(0)
    want = {1: rng.normal(size=(4, 3)), 2: rng.normal(size=(4, 3))}
    centre = np.zeros((1, 3))
    net = {1: np.vstack([want[1], centre]), 2: np.vstack([want[2], centre])}
    assert untrained_object(net, want, [1, 2]) is None  # the bank, then a fixed column: trained on it
    assert untrained_object(net, want, [1, 2], exact=True) == 1  # but not exactly the bank
    assert untrained_object(net, net, [1, 2], exact=True) is None
    assert untrained_object({1: net[1]}, want, [1, 2]) == 2  # an object the network never saw
    moved = {1: net[1], 2: net[2] + np.array([0.0, 0.0, 1e-3])}
    assert untrained_object(moved, want, [1, 2]) == 2
    assert untrained_object({1: want[1][:3], 2: net[2]}, want, [1, 2]) == 1  # fewer keypoints than the bank

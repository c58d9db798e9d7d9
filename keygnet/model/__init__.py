"""The KeyGNet network: DGCNN / EdgeConv backbone (dgcnn.py) and the keypoint head with its bound (keygnet.py)."""

from .dgcnn import DGCNN, DGCNNConfig, EdgeConv, knn
from .keygnet import BOUNDS, KeyGNet, ObjectFrames, keypoints_from_raw, raw_from_keypoints

__all__ = ["BOUNDS", "DGCNN", "DGCNNConfig", "EdgeConv", "KeyGNet", "ObjectFrames", "keypoints_from_raw", "knn",
           "raw_from_keypoints"]

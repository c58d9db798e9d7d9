"""The downstream benchmark: keypoint-voting pose estimation with heuristic vs learned keypoints."""

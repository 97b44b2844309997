"""Cameras to point clouds, segmentation, the keypoint network, training and fusion."""

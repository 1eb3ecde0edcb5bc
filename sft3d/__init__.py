"""sft3d: unlabeled LiDAR sequences to training data for unsupervised online 3D instance segmentation."""

__version__ = "0.1.0"

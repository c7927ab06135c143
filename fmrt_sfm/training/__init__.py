"""Training: ground truth, losses, data sources and the training loop (``fmrt-sfm train``)."""

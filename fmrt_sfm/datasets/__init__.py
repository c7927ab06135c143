"""Dataset formats, readers and checks. See fmrt_sfm.datasets.base for the pair schema."""

"""Recipes: one benchmark end to end per module, run from a clone of the repository (this folder is
not installed with the package). Each reads top to bottom as a methods section and uses only
fmrt_sfm's public API; real data comes from $FMRT_SHARED_DATA or ../shared/data next to the clone.

    python -m pipelines.localize_benchmark      the three below, every matcher (README "Localization")
    python -m pipelines.localize_inloc          InLoc layout, DUC1/DUC2: rendered, or a real InLoc root
    python -m pipelines.localize_sceaux         Sceaux: 2 photos against a model of the 9 others
    python -m pipelines.localize_7scenes        7-Scenes stairs: SfM model and RGB-D database
    python -m pipelines.train_paper_gpu         the paper preset on one GPU (docs/training.md)
"""

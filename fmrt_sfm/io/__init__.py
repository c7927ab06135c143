"""File formats: hloc-layout HDF5 features/matches (fmrt_sfm.io.h5)."""

"""Sub-commands of the ``fmrt-sfm`` CLI (see fmrt_sfm.cli)."""

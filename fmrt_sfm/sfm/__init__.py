"""SfM stage functions on top of pycolmap."""

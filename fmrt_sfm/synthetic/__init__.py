"""Rendered scenes with exact geometry (issue #5, part 2).

Scenes of textured planar rectangles (rooms, streets, single planes) rendered on the CPU with
exact depth and per-pixel 3D points, photometric changes between views, writers to the standard
dataset formats (MegaDepth scene info, HPatches sequences, InLoc layout, COLMAP model), the
``rendered`` training source and ``fmrt-sfm datasets generate``.

>>> import numpy as np
>>> from fmrt_sfm.synthetic import TextureFactory, room_scene, intrinsics, render
>>> rng = np.random.default_rng(0)
>>> scene = room_scene(rng, TextureFactory())          # procedural textures only
>>> cam = scene.sample_view(rng, intrinsics(320, 240), 320, 240)
>>> view = render(scene, cam)                          # view.rgb, view.depth, view.xyz, view.quad

"""
from .render import View, covisible, covisible_share, overlap, photometric_rgb, render, visibility
from .scene import (Camera, Focus, Quad, Scene, build_scene, intrinsics, look_at, plane_scene, relative_pose,
                    room_scene, street_scene, yaw_pitch_rotation)
from .textures import PhotoPool, Texture, TextureFactory, list_photos, procedural
from .generate import GENERATORS, generate_colmap, generate_hpatches, generate_inloc, generate_megadepth
from .source import RenderedPairs

__all__ = ["Camera", "Focus", "GENERATORS", "PhotoPool", "Quad", "RenderedPairs", "Scene", "Texture",
           "TextureFactory", "View", "build_scene", "covisible", "covisible_share", "generate_colmap",
           "generate_hpatches", "generate_inloc", "generate_megadepth", "intrinsics", "list_photos", "look_at",
           "overlap", "photometric_rgb", "plane_scene", "procedural", "relative_pose", "render", "room_scene",
           "street_scene", "visibility", "yaw_pitch_rotation"]

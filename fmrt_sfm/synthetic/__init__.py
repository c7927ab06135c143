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

Names are imported lazily (PEP 562) so that the CLI can register its parser cheaply.
"""
import importlib

_EXPORTS = {
    "render": ["View", "covisible", "covisible_share", "overlap", "photometric_rgb", "render", "visibility"],
    "scene": ["Camera", "Focus", "Quad", "Scene", "build_scene", "intrinsics", "look_at", "plane_scene",
              "relative_pose", "room_scene", "street_scene", "yaw_pitch_rotation"],
    "textures": ["PhotoPool", "Texture", "TextureFactory", "list_photos", "procedural"],
    "generate": ["GENERATORS", "generate_colmap", "generate_hpatches", "generate_inloc", "generate_megadepth"],
    "source": ["RenderedPairs"],
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__

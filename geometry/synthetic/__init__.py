"""Procedural endoscopy generator: scenes, ray-surface intersection, shading, camera and sequences with
ground truth (numpy + OpenCV only, no learning; a leaf package that imports nothing else of the project).

Two scene families, both deterministic for a ``numpy.random.Generator``: a colon-like lumen
(:mod:`.lumen`) and SCARED-like tissue seen from 40-150 mm (:mod:`.surface`). The modules, in the order a
frame is made:

- :mod:`.textures`: periodic grids, spectral noise and the mip-mapped tissue texture (smooth mucosa,
  large pale and red areas, thin branching vessels);
- :mod:`.lumen`, :mod:`.surface`: the scenes and their ``make_`` / ``from_`` constructors;
- :mod:`.marching`, :mod:`.tracing`: sphere tracing with a cone pre-pass, and :func:`trace` of one view;
- :mod:`.shading`: :func:`shade`, a point light at the camera;
- :mod:`.sensor`: intrinsics, field-of-view mask, vignetting, motion blur and :func:`develop`, the camera
  response;
- :mod:`.calibration`: the camera adapts glints, black level and white balance to each sequence;
- :mod:`.trajectories`, :mod:`.appearance`: camera paths with pauses and per-seed camera parameters;
- :mod:`.sequence`: :func:`iter_frames` and :func:`render_sequence`, whole sequences in memory.

Conventions: millimetres; camera frame x right, y down, z forward; ``world_from_camera`` ``4,4``; K in
pixels with pixel centres at integer coordinates; depth is the camera-frame z (0 = no surface).
"""

from .appearance import Appearance, sample_appearance
from .lumen import LumenScene, lumen_from_profile, make_cylinder_scene, make_lumen_scene
from .sensor import circular_fov_mask, develop, pinhole_intrinsics, vignetting_map
from .sequence import SCENES, TEXTURES, RenderedFrame, SyntheticSequence, iter_frames, render_sequence
from .shading import shade
from .surface import SurfaceScene, make_plane_scene, make_surface_scene, surface_from_height
from .textures import TissueTexture, make_tissue_texture
from .tracing import SurfaceHits, camera_rays, trace
from .trajectories import lumen_trajectory, speed_profile, surface_trajectory

__all__ = [
    # sequences
    "SCENES",
    "TEXTURES",
    "HELD_OUT_SEEDS",
    "TEST_SEEDS",
    "held_out_scene",
    "SyntheticSequence",
    "RenderedFrame",
    "iter_frames",
    "render_sequence",
    "Appearance",
    "sample_appearance",
    "speed_profile",
    "lumen_trajectory",
    "surface_trajectory",
    # scenes and texture
    "TissueTexture",
    "make_tissue_texture",
    "LumenScene",
    "make_lumen_scene",
    "lumen_from_profile",
    "make_cylinder_scene",
    "SurfaceScene",
    "make_surface_scene",
    "surface_from_height",
    "make_plane_scene",
    # one view
    "SurfaceHits",
    "camera_rays",
    "trace",
    "shade",
    "pinhole_intrinsics",
    "vignetting_map",
    "circular_fov_mask",
    "develop",
]

#: Seeds of the held-out evaluation sequences (benchmarks, probes). Training renders seeds from 0
#: (``cfg.seed + i`` for ``i < data.synth_sequences``), so these are never trained on.
HELD_OUT_SEEDS = (1000, 1001, 1002, 1003)
#: Seeds of the test sequences: never trained on and never used to choose a setting (the held-out seeds
#: above are the validation set that chose the presets); final figures are reported on them, once.
TEST_SEEDS = tuple(range(2000, 2008))


def held_out_scene(i: int) -> str:
    """Scene family of the ``i``-th held-out sequence: lumen and surface alternate, lumen first."""
    return SCENES[i % len(SCENES)]

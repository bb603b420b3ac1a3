"""Augmented-reality block rendering: ETR layouts drawn with pyrender onto calibrated photos (stage
`render`; `pipeline/render.py` only orchestrates)."""

# Every module that imports pyrender (meshes, renderer) chooses EGL just before it, so order is free.
from datagen.render.compositing import adjust_photo, board_polygon, exposure_factor, shadow_polygons
from datagen.render.config import OUTPUT_SIZE, LightRanges, RenderConfig
from datagen.render.contact_sheet import draw_annotations, pick_sheet_samples, write_contact_sheet
from datagen.render.geometry import block_transforms, centroid_offset, euler_xyz, local_vertices, signed_distance
from datagen.render.inputs import SAMPLE_COLUMNS, Calibration, layout_blocks, read_calibration, sample_specs
from datagen.render.labels import BELOW_BOARD, LABEL_TOLERANCE, hull_of, label_pixels, pixel_rays
from datagen.render.meshes import ATLAS_TILES, block_mesh, grain_atlas
from datagen.render.pool import render_samples, resolve_workers, shared_renderer
from datagen.render.renderer import BlockRenderer, RenderedSample
from datagen.render.specs import MESH_VARIANTS, Appearance, BlockSpec, SampleSpec, draw_appearance

__all__ = [
    # parameters
    "OUTPUT_SIZE",
    "LightRanges",
    "RenderConfig",
    # one sample
    "MESH_VARIANTS",
    "Appearance",
    "BlockSpec",
    "SampleSpec",
    "draw_appearance",
    # block geometry
    "block_transforms",
    "centroid_offset",
    "euler_xyz",
    "local_vertices",
    "signed_distance",
    # meshes and textures
    "ATLAS_TILES",
    "block_mesh",
    "grain_atlas",
    # photo and shadows
    "adjust_photo",
    "board_polygon",
    "exposure_factor",
    "shadow_polygons",
    # pixel labels
    "BELOW_BOARD",
    "LABEL_TOLERANCE",
    "hull_of",
    "label_pixels",
    "pixel_rays",
    # the renderer
    "BlockRenderer",
    "RenderedSample",
    # inputs
    "SAMPLE_COLUMNS",
    "Calibration",
    "layout_blocks",
    "read_calibration",
    "sample_specs",
    # worker pool
    "render_samples",
    "resolve_workers",
    "shared_renderer",
    # contact sheet
    "draw_annotations",
    "pick_sheet_samples",
    "write_contact_sheet",
]

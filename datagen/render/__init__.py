"""Augmented-reality block rendering: ETR layouts drawn with pyrender onto calibrated photos (stage
`render`; `pipeline/render.py` only orchestrates). The package exports what the stage and its
users call; the parts (geometry, labels, meshes, compositing) are imported from their modules."""

# Every module that imports pyrender (meshes, renderer) chooses EGL just before it, so order is free.
from datagen.render.config import OUTPUT_SIZE, LightRanges, RenderConfig
from datagen.render.contact_sheet import pick_sheet_samples, write_contact_sheet
from datagen.render.inputs import Calibration, layout_blocks, photo_calibration, sample_specs
from datagen.render.pool import render_samples, resolve_workers, shared_renderer
from datagen.render.renderer import BlockRenderer, RenderedSample
from datagen.render.specs import Appearance, BlockSpec, SampleSpec

__all__ = [
    # parameters
    "OUTPUT_SIZE",
    "LightRanges",
    "RenderConfig",
    # inputs
    "Calibration",
    "layout_blocks",
    "photo_calibration",
    "sample_specs",
    # one sample
    "Appearance",
    "BlockSpec",
    "SampleSpec",
    # rendering
    "BlockRenderer",
    "RenderedSample",
    "render_samples",
    "resolve_workers",
    "shared_renderer",
    # contact sheet
    "pick_sheet_samples",
    "write_contact_sheet",
]

"""The artist's workflow as engine calls: fit a scan, paint and refit the texture,
swap rows between avatars, sample, repose, extract a textured mesh, evaluate. Long steps are
generators (core.progress); nothing here modifies its inputs."""
from .edit import feather_weights, repose, sample_codebooks, swap
from .extract import ExtractOptions, TexturedMesh, export_mesh, extract_steps
from .fit import FitOptions, FitSamples, fit_scan_steps, fit_steps
from .refit import PaintViews, RefitOptions, refit_texture_steps, render_paint_views, render_paint_views_steps

__all__ = ["feather_weights", "repose", "sample_codebooks", "swap", "ExtractOptions", "TexturedMesh", "export_mesh",
           "extract_steps", "FitOptions", "FitSamples", "fit_scan_steps", "fit_steps", "PaintViews", "RefitOptions",
           "refit_texture_steps", "render_paint_views", "render_paint_views_steps"]

"""Metrics on known cases and the SMPL+D baseline on a generated scan."""
from pathlib import Path

import numpy as np
import pytest

from core.workflow.evaluate import smpl_d_fit, surface_color_error, surface_metrics


def _sphere(radius=0.5):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return mesh.vertices, mesh.faces


def test_metrics_of_known_shapes():
    v, f = _sphere()
    same = surface_metrics(v, f, v, f, points=20_000)
    assert same["chamfer_pred_to_gt_mm"] < 0.05 and same["normal_consistency"] > 0.999 and same["fscore"] == 1.0
    bigger = surface_metrics(v * 1.01, f, v, f, points=20_000)  # 5 mm further out everywhere
    assert abs(bigger["chamfer_pred_to_gt_mm"] - 5.0) < 0.2 and abs(bigger["chamfer_gt_to_pred_mm"] - 5.0) < 0.2
    far = surface_metrics(v * 1.05, f, v, f, points=20_000)  # 25 mm: outside tau
    assert far["fscore"] == 0.0


def test_smpl_d_beats_the_bare_body(synth_records, anny):
    scan, registered = synth_records[0].load()
    body = np.asarray(registered.posed_vertices(anny))
    bare = surface_metrics(body, anny.query_faces(), scan.vertices, scan.faces, points=20_000)
    vertices, faces, colors = smpl_d_fit(body, anny.query_faces(), scan, steps=40, points=20_000)
    fitted = surface_metrics(vertices, faces, scan.vertices, scan.faces, points=20_000)
    assert fitted["chamfer_gt_to_pred_mm"] < 0.8 * bare["chamfer_gt_to_pred_mm"], (fitted, bare)
    assert colors.shape == (len(vertices), 3) and 0 <= colors.min() and colors.max() <= 1



def test_colour_error_is_measured_on_the_scan_surface(synth_records):
    """Colours copied from the scan at the scan's own vertices still miss the texture between
    them (the old per-vertex measure scored that 0); one mean colour misses more; copies at the
    vertices of a once-subdivided scan miss less."""
    import trimesh

    from core.scan.distance import MeshQuery

    scan, _ = synth_records[0].load()

    def copied_colours(vertices):
        hit = MeshQuery(scan.vertices, scan.faces).closest(vertices)
        return scan.colors_at(hit.face, hit.barycentric)

    at_vertices = copied_colours(scan.vertices)
    copied = surface_color_error(scan.vertices, scan.faces, at_vertices, scan, points=20_000)
    mean = np.broadcast_to(at_vertices.mean(0), at_vertices.shape)
    flat = surface_color_error(scan.vertices, scan.faces, mean, scan, points=20_000)
    finer_v, finer_f = trimesh.remesh.subdivide(scan.vertices, scan.faces)
    finer = surface_color_error(finer_v, finer_f, copied_colours(finer_v), scan, points=20_000)
    assert 0 < finer < copied < flat, (finer, copied, flat)


def test_table_replaces_only_its_block_and_refuses_a_file_without_one(tmp_path):
    import argparse

    from core.workflow.evaluate import GENERATED_BEGIN, GENERATED_END, add_arguments, run, write_generated

    table = tmp_path / "EVALUATION.md"
    write_generated(table, "# Evaluation\n\n| old table |\n")
    assert table.read_text() == f"{GENERATED_BEGIN}\n# Evaluation\n\n| old table |\n{GENERATED_END}\n"
    table.write_text("Intro by hand.\n\n" + table.read_text() + "\nAnalysis by hand.\n")
    write_generated(table, "# Evaluation\n\n| new table |\n")
    assert table.read_text() == (f"Intro by hand.\n\n{GENERATED_BEGIN}\n# Evaluation\n\n| new table |\n{GENERATED_END}\n"
                                 "\nAnalysis by hand.\n")

    notes = tmp_path / "notes.md"
    notes.write_text("A page with no generated block.\n")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    # The data folder does not exist: the refusal must come before any loading or fitting.
    model = Path(__file__).resolve().parents[2] / "models" / "default.safetensors"
    args = parser.parse_args(["--data", str(tmp_path / "missing"), "--checkpoint", str(model), "--table", str(notes)])
    with pytest.raises(SystemExit, match="no generated block"):
        run(args)
    assert notes.read_text() == "A page with no generated block.\n"

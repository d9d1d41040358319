"""Throughput of local-coordinate queries and sdf+rgb evaluation on the Anny body; prints JSON.

    EDITABLE_HUMANS_CACHE=/tmp/ac .venv/bin/python bench/bench_query.py [--sizes 100000 1000000]

Points: random body vertices (all of Anny's, eyes and mouth included) + N(0, 3 cm) noise, float32, CPU. "query_build_s" builds a
BodyQuery for the body (face tree or fcpw scene, normals, adjacency); "faces" is
BodyQuery.closest_faces and "local" BodyQuery.local_coords (with warp both run the compiled path;
fcpw's faces go through the torch recomputation); "sdf_rgb" is NeuralAvatar.sdf_and_rgb (one
query, both decoders).
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.machine import machine  # noqa: E402
from core.cli_types import at_least  # noqa: E402
from core.query import BVH_BACKENDS  # noqa: E402


def timed(fn, repeats: int) -> float:
    """Best of `repeats` timed calls after an untimed one (kernel compiles, first allocations)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def warp_mesh_query(vertices: torch.Tensor, faces: np.ndarray, x: torch.Tensor):
    """A call that finds the closest faces with warp's own wp.Mesh BVH in one launch (one thread
    on the CPU): the tree the engine used before core/face_tree.py."""
    from core.warp_runtime import KERNEL_OPTIONS, load_warp

    wp = load_warp()

    @wp.kernel(**KERNEL_OPTIONS)
    def closest(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
        i = wp.tid()
        out[i] = wp.mesh_query_point_no_sign(mesh, points[i], 1.0e30).face

    mesh = wp.Mesh(points=wp.from_torch(vertices.contiguous(), dtype=wp.vec3),
                   indices=wp.array(np.ascontiguousarray(faces, np.int32).reshape(-1), dtype=wp.int32))
    points, out = wp.from_torch(x.contiguous(), dtype=wp.vec3), wp.empty(len(x), dtype=wp.int32)

    def run():
        wp.launch(closest, dim=len(x), inputs=[mesh.id, points, out])
        wp.synchronize()

    return run


def library_rates(vertices: torch.Tensor, faces: np.ndarray, rng) -> dict:
    """Closest face only, straight from each library (no refinement), near-surface points."""
    import igl
    import trimesh

    from core.query import BodyQuery

    size = 200_000
    x = torch.as_tensor(vertices.numpy()[rng.integers(0, len(vertices), size)] + rng.normal(0, 0.03, (size, 3)),
                        dtype=torch.float32)
    warp = BodyQuery(vertices, faces, backend="warp")
    rates = {"warp_all_threads": size / timed(lambda: warp._finder.find(x, warp), 2)}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rates["warp_1_thread"] = size / timed(lambda: warp._finder.find(x, warp), 2)
    torch.set_num_threads(threads)
    rates["warp_mesh_bvh_1_thread"] = size / timed(warp_mesh_query(vertices, faces, x), 2)
    fcpw = BodyQuery(vertices, faces, backend="fcpw")
    rates["fcpw"] = size / timed(lambda: fcpw._finder.find(x, fcpw), 2)
    v64, p64 = vertices.double().numpy(), x.double().numpy()
    tree = igl.AABB()
    tree.init(v64, faces)
    rates["libigl_aabb"] = size / timed(lambda: tree.squared_distance(v64, faces, p64), 2)
    mesh = trimesh.Trimesh(v64, faces, process=False)
    rates["trimesh"] = 2000 / timed(lambda: trimesh.proximity.closest_point(mesh, p64[:2000]), 1)
    return {k: round(v) for k, v in rates.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=at_least(1), nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--backends", nargs="+", default=list(BVH_BACKENDS), choices=BVH_BACKENDS)
    parser.add_argument("--repeats", type=at_least(1), default=2)
    parser.add_argument("--libraries", action="store_true",
                        help="also time the bare closest-face query of each candidate library (200k points)")
    args = parser.parse_args()

    from core.body import load_body
    from core.model import Dictionary, NeuralAvatar, rgb_decoder, sdf_decoder
    from core.query import BodyQuery

    body = load_body("anny")
    vertices = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    faces = body.query_faces()
    books = Dictionary.random(1, body.vertex_count, generator=torch.Generator().manual_seed(0))
    rng = np.random.default_rng(0)
    results = []
    for size in args.sizes:
        x = torch.as_tensor(vertices.numpy()[rng.integers(0, len(vertices), size)] + rng.normal(0, 0.03, (size, 3)),
                            dtype=torch.float32)
        for backend in args.backends:
            row_build_s = timed(lambda: BodyQuery(vertices, faces, backend=backend), args.repeats)
            query = BodyQuery(vertices, faces, backend=backend)
            avatar = NeuralAvatar(vertices, faces, books.geometry[0], books.texture[0], sdf_decoder(), rgb_decoder(),
                                  backend=backend)
            with torch.no_grad():
                row = {"points": size, "backend": backend, "query_build_s": round(row_build_s, 4)}
                row["faces_per_s"] = size / timed(lambda: query.closest_faces(x), args.repeats)
                row["local_per_s"] = size / timed(lambda: query.local_coords(x), args.repeats)
                row["sdf_rgb_per_s"] = size / timed(lambda: avatar.sdf_and_rgb(x), args.repeats)
            results.append({k: round(v) if k.endswith("_per_s") else v for k, v in row.items()})
    report = {}
    if args.libraries:
        report["library_faces_per_s"] = library_rates(vertices, faces, rng)
    print(json.dumps({**report, "machine": machine(), "results": results}, indent=1))


if __name__ == "__main__":
    main()

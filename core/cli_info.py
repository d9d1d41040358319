"""`python -m core info [--checkpoint P] [--body anny|smplx|mesh] [--mesh-npz F] [--smplx-dir D]
[--gender G]`: the body model, its vertex/face counts, the dictionary size and the decoder config
(of the checkpoint, else the defaults)."""
from __future__ import annotations

import argparse
import json

from .body import BODY_KINDS
from .body.smplx_body import add_smplx_arguments, smplx_from_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", help="an Editable Humans .safetensors checkpoint")
    parser.add_argument("--body", default=None, choices=BODY_KINDS, help="body kind to describe or check the "
                        "checkpoint against (default: the checkpoint's own record, else anny)")
    parser.add_argument("--mesh-npz", metavar="FILE", help="with --body mesh: the mesh body's .npz file")
    add_smplx_arguments(parser)


def _body(args: argparse.Namespace):
    """The body --body and its options name; None for a checkpoint alone (its record is shown)."""
    from .body import load_body

    if args.mesh_npz and args.body != "mesh":
        raise ValueError(f"--mesh-npz {args.mesh_npz} is the mesh body's file: add --body mesh")
    for option, value in (("--smplx-dir", args.smplx_dir), ("--gender", args.gender)):
        if value and args.body != "smplx":
            raise ValueError(f"{option} {value} is for the SMPL-X body: add --body smplx")
    if args.body == "mesh":
        if not args.mesh_npz:
            from .body.mesh_body import NPZ_KEYS

            raise ValueError(f"--body mesh needs --mesh-npz FILE: the mesh body's .npz, with the arrays "
                             f"{', '.join(NPZ_KEYS)}")
        return load_body("mesh", path=args.mesh_npz)
    if args.body == "smplx":
        return smplx_from_arguments(args)
    return load_body("anny") if args.body == "anny" or not args.checkpoint else None


def run(args: argparse.Namespace) -> int:
    body = _body(args)
    if args.checkpoint:
        from .checkpoint import load_checkpoint

        checkpoint = load_checkpoint(args.checkpoint, body=body)
        identity, config = checkpoint.body, checkpoint.config
        print(f"checkpoint: {args.checkpoint}")
        print(f"body: {identity.describe()}" + (" (matches the given body)" if body is not None else ""))
        print(f"dictionary: {checkpoint.dictionary.subjects} subjects x {checkpoint.dictionary.vertex_count} "
              f"vertices x {checkpoint.dictionary.geometry.shape[-1]} features (geometry + texture)")
        print(f"pca: {sorted(checkpoint.pca) or 'none'}; subject meshes: "
              f"{'yes' if checkpoint.subject_vertices is not None else 'no'}")
    else:
        from .checkpoint import BodyIdentity
        from .model import DecoderConfig

        config = DecoderConfig()
        print(f"body: {BodyIdentity.of(body).describe()}, {len(body.bone_names)} bones, "
              f"{len(body.query_faces())} faces in closest-point queries")
        print("dictionary: none (no checkpoint)")
    print(f"decoder config: {json.dumps(config.to_dict())}")
    return 0

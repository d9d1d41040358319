"""`python -m core info [--checkpoint P] [--body KIND]`: the body model, its vertex/face counts,
the dictionary size and the decoder config (of the checkpoint, else the defaults)."""
from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", help="an Editable Humans .safetensors checkpoint")
    parser.add_argument("--body", default=None, help="body kind to describe or check the checkpoint against "
                        "(default: the checkpoint's own record, else anny)")


def run(args: argparse.Namespace) -> int:
    from .body import load_body

    body = load_body(args.body or "anny") if args.body or not args.checkpoint else None
    if args.checkpoint:
        from .checkpoint import load_checkpoint

        checkpoint = load_checkpoint(args.checkpoint, body=body)
        identity, config = checkpoint.body, checkpoint.config
        print(f"checkpoint: {args.checkpoint}")
        print(f"body: {identity.describe()}" + (" (matches the given body)" if body is not None else ""))
        print(f"dictionary: {checkpoint.dictionary.subjects} subjects x {checkpoint.dictionary.vertex_count} "
              f"vertices x {config.feature_dim} features (geometry + texture)")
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

"""Shrink a trained checkpoint for shipping: keep the first K dictionary entries (avatars to start
from) with the PCA statistics of the whole dictionary (for sampling); dictionary and PCA are
quantised to int8, the entries' bodies stay float32.

    python scripts/export_model.py RUN/model.safetensors models/default.safetensors --entries 3
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from core.cli_types import at_least  # noqa: E402
from core.model import Dictionary  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path)
    parser.add_argument("target", type=Path)
    parser.add_argument("--entries", type=at_least(1), default=3,
                        help="dictionary entries to keep (default 3; New Avatar starts from one)")
    args = parser.parse_args()
    try:
        checkpoint = load_checkpoint(args.source)
    except CheckpointError as error:
        parser.error(str(error))
    if args.target.exists() and args.target.samefile(args.source):
        parser.error(f"the target {args.target} is the source file: its shrunk copy would replace it; give another "
                     f"target")
    if not checkpoint.pca:
        raise SystemExit(f"error: {args.source} has no PCA statistics (trained on < 2 subjects): sampling would not "
                         f"work")
    keep = min(args.entries, checkpoint.dictionary.subjects)
    dictionary = Dictionary(checkpoint.dictionary.geometry[:keep], checkpoint.dictionary.texture[:keep])
    bodies = checkpoint.subject_vertices[:keep] if checkpoint.subject_vertices is not None else None
    try:
        args.target.parent.mkdir(parents=True, exist_ok=True)
        save_checkpoint(args.target, replace(checkpoint, dictionary=dictionary, subject_vertices=bodies), compact=True)
    except (OSError, ValueError) as error:  # a folder or unwritable target, values int8 cannot hold
        raise SystemExit(f"error: {error}") from error
    print(f"{args.target}: {keep} of {checkpoint.dictionary.subjects} entries, "
          f"{args.target.stat().st_size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

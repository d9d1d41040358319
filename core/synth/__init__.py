"""Synthetic clothed, textured human scans (demo data, test fixtures, training data)."""
from .generate import SynthScan, generate_subject, write_dataset

__all__ = ["SynthScan", "generate_subject", "write_dataset"]

"""Session fixtures for core tests: a tiny synthetic dataset (1 subject x 2 poses, generated once
through the real `python -m core synth` command) that scan, ground-truth and later tests reuse."""
import os
from pathlib import Path

import pytest

# Seed 3 gives subject 3000: tight top (4 mm), shorts, hair with a bun - the offsets test uses that.
SYNTH_ARGS = ["--subjects", "1", "--poses", "2", "--seed", "3", "--faces", "20000", "--texture", "1024",
              "--spacing", "0.008"]


@pytest.fixture(scope="session")
def synth_args() -> list[str]:
    return list(SYNTH_ARGS)


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    from core.__main__ import main

    out = tmp_path_factory.mktemp("synth")
    assert main(["synth", "--out", str(out), *SYNTH_ARGS]) == 0
    return out


@pytest.fixture(scope="session")
def synth_records(synth_dir):
    from core.scan.layouts import open_dataset

    return list(open_dataset(synth_dir).records())


@pytest.fixture(scope="session")
def anny():
    from core.body import load_body

    return load_body("anny")


@pytest.fixture(autouse=True, scope="session")
def _cache_in_tmp(tmp_path_factory):
    # Ground-truth caches of tests never land in the user's cache.
    os.environ.setdefault("EDITABLE_HUMANS_CACHE", str(tmp_path_factory.mktemp("cache")))

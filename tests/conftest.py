"""Shared test fixtures: where the shared sample data lies, and skipping cleanly without it."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PSMNET_SHARED", REPO.parent / "shared"))
ZIND_SAMPLE = SHARED / "data" / "zind_sample_000"


@pytest.fixture(scope="session")
def zind_sample_dir() -> Path:
    """The real ZInD sample tour (read-only, evaluation and tests only); skips when absent."""
    if not (ZIND_SAMPLE / "zind_data.json").is_file():
        pytest.skip(f"shared ZInD sample tour not found at {ZIND_SAMPLE} (set PSMNET_SHARED to the shared/ folder)")
    return ZIND_SAMPLE


@pytest.fixture(autouse=True)
def _single_torch_thread():
    """One torch thread per test: the tests run tiny models, where a second spinning thread only costs time."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory) -> Path:
    """A randomly initialised tiny PSMNet checkpoint (seed 0)."""
    from psmnet_core.checkpoint import save_checkpoint
    from psmnet_core.model import PSMNet, PSMNetConfig

    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny()
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, cfg.to_dict(), PSMNet(cfg).state_dict(), {"steps": 0, "data": "random init"})
    return path


@pytest.fixture(scope="session")
def toy_set(tmp_path_factory) -> Path:
    """A pair cache of five analytic toy rooms (test seeds 2,000,000..), for the evaluation tests."""
    from psmnet_core.datasets.synthetic import cache_path, write_cached_record
    from psmnet_core.datasets.toy import toy_pair

    d = tmp_path_factory.mktemp("toyset")
    for s in range(5):
        write_cached_record(cache_path(d, s), toy_pair(2_000_000 + s, 128))
    return d


@pytest.fixture(scope="session")
def shipped_onnx(tmp_path_factory) -> Path:
    """The shipped PSMNet exported once to ONNX (the export itself checks ORT against PyTorch on a synthetic pair)."""
    from psmnet_core.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("onnx") / "shipped"
    res = export_onnx(None, out)
    assert max(res["max_abs_diff"].values()) < 1e-3
    return out

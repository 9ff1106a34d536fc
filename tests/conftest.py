"""Shared fixtures. Tests that need ../shared skip with a reason when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("VFE_SHARED", REPO.parent / "shared"))
MODELNET_DEV = SHARED / "data" / "modelnet10-dev"


@pytest.fixture(scope="session")
def modelnet_root() -> Path:
    if not (MODELNET_DEV / "MANIFEST.tsv").is_file():
        pytest.skip(f"ModelNet10 dev data not found at {MODELNET_DEV} (set VFE_SHARED to the shared folder)")
    return MODELNET_DEV


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A randomly initialised VFE checkpoint of the ModelNet10 classes (mechanics tests only)."""
    import torch

    from vfe.catalogue import MODELNET10_CLASSES
    from vfe.checkpoint import save_checkpoint
    from vfe.model import VFE, VFEConfig

    torch.manual_seed(0)
    cfg = VFEConfig(z_class=4, z_instance=4, z_viewpoint=2, z_translation=2, n_classes=10, n_instances=3,
                    n_viewpoints=12, n_translations=25, enc_channels=(4, 4, 8, 8, 8, 8, 8, 8, 16), enc_hidden=32,
                    dec_hidden=32, dec_start_channels=16, dec_channels=(8, 8, 8, 8, 8, 8, 4, 4, 1), dropout=0.0,
                    prior_hidden=16)
    model = VFE(cfg).eval()
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, {"model": model.state_dict(), "model_config": cfg.to_dict(),
                           "meta": {"classes": list(MODELNET10_CLASSES), "grid": 32, "views": 12}})
    return path

"""Shared fixtures: a tiny analytic sphere dataset and one model trained on it with the test preset."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from n3dr.nerf.config import NerfConfig
from n3dr.nerf.data import load_dataset_dir
from n3dr.nerf.synthetic import write_sphere_dataset


@pytest.fixture(scope="session")
def sphere_dir(tmp_path_factory) -> Path:
    return write_sphere_dataset(tmp_path_factory.mktemp("sphere"), n_train=8, n_test=2, width_px=24, height_px=24)


@pytest.fixture(scope="session")
def trained_sphere(sphere_dir, tmp_path_factory):
    """The test preset trained (exact poses, camera refinement off) on the 8-view sphere."""
    from n3dr.nerf.trainer import Trainer

    torch.set_num_threads(1)
    splits = load_dataset_dir(sphere_dir)
    cfg = NerfConfig(preset="test", camera_opt="off", threads=1)
    tr = Trainer(splits.train, cfg, tmp_path_factory.mktemp("run"))
    summary = tr.train()
    tr.model.eval()
    return tr, splits, summary

"""Progress bars (``tqdm.auto``): shown on a terminal, never with ``quiet``, never off rank 0, and
nothing at all when stderr is a log file or pytest's capture."""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest
import torch

from warpshape.datasets import load
from warpshape.datasets.smal import _chunked

TINY = dict(num_shapes=6, num_poses=4, vertices=500, test_fraction=0.34)


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _zeros(b, t):
    return np.zeros((len(b), 2, 3), dtype=np.float32)


def test_dataset_bars_follow_quiet(monkeypatch, capsys):
    rows = np.zeros((130, 1))
    _chunked(_zeros, rows, rows, "posing", quiet=None)  # pytest's capture is not a terminal
    _chunked(_zeros, rows, rows, "posing", quiet=True)
    assert capsys.readouterr().err == ""
    _chunked(_zeros, rows, rows, "posing", quiet=False)
    err = capsys.readouterr().err
    assert "posing" in err and "130/130" in err
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    _chunked(_zeros, rows, rows, "posing", quiet=None)  # on a terminal: shown
    _chunked(_zeros, rows, rows, None, quiet=False)  # no label (a dataset's generate()): never
    assert terminal.getvalue().count("posing") >= 1 and terminal.getvalue().count("130/130") == 1


@pytest.mark.parametrize("quiet, rank, shown", [(False, 0, True), (True, 0, False), (False, 1, False)])
def test_training_bar_only_on_rank_0_and_not_quiet(monkeypatch, tmp_path, quiet, rank, shown):
    from warpshape.model import ModelConfig, ShapePoseAutoencoder
    from warpshape.train.trainer import TrainConfig, Trainer

    train = load("smal", split="train", quiet=True, **TINY)
    cfg = ModelConfig(shape_dim=2, pose_dim=2, shape_channels=(4, 4), pose_channels=(4, 4),
                      decoder_channels=(4, 4), factors=(4, 4), hops=(1, 1), dilation=(1, 1))
    torch.manual_seed(0)
    model = ShapePoseAutoencoder(train.vertices.mean(0), train.faces, cfg)
    t = Trainer(model, train, None, TrainConfig(epochs=1, batch_size=8, variant="no-self-consistency"),
                tmp_path, device="cpu", quiet=quiet)
    t.rank = rank  # what a torchrun worker other than the first sees
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    t.train_epoch()
    assert ("epoch 1/1" in terminal.getvalue()) == shown, terminal.getvalue()

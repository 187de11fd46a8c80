"""Checks every trainer here must pass (shared by the test_hivt and test_densetnt files)."""

from dataclasses import replace

import pytest
import torch


def assert_resumes_exactly(train, cfg, samples, tmp_path, opts) -> None:
    """A run stopped after one step and resumed ends with the weights of an uninterrupted one,
    and a resume under other options is refused."""
    train(cfg, samples, tmp_path / "full", opts, progress=False)
    first = train(cfg, samples, tmp_path / "split", replace(opts, max_minutes=1e-9), progress=False)
    assert first["steps"] == 1 and first["stopped_for_time"]
    assert train(cfg, samples, tmp_path / "split", opts, progress=False)["steps"] == opts.steps
    full = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)["model"]
    split = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(full[k], split[k]) for k in full)
    with pytest.raises(ValueError, match="another config"):
        train(cfg, samples, tmp_path / "split", replace(opts, lr=opts.lr * 2), progress=False)

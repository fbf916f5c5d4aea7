"""GRASP_DEVICE resolution."""

from __future__ import annotations

import pytest
import torch

from service.core.device import resolve_device


def test_auto_takes_the_gpu_only_when_present():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device("CPU").type == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_asking_for_a_missing_gpu_fails_clearly():
    with pytest.raises(ValueError, match="no CUDA device"):
        resolve_device("cuda")

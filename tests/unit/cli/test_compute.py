"""The CLI's computation setup: torch threads from the settings, the CPU model bundle."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from service.cli.compute import load_cpu_bundle, set_torch_threads
from service.settings import Settings


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize(("env", "expected"), [(None, 1), ("2", 2), ("0", 1)])
def test_torch_threads_follow_the_settings(monkeypatch, restore_threads, env, expected):
    if env is None:
        monkeypatch.delenv("GRASP_TORCH_THREADS", raising=False)
    else:
        monkeypatch.setenv("GRASP_TORCH_THREADS", env)
    set_torch_threads()
    assert torch.get_num_threads() == expected


def test_an_explicit_thread_count_wins(monkeypatch, restore_threads):
    monkeypatch.setenv("GRASP_TORCH_THREADS", "2")
    set_torch_threads(1)
    assert torch.get_num_threads() == 1


def test_the_cpu_bundle_uses_the_settings_model_dir_and_threads(monkeypatch, tmp_path):
    from service.core.bundle import ModelBundle

    calls = []
    monkeypatch.setattr(ModelBundle, "load", classmethod(lambda cls, **kw: calls.append(kw) or "bundle"))
    settings = Settings(model_dir=tmp_path, torch_threads=3)
    assert load_cpu_bundle(settings) == "bundle"
    assert calls == [{"device": "cpu", "model_dir": Path(tmp_path), "torch_threads": 3}]

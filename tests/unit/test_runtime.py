"""service/runtime.py: a worker's bundle as the settings say (disk cache, scene bound, lean networks) and the
whole-body warm-up that makes its first job find everything loaded."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest

from service.core.bundle import ModelBundle
from service.core.cache import DiskCache
from service.runtime import bundle_loader_for, cache_dir, prepare_inference, warm_up_wholebody
from service.settings import Settings


def test_the_worker_factory_carries_the_caches_and_the_warm_up_choice(tmp_path):
    settings = Settings(data_dir=tmp_path, disk_cache_mb=8, scene_cache_mb=16, worker_warm_up=False)
    factory = bundle_loader_for(settings)
    assert cache_dir(settings) == str(tmp_path / "cache")
    assert factory.args[4:] == (str(tmp_path / "cache"), 8, False, 16)
    assert bundle_loader_for(Settings(data_dir=tmp_path), wholebody=False).args[6] is False
    assert cache_dir(Settings(data_dir=tmp_path, disk_cache_mb=0)) is None
    bundle = factory()
    assert isinstance(bundle.disk_cache, DiskCache) and bundle.disk_cache.max_bytes == 8 << 20
    assert bundle.inference_only and bundle.scene_cache.max_bytes == 16 << 20


def test_the_inference_side_is_prepared_once_whoever_asks_first():
    bundle = ModelBundle.load(device="cpu", torch_threads=1, defer_torch=True)
    assert not bundle.torch_loaded and bundle.device_setting == "cpu"
    with ThreadPoolExecutor(4) as pool:
        seconds = list(pool.map(lambda _: prepare_inference(bundle), range(4)))
    assert bundle.torch_loaded and bundle.device == "cpu"
    assert len(set(seconds)) == 1 and seconds[0] > 0  # one preparation; the others waited for it
    assert prepare_inference(bundle) == seconds[0]


def test_the_whole_body_warm_up_runs_the_pipeline_once(bundle):
    seconds = warm_up_wholebody(bundle, iterations=1)
    assert seconds is not None and seconds > 0
    assert {"cgrasp", "refinenet", "creach"} <= set(bundle._networks)


def test_a_failed_warm_up_is_logged_not_raised(caplog):
    class Broken:
        pass

    assert warm_up_wholebody(Broken()) is None
    assert "warming the whole-body path failed" in caplog.text


def test_the_cache_and_warm_up_settings_come_from_the_environment(monkeypatch, tmp_path):
    import pydantic

    for name in ("GRASP_DISK_CACHE_MB", "GRASP_SCENE_CACHE_MB", "GRASP_WORKER_WARM_UP"):
        monkeypatch.delenv(name, raising=False)
    defaults = Settings(data_dir=tmp_path)
    assert (defaults.disk_cache_mb, defaults.scene_cache_mb, defaults.worker_warm_up) == (2048, 64, True)
    monkeypatch.setenv("GRASP_DISK_CACHE_MB", "0")
    monkeypatch.setenv("GRASP_SCENE_CACHE_MB", "5")
    monkeypatch.setenv("GRASP_WORKER_WARM_UP", "false")
    settings = Settings(data_dir=tmp_path)
    assert (settings.disk_cache_mb, settings.scene_cache_mb, settings.worker_warm_up) == (0, 5, False)
    assert cache_dir(settings) is None  # 0 MiB: no disk cache at all
    assert bundle_loader_for(settings).args[4:] == (None, 0, False, 5)
    monkeypatch.setenv("GRASP_SCENE_CACHE_MB", "-1")
    with pytest.raises(pydantic.ValidationError):
        Settings(data_dir=tmp_path)

"""The use-case layer: the rules every use case shares, and the job registry that worker processes resolve."""

from __future__ import annotations

import pytest

from service.core.bundle import ModelBundle
from service.core.errors import CoreError
from service.jobs.worker import JobFailed, load_handler
from service.schemas.common import SEED_MAX
from service.usecases import common, wholebody
from service.usecases.jobs import JOB_KINDS


def test_every_job_kind_resolves_and_the_route_submits_a_registered_one():
    """Specs are imported only inside worker processes, so a wrong one would surface as jobs that never run."""
    from service.api.routers import wholebody as route

    handlers = {kind: load_handler(spec) for kind, spec in JOB_KINDS.items()}
    assert handlers[route.KIND] is wholebody.wholebody_job


def test_a_core_error_in_a_job_fails_it_with_its_code():
    """A stored request whose object is degenerate: the handler reports the core's code, message and field."""
    flat = {"vertices": [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], "faces": [[0, 1, 2]]}
    box = {"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], "faces": [[0, 2, 1], [0, 1, 3], [0, 3, 2],
                                                                          [1, 2, 3]]}
    stages = []

    class Ctx:
        job_id, bundle = "0123abcd" * 4, ModelBundle()  # (nothing loaded: the job fails before it needs a model)

        @staticmethod
        def progress(stage: str, iteration: int, total: int) -> None:
            stages.append(stage)

    with pytest.raises(JobFailed) as failed:
        wholebody.wholebody_job({"object": {"mesh": flat}, "receptacle": {"mesh": box}}, Ctx())
    assert failed.value.code == "degenerate_mesh" and failed.value.details == {"field": "object.mesh"}
    assert isinstance(failed.value.__cause__, CoreError) and stages == ["preparing"]


def test_seeds_and_sample_limits():
    assert common.request_seed(5) == 5 and common.request_seed(0) == 0
    assert all(0 <= common.request_seed(None) <= SEED_MAX for _ in range(100))
    assert common.job_seed(None, "ff00ff00aa") == 0xFF00FF00 and common.job_seed(7, "ff00ff00aa") == 7
    common.check_num_samples(4, 4)
    with pytest.raises(CoreError) as err:
        common.check_num_samples(5, 4)
    assert (err.value.code, err.value.field, err.value.message) == ("too_many_samples", "num_samples",
                                                                    "num_samples is 5; the limit is 4")


def test_models_used_lists_the_named_networks_and_body_assets_in_the_bundle_order():
    assets = [{"id": i, "kind": k, "provenance": "standin", "sha256": {}, "path": "x"} for i, k in (
        ("smplx-neutral", "body"), ("mano-right", "hand"), ("standin-cgrasp", "network"),
        ("standin-cgrasp-baseline", "network"), ("official-creach", "network"), ("standin-refinenet", "network"))]

    class Bundle:
        @staticmethod
        def describe() -> list[dict]:
            return assets

    ids = [m["id"] for m in common.models_used(Bundle(), ("creach", "cgrasp"), {"smplx-neutral"})]
    assert ids == ["smplx-neutral", "standin-cgrasp", "official-creach"]
    assert set(common.models_used(Bundle(), ("creach",), ())[0]) == {"id", "kind", "provenance", "sha256"}


def test_a_restarted_api_finds_the_reachability_verdict_on_disk_and_builds_no_scene(tmp_path):
    """The submission check stores that a scene was reachable; another bundle on the same disk cache (a restarted
    API) accepts the same request without building its obstacle scene, and stores the same job; an unreachable
    scene is still refused and leaves no verdict."""
    from service.core.cache import DiskCache
    from service.core.errors import Unreachable
    from service.procedural import scenes
    from service.schemas.wholebody import WholeBodyRequest
    from service.usecases.common import STORED_LIMITS

    def mesh(m) -> dict:
        return {"vertices": m.vertices.tolist(), "faces": m.faces.tolist()}

    body = {"object": {"mesh": mesh(scenes.place(scenes.cup(), 0.0, -0.2, 0.75))},
            "receptacle": {"mesh": mesh(scenes.table())}, "hand": "right", "seed": 1}
    req = WholeBodyRequest.model_validate(body)
    stored = []
    for _ in range(2):
        bundle = ModelBundle.load(disk_cache=DiskCache(tmp_path), defer_torch=True)
        stored.append(wholebody.check_submission(req, bundle, limits=STORED_LIMITS, max_samples=4))
        built = len(bundle.scene_cache)
    assert built == 0 and stored[0] == stored[1]
    assert len(list((tmp_path).rglob(f"{wholebody.REACHABLE_KIND}/*.npz"))) == 1

    boxed = WholeBodyRequest.model_validate({**body, "obstacles": [mesh(scenes.box((0.4, 0.4, 0.4), (0, -0.2, 0.8)))]})
    bundle = ModelBundle.load(disk_cache=DiskCache(tmp_path), defer_torch=True)
    with pytest.raises(Unreachable):
        wholebody.check_submission(boxed, bundle, limits=STORED_LIMITS, max_samples=4)
    assert len(list((tmp_path).rglob(f"{wholebody.REACHABLE_KIND}/*.npz"))) == 1

"""A Python client of the service's HTTP API (httpx), sync and async: typed calls for every endpoint, whole-body jobs
with waiting, progress callbacks and cancellation, meshes from trimesh objects or files.

    from service.client import GraspClient
    with GraspClient("http://127.0.0.1:8000") as client:
        job = client.wholebody(obj, shelf, hand="right", on_progress=print)
        open("avatar.glb", "wb").write(client.avatar_glb(job.job_id))
"""

from service.client.aio import AsyncGraspClient
from service.client.calls import JobEvent
from service.client.errors import GraspServiceError, JobNotSucceeded, JobTimeout
from service.client.meshes import MeshLike, mesh_in
from service.client.sync import GraspClient

__all__ = ["AsyncGraspClient", "GraspClient", "GraspServiceError", "JobEvent", "JobNotSucceeded", "JobTimeout",
           "MeshLike", "mesh_in"]

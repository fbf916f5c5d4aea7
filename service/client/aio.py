"""The asyncio client (``httpx.AsyncClient``): the same calls as :class:`~service.client.sync.GraspClient`."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import Any

import httpx

from service.client import calls
from service.client.calls import FINAL, Call, JobEvent
from service.client.errors import JobNotSucceeded, JobTimeout
from service.client.meshes import MeshLike
from service.schemas.grasp import GraspResponse
from service.schemas.jobs import JobAccepted, JobList, JobOut
from service.schemas.reaching_body import ReachingBodyResponse
from service.schemas.reaching_field import ReachingFieldResponse
from service.schemas.samples import SampleList

Progress = Callable[[JobEvent], Awaitable[None] | None]


class AsyncGraspClient:
    """The service at ``base_url``, asynchronously; ``api_key`` as for the sync client. Pass ``http`` to use a ready
    ``httpx.AsyncClient``; the client is an async context manager."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, api_key: str | None = None,
                 timeout: float = 60.0, http: httpx.AsyncClient | None = None) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = http or httpx.AsyncClient(base_url=base_url, timeout=timeout)
        self.http.headers.update(headers)
        self._owned = http is None

    async def close(self) -> None:
        if self._owned:
            await self.http.aclose()

    async def __aenter__(self) -> AsyncGraspClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def request(self, method: str, path: str, *, json: Any = None, **kwargs: Any) -> httpx.Response:
        """Any request, its answer as it came (no status check): for load tests and endpoints not wrapped here."""
        return await self.http.request(method, path, json=json, **kwargs)

    async def send(self, call: Call) -> Any:
        r = await self.http.request(call.method, call.path, params=call.params or None, json=call.json,
                              headers=call.headers or None)
        return call.parse(calls.check(r))

    # --- service ---
    async def healthz(self) -> dict:
        return await self.send(calls.healthz())

    async def readyz(self) -> dict:
        return await self.send(calls.readyz())

    async def models(self) -> dict:
        return await self.send(calls.models())

    async def metrics(self) -> str:
        return await self.send(calls.metrics())

    async def openapi(self) -> dict:
        return await self.send(calls.openapi())

    # --- the stages ---
    async def reaching_field(self, obj: MeshLike, receptacle: MeshLike | None = None, *, hand: str = "right",
                       num_samples: int = 1, seed: int | None = None, object_pose: dict | None = None,
                       obstacles: Sequence[MeshLike] = (), **extra: Any) -> ReachingFieldResponse:
        """``POST /v1/reaching-field``; ``extra`` passes further request fields (``return_field``, ``checks``)."""
        return await self.send(calls.reaching_field(obj, receptacle, hand=hand, num_samples=num_samples, seed=seed,
                                              object_pose=object_pose, obstacles=obstacles, extra=extra))

    async def grasp(self, obj: MeshLike, *, receptacle: MeshLike | None = None, hand: str = "right",
              approach_direction: Sequence[float] | None = None, num_samples: int = 1, seed: int | None = None,
              object_pose: dict | None = None, **extra: Any) -> GraspResponse:
        """``POST /v1/grasp``; ``extra`` passes further request fields (``refine``)."""
        return await self.send(calls.grasp(obj, receptacle=receptacle, hand=hand, approach_direction=approach_direction,
                                     num_samples=num_samples, seed=seed, object_pose=object_pose, extra=extra))

    async def reaching_body(self, target: Sequence[float], approach_direction: Sequence[float], *, hand: str = "right",
                      num_samples: int = 1, seed: int | None = None, **extra: Any) -> ReachingBodyResponse:
        """``POST /v1/reaching-body``; ``extra`` passes further request fields (``gender``, ``betas``)."""
        return await self.send(calls.reaching_body(target, approach_direction, hand=hand, num_samples=num_samples,
                                             seed=seed, extra=extra))

    # --- whole-body jobs ---
    async def submit_wholebody(self, obj: MeshLike, receptacle: MeshLike, *, hand: str = "right", num_samples: int = 1,
                         seed: int | None = None, profile: str = "fast", max_iterations: int | None = None,
                         object_pose: dict | None = None, obstacles: Sequence[MeshLike] = (), wait_s: float = 0.0,
                         idempotency_key: str | None = None, **extra: Any) -> JobAccepted | JobOut:
        """``POST /v1/wholebody``: the accepted job (or the finished one, if it ended within ``wait_s``)."""
        return await self.send(calls.submit_wholebody(
            obj, receptacle, hand=hand, num_samples=num_samples, seed=seed, profile=profile,
            max_iterations=max_iterations, object_pose=object_pose, obstacles=obstacles, wait_s=wait_s,
            idempotency_key=idempotency_key, extra=extra))

    async def submit(self, request: dict, *, idempotency_key: str | None = None) -> JobAccepted | JobOut:
        """``POST /v1/wholebody`` with a ready request body (e.g. :meth:`sample`'s)."""
        return await self.send(calls.submit_request(request, idempotency_key))

    async def wholebody(self, obj: MeshLike, receptacle: MeshLike, *, timeout_s: float = 600.0,
                  on_progress: Progress | None = None, cancel_on_timeout: bool = True, **submit: Any) -> JobOut:
        """Submit a whole-body job and :meth:`wait` for it: the succeeded job (with its result)."""
        accepted = await self.submit_wholebody(obj, receptacle, **submit)
        return await self.wait(accepted.job_id, timeout_s=timeout_s, on_progress=on_progress,
                         cancel_on_timeout=cancel_on_timeout)

    async def job(self, job_id: str) -> JobOut:
        return await self.send(calls.job(job_id))

    async def jobs(self, status: str | None = None, limit: int = 50) -> JobList:
        return await self.send(calls.jobs(status, limit))

    async def cancel(self, job_id: str) -> JobOut:
        """``DELETE /v1/jobs/{id}``: queued jobs stop at once, running ones at their next iteration."""
        return await self.send(calls.cancel(job_id))

    async def events(self, job_id: str, timeout_s: float | None = None) -> AsyncIterator[JobEvent]:
        """The job's server-sent events, up to and including the final ``status`` event."""
        reader = calls.EventReader()
        async with self.http.stream("GET", calls.events_path(job_id),
                                    timeout=httpx.Timeout(timeout_s, connect=10.0)) as r:
            if not r.is_success:
                await r.aread()
                calls.check(r)
            async for line in r.aiter_lines():
                event = reader.feed(line)
                if event is not None:
                    yield event
                    if event.event == "status":
                        return

    async def wait(self, job_id: str, *, timeout_s: float = 600.0, on_progress: Progress | None = None,
             cancel_on_timeout: bool = True) -> JobOut:
        """Follow the job's events until it ends; ``on_progress(event)`` for each. Returns the succeeded job;
        raises :class:`JobNotSucceeded` (failed, cancelled) or :class:`JobTimeout` (cancelling the job first when
        ``cancel_on_timeout``). An exception from ``on_progress`` (or the task's cancellation) cancels the job and
        propagates."""
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                try:
                    async for event in self.events(job_id, timeout_s=max(1.0, deadline - time.monotonic())):
                        if on_progress is not None:
                            done = on_progress(event)
                            if asyncio.iscoroutine(done):
                                await done
                        if event.event == "status" or time.monotonic() >= deadline:
                            break
                except httpx.ReadTimeout:
                    break
                job = await self.job(job_id)
                if job.status in FINAL:
                    if job.status != "succeeded":
                        raise JobNotSucceeded(job)
                    return job
        except (KeyboardInterrupt, asyncio.CancelledError, Exception) as exc:
            if not isinstance(exc, JobNotSucceeded | httpx.HTTPError):
                await self._cancel_quietly(job_id)
            raise
        if cancel_on_timeout:
            await self._cancel_quietly(job_id)
        raise JobTimeout(job_id, timeout_s, cancel_on_timeout)

    async def _cancel_quietly(self, job_id: str) -> None:
        with contextlib.suppress(Exception):  # already finished, or the service is gone: nothing to undo
            await self.cancel(job_id)

    # --- scene files ---
    async def scene_glb(self, job_id: str, sample: int = 0, *, rigged: bool = False, influences: int = 8) -> bytes:
        return await self.send(calls.scene_glb(job_id, sample, rigged, influences))

    async def avatar_glb(self, job_id: str, sample: int = 0, *, influences: int = 8) -> bytes:
        """The rigged, animated avatar (glTF binary); ``influences=4`` for engines that take no more."""
        return await self.send(calls.avatar_glb(job_id, sample, influences))

    async def preview_png(self, job_id: str, sample: int = 0, *, size: int = 320) -> bytes:
        return await self.send(calls.preview_png(job_id, sample, size))

    # --- samples ---
    async def samples(self) -> SampleList:
        return await self.send(calls.samples())

    async def sample(self, name: str) -> dict:
        """A bundled sample scene as a whole-body request body, ready for :meth:`submit`."""
        return await self.send(calls.sample(name))

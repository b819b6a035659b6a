"""The asyncio client over ``grpc.aio``: the same calls and the same failover route as
``ride_client.client.RideClient``.

    async with AsyncRideClient("a:50051,b:50051") as client:
        route = await client.stream_route(NewSession("room", K, 640, 480), frames)  # sync or async iterable
        async for res in route:
            ...
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Iterable

import grpc
from grpc import aio

from ride_client._gen import ride_pb2 as pb
from ride_client.client import NewSession, _Client, _RouteStream, classify
from ride_client.errors import FailoverError, RemoteError, SessionLostError, remote_error
from ride_client.frames import Frame
from ride_client.results import Result, SessionInfo, info_from_proto, result_from_proto
from ride_client.route import backoff_s


class AsyncRideClient(_Client):
    """``RideClient`` on asyncio (arguments and counters as there). Create it inside the running
    event loop that uses it."""

    _insecure_channel = staticmethod(aio.insecure_channel)
    _secure_channel = staticmethod(aio.secure_channel)

    async def close(self) -> None:
        for ch in self._channels.values():
            await ch.close()
        self._channels.clear()

    async def __aenter__(self) -> AsyncRideClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _call(self, method: str, request):
        try:
            return await getattr(self._stub(), method)(request, timeout=self.timeout_s, metadata=self.metadata)
        except grpc.RpcError as e:
            raise remote_error(e) from None

    async def _sleep(self, attempt: int, hint_ms: int | None) -> None:
        await asyncio.sleep(
            backoff_s(attempt, hint_ms, initial_s=self.backoff_initial_s, max_s=self.backoff_max_s, rng=self._rng)
        )

    async def _on_any_endpoint(self, method: str, request):
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.reconnect_timeout_s
        attempt = 0
        while True:
            try:
                return await self._call(method, request)
            except RemoteError as e:
                if e.code != "UNAVAILABLE" or loop.time() >= deadline:
                    raise
                self.next_endpoint()
                await self._sleep(attempt, e.retry_after_ms)
                attempt += 1

    async def create_session(self, spec: NewSession) -> SessionInfo:
        return info_from_proto(await self._on_any_endpoint("CreateSession", spec.to_proto()))

    async def get_session(self, session_id: str) -> SessionInfo:
        return info_from_proto(await self._on_any_endpoint("GetSession", pb.GetSessionRequest(session_id=session_id)))

    async def close_session(self, session_id: str) -> SessionInfo:
        return info_from_proto(
            await self._on_any_endpoint("CloseSession", pb.CloseSessionRequest(session_id=session_id))
        )

    async def resume_session(self, session_id: str, hint_ms: int | None = None) -> SessionInfo:
        """As ``RideClient.resume_session``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.reconnect_timeout_s
        req = pb.ResumeSessionRequest(session_id=session_id)
        attempt = 0
        while True:
            if hint_ms is not None or attempt:
                await self._sleep(attempt, hint_ms)
            try:
                return info_from_proto(await self._call("ResumeSession", req))
            except RemoteError as e:
                kind = classify(e)
                if kind == "lost":
                    raise SessionLostError(e.code, e.details) from None
                if kind == "fatal":
                    raise
                if loop.time() >= deadline:
                    raise FailoverError(e.code, f"no replica resumed session {session_id}: {e.details}") from None
                if e.code != "FAILED_PRECONDITION":
                    self.next_endpoint()
                hint_ms = e.retry_after_ms
                attempt += 1

    async def stream_route(
        self,
        session: str | NewSession,
        frames: Iterable | AsyncIterator,
        *,
        window: int | None = None,
        result_timeout_s: float | None = None,
    ) -> AsyncRouteStream:
        """As ``RideClient.stream_route``; ``frames`` may also be an async iterable."""
        info = (
            await self.create_session(session)
            if isinstance(session, NewSession)
            else await self.resume_session(session)
        )
        return AsyncRouteStream(
            self,
            info,
            frames,
            window=self.window if window is None else window,
            result_timeout_s=self.result_timeout_s if result_timeout_s is None else result_timeout_s,
        )


class AsyncRouteStream(_RouteStream):
    """``RouteStream`` for ``async for``."""

    def __aiter__(self) -> AsyncIterator[Result]:
        if self._started:
            raise RuntimeError("an AsyncRouteStream is iterated once")
        self._started = True
        return self._run()

    async def _run(self) -> AsyncIterator[Result]:
        c, route = self.client, self.route
        if hasattr(self._frames, "__anext__") or hasattr(self._frames, "__aiter__"):
            source = aiter(self._frames)

            async def pull():
                return await anext(source)
        else:
            sync_source = iter(self._frames)

            async def pull():
                try:
                    return next(sync_source)
                except StopIteration:
                    raise StopAsyncIteration from None

        loop = asyncio.get_running_loop()
        exhausted = False
        failing_since: float | None = None
        hint_ms: int | None = None
        need_resume = False
        while True:
            if need_resume:
                info = await c.resume_session(self.session_id, hint_ms)
                self.replica = info.replica
                route.resume(info.frames_processed)
            call = c._stub().StreamFrames(metadata=c.metadata)
            half_closed = False
            failure: RemoteError | None = None
            before = (route.frames_sent, route.resends, route.duplicates)
            try:
                while failure is None:
                    try:
                        while True:
                            if route.wants_frame and not exhausted:
                                try:
                                    route.add(Frame.of(await pull()))
                                except StopAsyncIteration:
                                    exhausted = True
                            k = route.next_send()
                            if k is None:
                                break
                            await call.write(k.frame.to_proto(self.session_id))
                        if exhausted and route.all_sent and not half_closed:
                            await call.done_writing()
                            half_closed = True
                        msg = await asyncio.wait_for(call.read(), self.result_timeout_s)
                    except TimeoutError:
                        failure = RemoteError("DEADLINE_EXCEEDED", f"no answer within {self.result_timeout_s:g} s")
                        continue
                    except grpc.RpcError as e:
                        failure = remote_error(e)
                        continue
                    except asyncio.InvalidStateError:  # written to a call that had ended
                        failure = RemoteError("UNAVAILABLE", "the stream ended while frames were being sent")
                        continue
                    if msg is aio.EOF:
                        if exhausted and route.done:
                            return
                        # the stream ended: its status says why (OK but early is a failure too)
                        code = await call.code()
                        failure = RemoteError(
                            code.name if code != grpc.StatusCode.OK else "UNAVAILABLE",
                            (await call.details()) or "the server ended the stream before answering every frame",
                        )
                        continue
                    res = result_from_proto(msg)
                    fresh = route.on_result(res.index, res.depth_sha256, res.durable_frames, res.replayed)
                    failing_since = None
                    if fresh:
                        self._account(before)
                        before = (route.frames_sent, route.resends, route.duplicates)
                        yield res
            finally:
                call.cancel()
                self._account(before)
            kind = classify(failure)
            if kind == "lost":
                raise SessionLostError(failure.code, failure.details)
            if kind == "fatal":
                raise failure
            now = loop.time()
            failing_since = failing_since or now
            if now - failing_since > c.reconnect_timeout_s:
                raise FailoverError(failure.code, f"session {self.session_id}: {failure.details}")
            self.failovers += 1
            c.failovers += 1
            route.stream_lost()
            if failure.code != "FAILED_PRECONDITION":
                c.next_endpoint()
            hint_ms = failure.retry_after_ms
            need_resume = True

    def _account(self, before: tuple[int, int, int]) -> None:
        c, r = self.client, self.route
        c.frames_sent += r.frames_sent - before[0]
        c.resends += r.resends - before[1]
        c.duplicates += r.duplicates - before[2]

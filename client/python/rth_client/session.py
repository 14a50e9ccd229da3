"""A streaming session: one StreamSteps call per episode, with steps submitted
without waiting, so a controller can overlap the round trip of the next frame
with executing the current action.

    with StreamingSession(client, "robot-1", task, episode_id="ep0") as s:
        pending = s.submit(frame)        # returns at once
        ...execute the previous action while the server works...
        result = pending.result()        # a StepResult

Responses arrive in submission order (the server answers a stream's steps one
by one); an error status fails the pending steps and ends the stream.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from concurrent.futures import Future

from .client import RthClient, step_request, step_result

_END = object()


class StreamingSession:
    def __init__(self, client: RthClient, session_id: str, task: str, episode_id: str = "", mode: str | None = None, period: int = 0):
        self.client = client
        self.session_id, self.task, self.episode_id = session_id, task, episode_id
        self.mode, self.period = mode, period
        self._requests: queue.Queue = queue.Queue()
        self._pending: deque[tuple[Future, float]] = deque()
        self._lock = threading.Lock()
        self._closed = False
        self._call = client.stub.StreamSteps(self._request_iter(), metadata=client.session_metadata(session_id))
        self._reader = threading.Thread(target=self._read, name=f"rth-stream-{session_id}", daemon=True)
        self._reader.start()

    def _request_iter(self):
        while True:
            item = self._requests.get()
            if item is _END:
                return
            yield item

    def _read(self):
        try:
            for response in self._call:
                now = time.perf_counter()
                with self._lock:
                    future, sent = self._pending.popleft()
                self.client.remember(response)
                result = step_result(response)
                result.client_ms = (now - sent) * 1e3
                future.set_result(result)
        except Exception as e:  # grpc.RpcError, or the channel closing
            self._fail(e)
        else:
            self._fail(RuntimeError("the server ended the stream"))

    def _fail(self, error: Exception):
        with self._lock:
            self._closed = True
            pending, self._pending = list(self._pending), deque()
        for future, _ in pending:
            if not future.done():
                future.set_exception(error)

    def submit(self, frame, state=None, operator_action=None) -> Future:
        """Queues a step for `frame` and the robot `state` it was taken in
        (validated here) and returns a Future of its StepResult.
        `operator_action`: a teleoperator's action for this step, recorded."""
        request = self.client.with_resume(
            step_request(frame, self.task, self.session_id, self.episode_id, self.mode, self.period, state, operator_action)
        )
        future: Future = Future()
        with self._lock:
            if self._closed:
                raise RuntimeError(f"session {self.session_id}: the stream is closed")
            self._pending.append((future, time.perf_counter()))
            self._requests.put(request)
        return future

    def step(self, frame, state=None, timeout: float | None = None):
        """submit() and wait."""
        return self.submit(frame, state).result(timeout if timeout is not None else self.client.timeout)

    def close(self):
        """Ends the stream after the submitted steps are answered."""
        self._requests.put(_END)
        self._reader.join(timeout=self.client.timeout)
        if self._reader.is_alive():
            self._call.cancel()
            self._reader.join()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

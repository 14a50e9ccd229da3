"""A typed Python client for the rth gRPC API."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np

from . import stubs

pb, pb_grpc = stubs.load()

MODES = {
    "async": pb.QUERYING_MODE_ASYNC,
    "sync": pb.QUERYING_MODE_SYNC,
    "fixed_frequency": pb.QUERYING_MODE_FIXED_FREQUENCY,
    "flat": pb.QUERYING_MODE_FLAT,
}


def default_mode(info) -> str:
    """The mode a step that names none runs in, from `model_info()`: sync for a
    checkpoint trained with `--motion-target current`, else async (also from a
    server too old to say)."""
    names = {number: name for name, number in MODES.items()}
    return names.get(info.default_mode, "async")


@dataclass
class StepResult:
    """One step's answer: the action as a float vector in the action space's order."""

    step_index: int
    action: np.ndarray
    names: list[str]
    action_tokens: list[int]
    motion_used: str
    predicted_motion: str
    correction_active: bool
    timings: dict = field(default_factory=dict)
    # Round trip seen by the client (request built to response decoded).
    client_ms: float = 0.0

    def named(self) -> dict[str, float]:
        return dict(zip(self.names, self.action.tolist()))


def step_result(r) -> StepResult:
    """A StepResponse as a StepResult."""
    t = r.timings
    return StepResult(
        step_index=r.step_index,
        action=np.array([a.value for a in r.action], dtype=np.float64),
        names=[a.name for a in r.action],
        action_tokens=list(r.action_tokens),
        motion_used=r.motion_used,
        predicted_motion=r.predicted_motion,
        correction_active=r.correction_active,
        timings={
            "queue_wait_ms": t.queue_wait_ms,
            "model_ms": t.model_ms,
            "total_ms": t.total_ms,
            "model_rounds": t.model_rounds,
            "batch_sizes": list(t.batch_sizes),
        },
    )


def step_request(frame, task: str, session_id: str, episode_id: str = "", mode: str | None = None, period: int = 0, state=None, operator_action=None):
    """`mode`: a key of MODES, or None for the checkpoint's default (`default_mode`).
    `state`: the robot state when the frame was taken, in the model's
    `state_names` order (`model_info()`); a checkpoint that reads one needs it.
    `operator_action`: the action a teleoperator executes at this step instead
    of the policy's; the server records it with the frame."""
    if mode is not None and mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; use one of {sorted(MODES)} or None for the checkpoint's default")
    wire_mode = pb.QUERYING_MODE_UNSPECIFIED if mode is None else MODES[mode]
    return pb.StepRequest(
        session_id=session_id, episode_id=episode_id, task=task, frame=encode_frame(frame), mode=wire_mode, period=period,
        state=encode_vector("state", state), operator_action=encode_vector("operator_action", operator_action),
    )


def encode_vector(name: str, values) -> list[float]:
    if values is None:
        return []
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or not np.all(np.isfinite(values)):
        raise ValueError(f"{name} must be a 1-D sequence of finite numbers, got {values.shape} {values.dtype}")
    return [float(v) for v in values]


def encode_frame(frame) -> "pb.Frame":
    if isinstance(frame, (bytes, bytearray)):
        return pb.Frame(encoded=bytes(frame))
    arr = np.asarray(frame)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"frame must be JPEG/PNG bytes or an HxWx3 uint8 array, got {arr.dtype} {arr.shape}")
    h, w, _ = arr.shape
    return pb.Frame(raw=pb.RawImage(rgb8=np.ascontiguousarray(arr).tobytes(), width=w, height=h))


# The header a load balancer hashes on to keep a session on one replica
# (deploy/nginx/rth.conf).
SESSION_HEADER = "x-rth-session"


@dataclass
class TlsFiles:
    """PEM files for a server started with --tls-cert: the CA that signed its
    certificate, and, for one started with --tls-client-ca, this client's
    certificate and key. `server_name` overrides the name checked against the
    server's certificate (default: the target's host)."""

    ca: str | Path
    cert: str | Path | None = None
    key: str | Path | None = None
    server_name: str | None = None

    def channel(self, target: str) -> grpc.Channel:
        if (self.cert is None) != (self.key is None):
            raise ValueError("TlsFiles: cert and key come together")
        read = lambda p: None if p is None else Path(p).read_bytes()  # noqa: E731
        credentials = grpc.ssl_channel_credentials(root_certificates=read(self.ca), private_key=read(self.key), certificate_chain=read(self.cert))
        options = [("grpc.ssl_target_name_override", self.server_name)] if self.server_name else []
        return grpc.secure_channel(target, credentials, options=options)


class RthClient:
    """`RthClient("127.0.0.1:50051").step(frame, "pick the red cube", session_id="r1")`.

    Every call about a session carries its id in the `x-rth-session` header, and
    every step sends back the session state of the previous reply (`resume`), so
    behind a load balancer a session that lands on another replica (its own died)
    continues where it was. A replica that already has the session ignores it."""

    def __init__(self, target: str, token: str | None = None, timeout: float = 10.0, tls: "TlsFiles | None" = None):
        self.target = target
        self.tls = tls
        self.channel = tls.channel(target) if tls else grpc.insecure_channel(target)
        self.stub = pb_grpc.PolicyStub(self.channel)
        self.metadata = [("authorization", f"Bearer {token}")] if token else []
        self.timeout = timeout
        self.states: dict[str, "pb.AsyncState"] = {}  # the last reply's state, per session

    def session_metadata(self, session_id: str) -> list[tuple[str, str]]:
        return [*self.metadata, (SESSION_HEADER, session_id)]

    def _call(self, method, request, session_id: str | None = None):
        metadata = self.session_metadata(session_id) if session_id else self.metadata
        return method(request, timeout=self.timeout, metadata=metadata)

    def with_resume(self, request):
        """`request` with the session's last known state attached."""
        state = self.states.get(request.session_id)
        if state is not None:
            request.resume.CopyFrom(state)
        return request

    def remember(self, response):
        self.states[response.session_id] = response.state

    def step(self, frame, task: str, session_id: str, episode_id: str = "", mode: str | None = None, period: int = 0, state=None, operator_action=None) -> StepResult:
        start = time.perf_counter()
        request = self.with_resume(step_request(frame, task, session_id, episode_id, mode, period, state, operator_action))
        r = self._call(self.stub.Step, request, session_id)
        self.remember(r)
        result = step_result(r)
        result.client_ms = (time.perf_counter() - start) * 1e3
        return result

    def model_info(self):
        return self._call(self.stub.GetModel, pb.GetModelRequest())

    def set_correction(self, session_id: str, motion: str, expire_after_steps: int = 0, expire_after_seconds: float = 0.0):
        return self._call(
            self.stub.SetCorrection,
            pb.SetCorrectionRequest(session_id=session_id, motion=motion, expire_after_steps=expire_after_steps, expire_after_seconds=expire_after_seconds),
            session_id,
        )

    def end_episode(self, session_id: str, success: bool, episode_id: str = ""):
        """Records how the session's episode ended (training keeps the
        corrections of successful episodes only)."""
        return self._call(self.stub.EndEpisode, pb.EndEpisodeRequest(session_id=session_id, episode_id=episode_id, success=success), session_id)

    def clear_correction(self, session_id: str):
        return self._call(self.stub.ClearCorrection, pb.ClearCorrectionRequest(session_id=session_id), session_id)

    def label(self, actions) -> list[str]:
        req = pb.LabelRequest(actions=[pb.ActionVector(values=list(map(float, a))) for a in actions])
        return list(self._call(self.stub.Label, req).motions)

    def watch(self, session_id: str):
        """Iterator of session events (the first is a snapshot); cancel() the returned call to stop."""
        return self.stub.WatchSession(pb.WatchSessionRequest(session_id=session_id), metadata=self.session_metadata(session_id))

    def close(self):
        self.channel.close()

"""Writes the hand-made seed inputs of every fuzz target into corpus/<target>/.

Run with the project's venv (it has Pillow and the client's protobuf stubs):
    .venv/bin/python server/fuzz/make_seeds.py
"""

import base64
import io
import json
import struct
from pathlib import Path

from PIL import Image

from rth_client import stubs

CORPUS = Path(__file__).resolve().parent / "corpus"
HOME_STATE = [0.0, 0.0, 0.25, 0.0, -1.0]


def image_bytes(fmt: str, size: int = 8) -> bytes:
    img = Image.new("RGB", (size, size), (200, 30, 30))
    out = io.BytesIO()
    img.save(out, format=fmt)
    return out.getvalue()


def msgpack(value) -> bytes:
    """The subset of msgpack that openpi observations use."""
    if value is True or value is False:
        return b"\xc3" if value else b"\xc2"
    if isinstance(value, int):
        return b"\xcf" + struct.pack(">Q", value)
    if isinstance(value, str):
        raw = value.encode()
        return b"\xd9" + bytes([len(raw)]) + raw
    if isinstance(value, bytes):
        return b"\xc5" + struct.pack(">H", len(value)) + value
    if isinstance(value, list):
        return bytes([0x90 | len(value)]) + b"".join(msgpack(v) for v in value)
    if isinstance(value, dict):
        return bytes([0x80 | len(value)]) + b"".join(msgpack(k) + msgpack(v) for k, v in value.items())
    raise TypeError(type(value))


def ndarray(data: bytes, shape, dtype: str) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


def write(target: str, name: str, data: bytes) -> None:
    folder = CORPUS / target
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"seed-{name}").write_bytes(data)


def main() -> None:
    png, jpeg = image_bytes("PNG"), image_bytes("JPEG")
    raw = bytes(range(12))  # 2×2 RGB8

    write("frame_decode", "png", b"\x00" + png)
    write("frame_decode", "jpeg", b"\x00" + jpeg)
    write("frame_decode", "raw", b"\x01" + struct.pack("<HH", 2, 2) + raw)

    step = {
        "task": "pick up the red cube",
        "episode_id": "ep-1",
        "mode": "async",
        "image_base64": base64.b64encode(png).decode(),
        "client_time_unix_us": 1,
        "state": HOME_STATE,
        "resume": {"step_index": 3, "next_motion": "move arm forward", "episode_id": "ep-1"},
    }
    write("http_step_json", "png", json.dumps(step).encode())
    raw_step = dict(step, mode="fixed_frequency", period=5)
    del raw_step["image_base64"]
    raw_step["raw"] = {"rgb8_base64": base64.b64encode(raw).decode(), "width": 2, "height": 2}
    write("http_step_json", "raw", json.dumps(raw_step).encode())

    pb, _ = stubs.load()
    request = pb.StepRequest(
        session_id="robot-1",
        episode_id="ep-1",
        task="pick up the red cube",
        frame=pb.Frame(encoded=png),
        mode=pb.QUERYING_MODE_ASYNC,
        state=HOME_STATE,
        resume=pb.AsyncState(step_index=3, next_motion="move arm left", episode_id="ep-1"),
    )
    write("grpc_step_request", "png", request.SerializeToString())
    request.frame.CopyFrom(pb.Frame(raw=pb.RawImage(rgb8=raw, width=2, height=2)))
    request.mode = pb.QUERYING_MODE_FIXED_FREQUENCY
    request.period = 5
    write("grpc_step_request", "raw", request.SerializeToString())

    for i, phrase in enumerate(
        ["move arm forward", "move arm left and up", "rotate arm right", "close gripper", "stop",
         "move arm backward and down and rotate arm left and open gripper"]
    ):
        write("motion_parse", str(i), phrase.encode())

    observation = {
        "observation/image": ndarray(bytes(2 * 4 * 3), (2, 4, 3), "|u1"),
        "observation/state": ndarray(struct.pack("<5f", *HOME_STATE), (5,), "<f4"),
        "prompt": "pick up the red cube",
        "episode_id": "ep-1",
    }
    write("openpi_observation", "hwc", msgpack(observation))


if __name__ == "__main__":
    main()

"""One simulated robot: a process that runs full MuJoCo episodes against the
server until its deadline, and reports every step it took."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass


@dataclass
class RobotConfig:
    index: int
    server: str
    tasks: list[str]
    duration_s: float
    max_episodes: int  # 0 = until the deadline
    max_steps: int
    hz: float
    mode: str
    overlap: bool
    honor_terminate: bool
    seed: int
    timeout_s: float
    token: str | None = None
    tls: object = None  # rth_client.client.TlsFiles, for a server started with --tls-cert
    env: str = "tabletop"  # a name of rth_client.environments.ENVIRONMENTS
    forecast_state: bool = True  # with overlap, the state the executing action commands (run_episode)


def run_robot(cfg: RobotConfig, ready, start, results) -> None:
    """Process entry point: signals `ready`, waits for `start`, puts one dict on `results`."""
    from rth_client.client import RthClient
    from rth_client.environments import ENVIRONMENTS
    from rth_client.run import run_episode

    client = RthClient(cfg.server, timeout=cfg.timeout_s, token=cfg.token, tls=cfg.tls)
    env = None
    steps, episodes, errors = [], [], Counter()
    try:
        info = client.model_info()
        env = ENVIRONMENTS[cfg.env].make(info.image_size)
        env.reset(cfg.tasks[0], cfg.seed)  # first render creates the GL context before the clock starts
    except Exception as e:  # a robot that cannot start reports why
        errors[_code(e)] += 1
    ready.set()
    start.wait()
    t0 = time.monotonic()
    deadline = time.perf_counter() + cfg.duration_s

    def record(_frame, r):
        t = r.timings
        steps.append((time.monotonic() - t0, r.client_ms, t["queue_wait_ms"], t["model_ms"], max(t["batch_sizes"], default=0)))

    k = 0
    while env is not None and time.perf_counter() < deadline and (cfg.max_episodes == 0 or k < cfg.max_episodes):
        task = cfg.tasks[(cfg.index + k) % len(cfg.tasks)]
        seed = cfg.seed + 1000 * cfg.index + k
        try:
            rep = run_episode(
                client, env, task, seed, f"load-{cfg.index}", f"load-{cfg.index}-{k}-{t0:.0f}",
                mode=cfg.mode, max_steps=cfg.max_steps, hz=cfg.hz, overlap=cfg.overlap,
                forecast_state=cfg.forecast_state, honor_terminate=cfg.honor_terminate, on_step=record, deadline=deadline,
            )
            episodes.append({"task": task, "seed": seed, "success": rep.success, "steps": rep.steps})
        except Exception as e:  # grpc.RpcError carries a status code; anything else counts by type
            errors[_code(e)] += 1
            time.sleep(0.1)
        k += 1
    if env is not None:
        env.close()
    client.close()
    results.put({"index": cfg.index, "steps": steps, "episodes": episodes, "errors": dict(errors)})


def _code(e: Exception) -> str:
    code = getattr(e, "code", None)
    if callable(code):
        try:
            return code().name
        except Exception:
            pass
    return type(e).__name__

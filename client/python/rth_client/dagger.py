"""Policy-visited states labeled by the expert (DAgger, Ross et al. 2011).

A served policy drives the simulator; at every state the reactive expert says
what it would do from there, and that is the action recorded. On a share
`expert_share` of steps (DAgger's beta) the expert's own action is executed
instead of the policy's, so the episode also reaches the later phases of a task
that the policy alone would not. The data shows the states the policy itself
gets into, with the way out of each, which demonstrations alone never do.

Steps run in lockstep through one session per episode, in the policy's querying
mode (async keeps the session's previous motion, as it does in `rth-eval`). When
the policy terminates and the expert would not, the expert's action runs instead, so
the episode goes on past the policy's premature stop. An episode ends when the
expert says the task is done (its action terminates) or at `max_steps`.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .experts import ExpertEpisode


class PolicyInTheLoop:
    """Runs DAgger episodes against `client`'s policy in querying `mode`
    (default: the checkpoint's)."""

    def __init__(self, client, mode: str | None = None, expert_share: float = 0.0):
        from .client import default_mode

        if not (0.0 <= expert_share <= 1.0):
            raise ValueError(f"expert_share must be within 0..1, got {expert_share}")
        self.client, self.expert_share = client, expert_share
        self.info = client.model_info()
        self.mode = mode or default_mode(self.info)
        self.action_names = [d.name for d in self.info.action_space]

    def describe(self, expert: str) -> str:
        """The dataset's `source`, with `expert` naming the labeling expert."""
        trained = "" if self.info.trained else " UNTRAINED"
        return (
            f"states visited by the served policy (checkpoint {self.info.name}{trained}, {self.mode} mode, lockstep), "
            f"the expert's action executed on {self.expert_share:.0%} of steps; recorded actions are those of the "
            f"{expert} at each state (DAgger)"
        )

    def run(self, env, task: str, seed: int, max_steps: int) -> ExpertEpisode:
        """One episode; `frames[t]`/`states[t]` are what the robot saw before step t,
        `actions[t]` the expert's action there."""
        rng = np.random.default_rng([seed, 0xDA66E5])
        session = f"rth-collect-dagger-{os.getpid()}-{seed}"
        episode_id = f"dagger-{seed}-{time.time_ns()}"
        ep = ExpertEpisode(task, seed, False, [], [env.reset(task, seed)], [])
        while len(ep.actions) < max_steps:
            expert = np.asarray(env.expert_action(), dtype=np.float64)
            state = ep.observe(env)
            policy = self.client.step(ep.frames[-1], task, session, episode_id, mode=self.mode, state=state).action
            # A terminate the expert would not give is a mistake like any other:
            # recorded with the expert's action, which runs in its place.
            expert_moves = rng.random() < self.expert_share or expert[0] >= 0.5 or policy[0] >= 0.5
            executed = expert if expert_moves else np.asarray(policy, dtype=np.float64)
            ep.actions.append(expert)
            ep.frames.append(env.step(executed))
            if expert[0] >= 0.5:
                break
        ep.success = env.success()
        return ep

"""A scripted operator: a stand-in for a person at `rth-console`, for
measuring how well the policy follows language corrections.

It watches a session through `WatchSession`, as the console does. After each
step it compares the motion the policy predicted with the motion the task's
scripted expert would take from the current scene (`expert_action_now`,
labeled by the server's Rust labeler). When they disagree for `patience`
steps in a row it sends the expert's motion through the real correction API,
set to expire after `expire_steps` steps (so a stalled operator never leaves a
robot corrected). While the disagreement lasts it keeps the correction alive,
sending it again when the expert's motion changes or before it expires; when
the policy agrees again it clears the correction and returns control.
"""

from __future__ import annotations

import queue
import threading

from .client import RthClient
from .experts import expert_action_now
from .sim import TabletopEnv


class ScriptedOperator:
    def __init__(self, client: RthClient, session_id: str, patience: int = 2, expire_steps: int = 3, timeout: float = 10.0):
        if patience < 1 or expire_steps < 1:
            raise ValueError("patience and expire_steps must be at least 1")
        self.client, self.session_id = client, session_id
        self.patience, self.expire_steps, self.timeout = patience, expire_steps, timeout
        self.interventions = 0  # times the operator took over
        self.corrections = 0  # SetCorrection calls sent
        self.corrected_steps = 0  # steps the policy was steered by a correction
        self._disagreements = 0
        self._active = False
        self._sent: str | None = None
        self._steps_since_sent = 0
        self._events: queue.Queue = queue.Queue()
        self._call = client.watch(session_id)
        self._reader = threading.Thread(target=self._read, name=f"rth-operator-{session_id}", daemon=True)
        self._reader.start()

    def _read(self):
        try:
            for event in self._call:
                self._events.put(event)
        except Exception as e:  # cancelled on close, or the server went away
            self._events.put(e)

    def _event_for(self, step_index: int):
        """The watch stream's event of step `step_index` (earlier ones are skipped)."""
        while True:
            event = self._events.get(timeout=self.timeout)
            if isinstance(event, Exception):
                raise RuntimeError(f"WatchSession on {self.session_id} ended: {event}")
            if not event.snapshot and event.step_index >= step_index:
                return event

    def review(self, env: TabletopEnv, step_index: int) -> str | None:
        """Judges step `step_index` (already answered) against the expert on the
        current scene; returns the correction sent, if any."""
        step = self._event_for(step_index)
        self.corrected_steps += int(step.correction_active)
        expert = self.client.label([expert_action_now(env)])[0]
        if step.predicted_motion == expert:
            self._disagreements = 0
            if self._active:
                self.client.clear_correction(self.session_id)
                self._active = False
            return None
        self._disagreements += 1
        if not self._active and self._disagreements < self.patience:
            return None
        self._steps_since_sent += 1
        if self._active and expert == self._sent and self._steps_since_sent < self.expire_steps:
            return None
        if not self._active:
            self.interventions += 1
        self.client.set_correction(self.session_id, expert, expire_after_steps=self.expire_steps)
        self._active, self._sent, self._steps_since_sent = True, expert, 0
        self.corrections += 1
        return expert

    def close(self):
        self._call.cancel()
        self._reader.join(timeout=self.timeout)

"""The operator console, driven through a pseudo-terminal against the real server;
its screen is rendered with the pyte terminal emulator."""

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
import threading
import time

import pyte
import pytest

from rth_client.console import ESC, Operator, read_escape
from rth_client.sim import HOME_STATE, TabletopEnv

TASK = "pick the red cube"
COLS, ROWS = 140, 24
LEFT_ARROW = b"\x1bOD"  # xterm's kcub1 once curses turns the keypad on
ARROWS = {"A": "move arm forward", "B": "move arm backward", "C": "move arm right", "D": "move arm left"}


class Terminal:
    """A program on a pty, with its output rendered into a screen."""

    def __init__(self, args, cols=COLS):
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, cols, 0, 0))
        env = {**os.environ, "TERM": "xterm", "LINES": str(ROWS), "COLUMNS": str(cols)}
        self.proc = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True)
        os.close(slave)
        self.screen = pyte.Screen(cols, ROWS)
        self.stream = pyte.ByteStream(self.screen)
        self.lock = threading.Lock()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            if not data:
                return
            with self.lock:
                self.stream.feed(data)

    def text(self) -> str:
        with self.lock:
            return "\n".join(self.screen.display)

    def wait_for(self, needle: str, timeout: float = 30.0) -> str:
        deadline = time.time() + timeout
        while time.time() < deadline:
            text = self.text()
            if needle in text:
                return text
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{needle!r} never appeared; screen:\n{self.text()}")

    def send(self, data: bytes):
        os.write(self.master, data)

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        os.close(self.master)


@pytest.fixture
def frame():
    env = TabletopEnv()
    yield env.reset(TASK, seed=0)
    env.close()


def console(server, session, reask=30.0, cols=COLS):
    args = [sys.executable, "-m", "rth_client.console", "--server", server.target, "--session", session, "--reask", str(reask)]
    return Terminal(args, cols)


def test_a_hotkey_correction_reaches_the_next_step_and_p_returns_control(server, frame):
    term = console(server, "py-console")
    try:
        term.wait_for("waiting for the session's first step")  # subscribed: the snapshot came
        first = server.step(frame, TASK, session_id="py-console", episode_id="c0", state=HOME_STATE)
        term.wait_for(f"step: {first.step_index}")
        # A redraw can arrive in more than one read: wait for its motion line too.
        screen = term.wait_for(f"predicted motion: {first.predicted_motion}")
        assert "checkpoint rth-tabletop (trained)" in screen and f"step: {first.step_index}" in screen

        term.send(LEFT_ARROW)
        term.wait_for("CORRECTING 'move arm left'")
        corrected = server.step(frame, TASK, session_id="py-console", episode_id="c0", state=HOME_STATE)
        assert corrected.correction_active and corrected.motion_used == "move arm left"
        term.wait_for("motion used:      move arm left   [CORRECTION]")

        term.send(b"p")
        term.wait_for("POLICY in control")
        released = server.step(frame, TASK, session_id="py-console", episode_id="c0", state=HOME_STATE)
        assert not released.correction_active
        assert released.motion_used == corrected.predicted_motion

        term.send(b"m")
        term.wait_for("motion> _")
        term.send(b"move arm up and close gripper\r")
        term.wait_for("CORRECTING 'move arm up and close gripper'")
        assert server.step(frame, TASK, session_id="py-console", episode_id="c0", state=HOME_STATE).motion_used == "move arm up and close gripper"

        term.send(b"/")
        term.send(b"juggle the cube\r")
        term.wait_for("correction refused: INVALID_ARGUMENT")

        term.send(b"q")
        assert term.proc.wait(timeout=15) == 0
    finally:
        term.close()
    after_quit = server.step(frame, TASK, session_id="py-console", episode_id="c0", state=HOME_STATE)
    assert not after_quit.correction_active, "quitting returns control to the policy"


def test_an_unanswered_reask_returns_control_to_the_policy(server, frame):
    # Only waits here: keeping a correction in time is tested with a fake clock below.
    server.step(frame, TASK, session_id="py-reask", episode_id="r0", state=HOME_STATE)
    term = console(server, "py-reask", reask=1.0)
    try:
        term.wait_for("next step: 1")
        term.send(b"w")
        term.wait_for("KEEP 'move arm up'?")
        term.wait_for("no answer: control returned to the policy")
        assert not server.step(frame, TASK, session_id="py-reask", episode_id="r0", state=HOME_STATE).correction_active
    finally:
        term.close()


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_operator_reasks_at_a_fixed_frequency(server):
    clock = FakeClock()
    op = Operator(server, "py-op-logic", reask_s=2.0, clock=clock)
    assert op.correct("move arm right")
    clock.now = 1.9
    op.tick()
    assert op.mode == "correcting"
    clock.now = 2.0
    op.tick()
    assert op.mode == "asking"
    op.keep()
    assert op.mode == "correcting" and op.due == 4.0
    clock.now = 4.0
    op.tick()
    clock.now = 6.0
    op.tick()
    assert op.mode == "policy" and "no answer" in op.message
    assert not op.correct("fly away") and op.mode == "policy"
    with pytest.raises(ValueError):
        Operator(server, "x", reask_s=0)


def test_every_arrow_steers_in_both_cursor_modes(server):
    # A terminal in normal cursor mode sends ESC [ D, in keypad mode ESC O D.
    term = console(server, "py-arrows")
    try:
        term.wait_for("waiting for the session's first step")
        for final, motion in ARROWS.items():
            for intro in (b"[", b"O"):
                term.send(b"\x1b" + intro + final.encode())
                term.wait_for(f"CORRECTING '{motion}'")
                term.send(b"p")
                term.wait_for("POLICY in control")
        # Ctrl+Left has no hotkey; read as single keys its "[" would rotate the arm.
        term.send(b"\x1b[1;5D" + b"m")
        screen = term.wait_for("motion> _")  # every key before "m" is handled by now
        assert "POLICY in control" in screen, screen
        term.send(b"\rq")  # Enter on an empty motion leaves typing, q quits
        assert term.proc.wait(timeout=15) == 0
    finally:
        term.close()


def keys(data: bytes):
    it = iter(data)
    return lambda: next(it, -1)


def test_escape_sequences_decode_or_are_ignored():
    import curses

    assert read_escape(keys(b"[D")) == curses.KEY_LEFT
    assert read_escape(keys(b"OA")) == curses.KEY_UP
    assert read_escape(keys(b"[1C")) == curses.KEY_RIGHT
    assert read_escape(keys(b"")) == ESC  # a lone Esc
    for unknown in (b"[1;5D", b"[15~", b"x", b"[", b"O", b"[12345678901234567890D", b"[\x01D"):
        assert read_escape(keys(unknown)) is None, unknown


def test_an_80_column_terminal_shows_every_action_value(server, frame):
    term = console(server, "py-narrow", cols=80)
    try:
        term.wait_for("waiting for the session's first step")
        result = server.step(frame, TASK, session_id="py-narrow", episode_id="n0", state=HOME_STATE)
        gripper = float(result.action[-1])  # the tabletop's last dimension
        term.wait_for(f"gripper {gripper:+.3f}")
    finally:
        term.close()

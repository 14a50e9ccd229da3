"""`rth-console`: the operator's correction interface (RT-H section 4.1) in a terminal.

It attaches to a running session and shows, live from WatchSession, the
motion the policy predicts, the motion in use and the action. The operator
corrects the robot with hotkeys for common motions or by typing a motion.
While a correction runs, the console asks every `--reask` seconds whether to
keep it; `k` keeps it, a new hotkey or typed motion replaces it, `p` returns
control to the policy, and no answer within another `--reask` seconds returns
control too. The server expires each correction after 2 x `--reask` seconds
unless it is kept, so a closed console never leaves a robot under correction.

Keys: arrows = move arm left/right/forward/backward, w/s = up/down,
o/c = open/close gripper, [ / ] = rotate counterclockwise/clockwise,
m or / = type a motion (Enter sends, Esc cancels), k = keep, p = policy, q = quit.
"""

from __future__ import annotations

import curses
import sys
import threading
import time

import grpc

from .cli import add_server_args, connect, friendly_errors, parser
from .client import RthClient

HOTKEYS = {
    curses.KEY_LEFT: "move arm left",
    curses.KEY_RIGHT: "move arm right",
    curses.KEY_UP: "move arm forward",
    curses.KEY_DOWN: "move arm backward",
    ord("w"): "move arm up",
    ord("s"): "move arm down",
    ord("o"): "open gripper",
    ord("c"): "close gripper",
    ord("["): "rotate arm counterclockwise",
    ord("]"): "rotate arm clockwise",
}
ARROW_FINALS = {"A": curses.KEY_UP, "B": curses.KEY_DOWN, "C": curses.KEY_RIGHT, "D": curses.KEY_LEFT}
ESC = 27
ESCAPE_WAIT_MS = 50  # how long the rest of an escape sequence may take to arrive
HELP = "arrows move | w/s up/down | o/c gripper | [ ] rotate | m type | k keep | p policy | q quit"


def _rpc_message(e: Exception) -> str:
    if isinstance(e, grpc.RpcError):
        return f"{e.code().name}: {e.details()}"
    return str(e)


def read_escape(next_key) -> int | None:
    """Decodes what follows an ESC that curses did not decode itself.

    `next_key()` returns the next key, or -1 when none arrives in time. An arrow
    sent as CSI (`ESC [ D`, normal cursor mode) or SS3 (`ESC O D`, keypad mode)
    gives curses' arrow key; a lone ESC gives ESC; anything else (Alt+key,
    function keys, modified arrows, a sequence cut short) gives None, so a key
    that steers the robot is never guessed from the pieces of another.
    """
    intro = next_key()
    if intro == -1:
        return ESC
    if intro not in (ord("["), ord("O")):
        return None
    params = ""
    while True:
        key = next_key()
        if key == -1 or len(params) > 16:
            return None
        if 0x40 <= key <= 0x7E:  # the final byte of a CSI or SS3 sequence
            break
        if not 0x20 <= key <= 0x3F:
            return None
        params += chr(key)
    if params in ("", "1"):
        return ARROW_FINALS.get(chr(key))
    return None


class Operator:
    """The correction logic, with no terminal: mode is "policy", "correcting" or "asking"."""

    def __init__(self, client: RthClient, session_id: str, reask_s: float = 3.0, clock=time.monotonic):
        if reask_s <= 0:
            raise ValueError("reask_s must be positive")
        self.client, self.session_id, self.reask_s, self.clock = client, session_id, reask_s, clock
        self.mode = "policy"
        self.correction: str | None = None
        self.due = 0.0  # when the next re-ask starts, or when an unanswered one gives up
        self.message = ""

    def correct(self, motion: str) -> bool:
        try:
            state = self.client.set_correction(self.session_id, motion, expire_after_seconds=2 * self.reask_s)
        except grpc.RpcError as e:
            self.message = f"correction refused: {_rpc_message(e)}"
            return False
        self.correction, self.mode = state.motion, "correcting"
        self.due = self.clock() + self.reask_s
        self.message = f"correcting: {state.motion}"
        return True

    def keep(self) -> None:
        if self.correction is not None and self.correct(self.correction):
            self.message = f"kept: {self.correction}"

    def release(self, why: str = "control returned to the policy") -> None:
        try:
            self.client.clear_correction(self.session_id)
        except grpc.RpcError as e:
            self.message = f"clear failed: {_rpc_message(e)}"
            return
        self.mode, self.correction = "policy", None
        self.message = why

    def tick(self) -> None:
        now = self.clock()
        if self.mode == "correcting" and now >= self.due:
            self.mode, self.due = "asking", now + self.reask_s
        elif self.mode == "asking" and now >= self.due:
            self.release("no answer: control returned to the policy")

    def on_key(self, key: int) -> None:
        if key in HOTKEYS:
            self.correct(HOTKEYS[key])
        elif key == ord("k"):
            self.keep()
        elif key == ord("p"):
            self.release()

    def status(self) -> str:
        if self.mode == "policy":
            return "POLICY in control"
        left = max(0.0, self.due - self.clock())
        if self.mode == "correcting":
            return f"CORRECTING '{self.correction}' (re-ask in {left:.0f} s)"
        return f"KEEP '{self.correction}'? k = keep, hotkey/m = new motion, p = policy ({left:.0f} s to answer)"


class Watcher:
    """Follows WatchSession in a thread, reconnecting after errors; `latest` is the newest event."""

    def __init__(self, client: RthClient, session_id: str):
        self.client, self.session_id = client, session_id
        self.latest = None
        self.error = ""
        self._call = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="rth-console-watch")
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                self._call = self.client.watch(self.session_id)
                for event in self._call:
                    self.latest, self.error = event, ""
            except grpc.RpcError as e:
                if self._stop.is_set():
                    return
                self.error = f"watch: {_rpc_message(e)}; retrying"
            self._stop.wait(1.0)

    def stop(self):
        self._stop.set()
        if self._call is not None:
            self._call.cancel()


def packed(prefix: str, items: list[str], width: int) -> list[str]:
    """`items` after `prefix`, two spaces apart, on as many lines as `width` needs
    (an item is never split: a value must not lose its sign or digits off-screen)."""
    lines, line = [], prefix + (items[0] if items else "")
    for item in items[1:]:
        if len(line) + 2 + len(item) > width:
            lines.append(line)
            line = " " * len(prefix) + item
        else:
            line += "  " + item
    return lines + [line]


def screen_lines(target: str, info, session_id: str, watcher: Watcher, operator: Operator, typing: str | None, width: int = 80) -> list[str]:
    trained = "trained" if info.trained else "UNTRAINED: its motions and actions are meaningless"
    lines = [f"rth console | session {session_id} @ {target} | checkpoint {info.name} ({trained})", ""]
    e = watcher.latest
    if e is None:
        lines.append(f"connecting to {target} ...")
    elif e.snapshot and not e.task:
        lines.append("waiting for the session's first step ...")
    else:
        step = f"next step: {e.step_index}" if e.snapshot else f"step: {e.step_index}"
        lines += [
            f"task: {e.task}    episode: {e.episode_id or '-'}    {step}",
            f"predicted motion: {e.predicted_motion or '-'}",
            f"motion used:      {e.motion_used or '-'}{'   [CORRECTION]' if e.correction_active else ''}",
            *packed("action: ", [f"{a.name} {a.value:+.3f}" for a in e.action], width - 1),
        ]
    lines += ["", operator.status()]
    if typing is not None:
        lines.append(f"motion> {typing}_")
    lines += [operator.message or watcher.error, "", HELP]
    return lines


def _key_within(stdscr, ms: int) -> int:
    stdscr.timeout(ms)
    return stdscr.getch()


def run_ui(stdscr, client: RthClient, info, session_id: str, operator: Operator, watcher: Watcher) -> None:
    curses.curs_set(0)
    curses.set_escdelay(ESCAPE_WAIT_MS)
    stdscr.keypad(True)
    stdscr.timeout(100)
    typing: str | None = None
    while True:
        operator.tick()
        stdscr.erase()
        height, width = stdscr.getmaxyx()
        for y, line in enumerate(screen_lines(client.target, info, session_id, watcher, operator, typing, width)[: height - 1]):
            try:
                stdscr.addstr(y, 0, line[: width - 1])
            except curses.error:
                pass
        stdscr.refresh()
        key = stdscr.getch()
        if key == -1:
            continue
        if key == ESC:
            key = read_escape(lambda: _key_within(stdscr, ESCAPE_WAIT_MS))
            stdscr.timeout(100)
            if key is None:
                continue
        if typing is not None:
            if key in (curses.KEY_ENTER, 10, 13):
                if typing.strip():
                    operator.correct(typing.strip())
                typing = None
            elif key == ESC:
                typing = None
            elif key in (curses.KEY_BACKSPACE, 127, 8):
                typing = typing[:-1]
            elif 32 <= key < 127 and len(typing) < 200:
                typing += chr(key)
        elif key in (ord("m"), ord("/")):
            typing = ""
        elif key == ord("q"):
            return
        else:
            operator.on_key(key)


@friendly_errors
def main(argv=None) -> int:
    ap = parser("Watch a session and correct it in language.", epilog=HELP)
    add_server_args(ap)
    ap.add_argument("--session", required=True, help="the session (robot) to attach to")
    ap.add_argument("--reask", type=float, default=3.0, help="seconds between 'keep this correction?' questions")
    args = ap.parse_args(argv)
    if not args.reask > 0:
        ap.error("--reask must be positive")
    client = connect(args)
    try:
        info = client.model_info()
    except grpc.RpcError as e:
        print(f"cannot reach {args.server}: {_rpc_message(e)}", file=sys.stderr)
        return 2
    operator = Operator(client, args.session, args.reask)
    watcher = Watcher(client, args.session)
    try:
        curses.wrapper(run_ui, client, info, args.session, operator, watcher)
    finally:
        if operator.mode != "policy":
            operator.release()
        watcher.stop()
        client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Text panels of the dashboard (markdown): system state, service health, events and rejections.

Rejections must never be silent: every ``error`` event (e.g. ``rejected_command`` from the ik) and every
command the dashboard itself refused to send become the *alert* shown at the top of the panel until a
newer one replaces it or the user's next accepted command clears it.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

from cobotguard.control.registry import ACTIVE_LABELS, CONTROLLERS
from cobotguard.control.registry import spec as registry_spec
from cobotguard.graph import NODES, for_arm

# Services a running system has (the process graph, planned nodes included: "not started" until they land), for
# the arm it runs with (graph.ARMS): the arm is told by whose token is on the bus (the sim's, the fake controller's,
# else the real arm's when its bridge is seen); others that show up on the bus are listed too.


def running_arm(alive: dict[str, bool]) -> str:
    """``sim``, ``fake`` or ``real``: the arm whose node has (or had) a token on the bus; ``sim`` when none did."""
    if "fake_indy7" in alive:
        return "fake"
    if "sim" not in alive and ("indy7_bridge" in alive or "realsense_bridge" in alive):
        return "real"
    return "sim"


def expected_services(alive: dict[str, bool]) -> list[str]:
    return [n.name for n in for_arm(NODES, running_arm(alive))]


@dataclass(frozen=True)
class Alert:
    """A visible message: ``level`` error | warn | info, ``text`` for the user, ``stamp_s`` wall clock; ``tag``
    the banner's word (None: the level's, e.g. ERROR; REJECTED for a command the ik or the dashboard refused)."""

    level: str
    text: str
    stamp_s: float
    tag: str | None = None


def _escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


class ToastThrottle:
    """Which error events become a pop-up: the first of each (service, kind) at once, then at most one per
    ``min_interval_s``, saying how many more came since (a camera starved on a loaded machine sends a stale-frame
    rejection per frame; the event table and the banner still show every one)."""

    def __init__(self, min_interval_s: float = 10.0):
        self.min_interval_s = min_interval_s
        self._last: dict[tuple[str, str], float] = {}
        self._held: dict[tuple[str, str], int] = {}

    def admit(self, ev: dict, now_s: float) -> tuple[str, str] | None:
        """(title, body) of the pop-up for the error event ``ev`` at ``now_s``, or None (held back, counted)."""
        key = (str(ev.get("service", "?")), str(ev.get("kind", "")))
        last = self._last.get(key)
        if last is not None and now_s - last < self.min_interval_s:
            self._held[key] = self._held.get(key, 0) + 1
            return None
        self._last[key] = now_s
        held = self._held.pop(key, 0)
        body = str(ev.get("message", ""))
        if held:
            body += f" ({held} more like it in the last {now_s - last:.0f} s)"
        return (f"Rejected by {key[0]}" if key[1] == "rejected_command" else f"Error from {key[0]}: {key[1]}"), body


class EventLog:
    """Last ``maxlen`` events from ``events`` plus the dashboard's own refusals; the current alert."""

    def __init__(self, maxlen: int = 12):
        self._events: deque[dict] = deque(maxlen=maxlen)
        self.alert: Alert | None = None

    def add_event(self, ev: dict) -> None:
        """An ``events`` message (``{"service", "level", "kind", "message", "stamp_ns", ...}``)."""
        if not isinstance(ev, dict):
            return
        self._events.append(ev)
        level, kind = ev.get("level"), ev.get("kind", "")
        if level == "error":
            # a refused command is REJECTED; any other error (a stale depth frame, a bad message) is an ERROR
            command = kind == "rejected_command"
            what = "rejected" if command else kind or "error"
            self.alert = Alert("error", f"{what} by {ev.get('service', '?')}: {ev.get('message', '')}",
                               ev.get("stamp_ns", time.time_ns()) * 1e-9, "REJECTED" if command else None)
        elif kind == "goal" and self.alert is not None and self.alert.level == "error":
            self.alert = Alert("info", str(ev.get("message", "goal accepted")), ev.get("stamp_ns", 0) * 1e-9)

    def refuse(self, reason: str) -> None:
        """A command the dashboard did not send because it is invalid (validated like the receiver does)."""
        self.alert = Alert("error", f"not sent: {reason}", time.time(), "REJECTED")
        self._events.append({"service": "dashboard", "level": "error", "kind": "invalid_input",
                             "message": reason, "stamp_ns": time.time_ns()})

    def sent(self, attr: str, payload: bytes) -> None:
        self._events.append({"service": "dashboard", "level": "info", "kind": f"sent {attr}",
                             "message": payload.decode(), "stamp_ns": time.time_ns()})

    def events(self) -> list[dict]:
        return list(self._events)

    def alert_html(self) -> str:
        """A coloured banner: red for a rejected command or another error, green when none, blue for info."""
        if self.alert is None:
            return _banner("ok", "No rejected commands or errors")
        return _banner(self.alert.level, self.alert.text, self.alert.tag)

    def markdown(self, limit: int = 8) -> str:
        rows = []
        for ev in reversed(list(self._events)[-limit:]):
            t = time.strftime("%H:%M:%S", time.localtime(ev.get("stamp_ns", 0) * 1e-9))
            level = {"error": "**ERROR**", "warn": "*warn*"}.get(ev.get("level"), "")
            rows.append(f"`{t}` {level} **{_escape(ev.get('service', '?'))}** {_escape(ev.get('kind', ''))}: "
                        f"{_escape(ev.get('message', ''))[:160]}")
        return "  \n".join(rows) if rows else "*no events yet*"


# Plain CSS colours and ASCII words: headless browsers and kiosks often lack colour-emoji fonts.
_BANNER = {"error": ("#fdecea", "#b3261e", "ERROR"), "warn": ("#fff4e5", "#8a5300", "WARNING"),
           "info": ("#e8f1fd", "#1f4e8c", "OK"), "ok": ("#e9f6ec", "#1e6b34", "OK")}
_HEALTH = {True: ("#2e9d4f", "up"), False: ("#d93025", "lost"), None: ("#b0b0b0", "not started")}


def _banner(level: str, text: str, tag: str | None = None) -> str:
    bg, fg, word = _BANNER.get(level, _BANNER["info"])
    tag = tag or word
    return (f'<div style="background:{bg};color:{fg};border-left:4px solid {fg};padding:6px 8px;'
            f'border-radius:4px;font-size:0.85em"><b>{tag}</b> {_escape(text)}</div>')


def health_html(alive: dict[str, bool]) -> str:
    """Liveliness (``alive/<service>``: PUT = up, DELETE = gone) -> a coloured chip per service."""
    expected = expected_services(alive)
    names = expected + sorted(set(alive) - set(expected))
    chips = []
    for name in names:
        colour, word = _HEALTH[alive.get(name)]
        chips.append(f'<span title="{word}" style="display:inline-block;margin:2px 4px 2px 0;padding:1px 8px;'
                     f'border-radius:10px;border:1px solid {colour};color:{colour};font-size:0.82em">'
                     f'<span style="display:inline-block;width:8px;height:8px;border-radius:4px;'
                     f'background:{colour};margin-right:5px"></span>{_escape(name)}: {word}</span>')
    return f'<div style="line-height:1.9">{"".join(chips)}</div>'


def state_markdown(controller: str | None, command_state: dict | None, critic: tuple[float, float] | None,
                   sim_time_s: float | None = None, controller_name: str | None = None,
                   perception: str | None = None) -> str:
    """The headline: the pipeline's controller (registry name, perception variant and description) and the active
    one, accepted mode / goal / tool / stopped (``state/command``), critic."""
    ctl = ACTIVE_LABELS.get(controller or "", "— (no joint command)")
    lines = [f"**Controller:** {ctl}"]
    if controller_name in CONTROLLERS:
        try:
            spec = registry_spec(controller_name, perception if isinstance(perception, str) else None)
        except ValueError:  # a variant this dashboard does not know: the controller's own entry
            spec = CONTROLLERS[controller_name]
        lines.append(f"**Pipeline:** {_escape(controller_name)} — {_escape(spec.description)}")
    cs = command_state or {}
    mode = cs.get("mode")
    stopped = " · **STOPPED**" if cs.get("stopped") else ""
    lines.append(f"**Mode:** {mode.capitalize() if isinstance(mode, str) else '—'}{stopped}")
    goal = cs.get("goal")
    if isinstance(goal, dict) and isinstance(goal.get("position"), list):
        p = ", ".join(f"{v:.3f}" for v in goal["position"])
        lines.append(f"**Goal:** ({p}) m")
    else:
        lines.append("**Goal:** none")
    tool = cs.get("tool")
    if isinstance(tool, dict) and isinstance(tool.get("size"), list):
        lines.append("**Tool:** " + " × ".join(f"{100 * v:.0f}" for v in tool["size"]) + " cm")
    if critic is not None:
        lines.append(f"**Critic:** body {critic[0]:.2f} · tool {critic[1]:.2f}")
    if sim_time_s:
        lines.append(f"**Sim time:** {sim_time_s:.1f} s")
    return "  \n".join(lines)


def recorder_markdown(status: dict | None, alive: bool) -> str:
    """The Recording panel: what the recorder (``recorder/status``) says, or why there is nothing to say."""
    if not alive:
        return "*recorder service not running* (`cobotguard recorder`)"
    if status is None:
        return "*no answer from recorder/status yet*"
    lines = []
    if status.get("error"):
        lines.append(f"**refused:** {_escape(str(status['error']))}")
    if status.get("recording"):
        mb = status.get("bytes", 0) / 1e6
        lines.append(f"**● recording** `{_escape(str(status.get('path', '?')))}`")
        started = status.get("started_ns") or 0
        secs = max(0.0, (time.time_ns() - started) / 1e9) if started else 0.0
        lines.append(f"{status.get('messages', 0)} messages · {mb:.1f} MB · {secs:.0f} s")
    else:
        lines.append("idle")
        last = status.get("last")
        if last:
            lines.append(f"last: `{_escape(str(last.get('path', '?')))}` ({last.get('messages', 0)} messages)")
    return "  \n".join(lines)

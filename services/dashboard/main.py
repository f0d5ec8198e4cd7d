"""Dashboard service: a viser server (browser UI) that only talks to the rest over the documented Zenoh keys.

Threads, so that the dashboard can never slow the control loop (``services/dashboard/README.md``):
- Zenoh callbacks only stash the latest sample of each stream (with its receive time) or append an event;
- the render thread (:class:`~cobotguard_services.dashboard.view.DashboardView`) decodes what it finds and
  updates the scene and panels at ``render_hz`` (<= 15 Hz);
- a sender thread publishes the commands that GUI callbacks queue; a poller asks ``status`` / ``sim/status``.
The three are supervised workers of a :class:`cobotguard.node.Node`, each restarted if it raises (they hold
nothing the next call cannot rebuild). The dashboard publishes only JSON commands on request, so its death or
lag changes nothing for the robot.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

import tyro
import zenoh
from cobotguard.bus import BusConfig, Health, command_publisher, query_json
from cobotguard.dashboard.commands import Outgoing
from cobotguard.interface.commands import parse_event
from cobotguard.interface.keys import Keys
from cobotguard.node import Node

log = logging.getLogger("cobotguard.dashboard")
SERVICE = "dashboard"
MAX_RENDER_HZ = 15.0

# stream name (a Keys attribute) -> latest-sample slot. JSON ``state/command`` is tiny and goes the same way.
STREAMS = ("joint_state", "joint_command", "command_state", "depth", "voxels", "occupancy", "critic",
           "policy_target")


@dataclass(frozen=True)
class DashboardConfig:
    """Dashboard configuration (``cobotguard dashboard --help``)."""

    host: str = "127.0.0.1"
    """Interface the web server binds to (``0.0.0.0`` to reach it from other machines)."""
    port: int = 8080
    """HTTP port of the dashboard: open http://<host>:<port>."""
    render_hz: float = 10.0
    """Scene and panel update rate [Hz], at most 15 (the browser view, not the robot)."""
    idle_render_hz: float = 1.0
    """Update rate while no browser is connected [Hz], at most ``render_hz``: the scene stays current at a
    fraction of the CPU (on 2 cores the dashboard at full rate took a fifth of a core with nobody watching);
    a browser that connects gets the full rate within 0.2 s."""
    depth_stride: int = 4
    """Depth point cloud: every n-th pixel in both directions."""
    max_points: int = 6000
    """Depth point cloud: at most this many points."""
    depth_min_z_m: float | None = 0.015
    """Depth point cloud: hide points below this height above the table top [m] (None: show the table too)."""
    max_voxels: int = 10000
    """Voxel views: at most this many cubes each."""
    voxel_threshold: int = 128
    """Occupancy (0..255) from which a voxel is drawn."""
    critic_window_s: float = 20.0
    """Length of the critic plot [s]."""
    latency_window_s: float = 10.0
    """Window of the latency percentiles [s]."""
    status_hz: float = 2.0
    """Rate at which ``status`` and ``sim/status`` are queried [Hz]."""

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ValueError(f"port must be in 1..65535, got {self.port}")
        if not 0 < self.render_hz <= MAX_RENDER_HZ:
            raise ValueError(f"render_hz must be in (0, {MAX_RENDER_HZ:g}], got {self.render_hz}")
        if not 0 < self.idle_render_hz <= self.render_hz:
            raise ValueError(f"idle_render_hz must be in (0, render_hz={self.render_hz:g}], got {self.idle_render_hz}")
        for name in ("depth_stride", "max_points", "max_voxels", "critic_window_s", "latency_window_s", "status_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.voxel_threshold <= 255:
            raise ValueError(f"voxel_threshold must be in 1..255, got {self.voxel_threshold}")


class Bus:
    """The dashboard's side of Zenoh: latest samples, events, health, status polls and the command outbox."""

    def __init__(self, session: zenoh.Session, keys: Keys, cfg: DashboardConfig):
        self.session, self.keys, self.cfg = session, keys, cfg
        self._latest: dict[str, tuple[zenoh.ZBytes, int]] = {}
        self.counts = dict.fromkeys(STREAMS, 0)
        self.events: deque[dict] = deque(maxlen=200)
        self.health = Health(keys).attach(session)
        self.status: dict | None = None
        self.sim_status: dict | None = None
        self.sim_status_t = -float("inf")  # monotonic time of the last sim status answer
        self.recorder_status: dict | None = None
        self.outbox: queue.Queue[Outgoing] = queue.Queue(maxsize=64)
        self._subs = [session.declare_subscriber(getattr(keys, s), self._stash(s)) for s in STREAMS]
        self._subs.append(session.declare_subscriber(keys.events, self._on_event))
        self._pubs: dict[str, zenoh.Publisher] = {}

    # Zenoh callbacks: store and return, nothing else (they run on Zenoh's receive threads).
    def _stash(self, name: str):
        def cb(sample: zenoh.Sample) -> None:
            self._latest[name] = (sample.payload, time.time_ns())
            self.counts[name] += 1

        return cb

    def _on_event(self, sample: zenoh.Sample) -> None:
        self.events.append(sample.payload.to_bytes())

    def take(self, name: str) -> tuple[bytes, int] | None:
        """The latest sample of a stream since the last take (payload, receive time [ns]) or None."""
        item = self._latest.pop(name, None)
        return None if item is None else (item[0].to_bytes(), item[1])

    def take_events(self) -> list[dict]:
        out = []
        while self.events:
            try:
                ev = parse_event(self.events.popleft())  # checked: any client may publish events
            except ValueError:
                continue
            if isinstance(ev, dict):
                out.append(ev)
        return out

    def send(self, out: Outgoing) -> None:
        """Queue a validated command (called from GUI callbacks: never blocks them)."""
        try:
            self.outbox.put_nowait(out)
        except queue.Full:
            log.warning("command outbox full, dropping %s", out.attr)

    def sender(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                out = self.outbox.get(timeout=0.2)
            except queue.Empty:
                continue
            key = getattr(self.keys, out.attr)
            if out.attr.startswith("recorder_"):  # the recorder's controls are queryables
                self.recorder_status = query_json(self.session, key, timeout_s=3.0, payload=out.payload)
                log.info("asked %s: %s", key, self.recorder_status)
                continue
            if key not in self._pubs:
                self._pubs[key] = command_publisher(self.session, key)
            self._pubs[key].put(out.payload)
            log.info("sent %s %s", key, out.payload.decode())

    def poller(self, stop: threading.Event) -> None:
        period = 1.0 / self.cfg.status_hz
        while not stop.is_set():
            t0 = time.monotonic()
            self.status = query_json(self.session, self.keys.status, timeout_s=min(1.0, period))
            sim_status = query_json(self.session, self.keys.sim_status, timeout_s=min(1.0, period))
            # A late answer keeps the last one (the view stops drawing from it once it is too old): replaced
            # by None, every sim status slower than the timeout wiped the obstacles, and the browser had not
            # drawn their re-made nodes by the next wipe, so on a busy machine none was ever seen.
            if sim_status is not None:
                self.sim_status, self.sim_status_t = sim_status, time.monotonic()
            if self.health.snapshot().get("recorder"):
                self.recorder_status = query_json(self.session, self.keys.recorder_status,
                                                  timeout_s=min(1.0, period))
            stop.wait(max(0.0, period - (time.monotonic() - t0)))


def run(cfg: DashboardConfig, bus_cfg: BusConfig, stop: threading.Event | None = None) -> int:
    import viser
    from cobotguard_services.dashboard.view import DashboardView

    with Node(SERVICE, bus_cfg, stop=stop) as node:
        server = viser.ViserServer(host=cfg.host, port=cfg.port, label="cobotguard", verbose=False)
        try:
            bus = Bus(node.session, bus_cfg.keys, cfg)
            view = DashboardView(server, bus, cfg)
            # deadlines: a recorder query may take 3 s, a status poll up to 3 x 1 s, a render far less
            node.worker("sender", bus.sender, deadline_s=10.0)
            node.worker("poller", bus.poller, deadline_s=10.0)
            node.worker("render", view.render_loop, deadline_s=5.0)
            log.info("dashboard on http://%s:%d (robot %s)", cfg.host, cfg.port, bus_cfg.robot)
            return node.run()
        finally:
            server.stop()


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(DashboardConfig, args=argv, prog="cobotguard dashboard", description="cobotguard browser dashboard")
    return run(cfg, BusConfig.from_env())

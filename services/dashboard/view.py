"""The dashboard's viser scene and GUI: built once, then updated by :meth:`DashboardView.render_loop`.

GUI callbacks (viser's threads) only build + validate a command (``cobotguard.dashboard.commands``) and
queue it on the bus outbox, or record why it was refused; the render thread owns every scene update.
Frames: the viser world frame is the robot ``base`` (z up), metres.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import viser
from cobotguard.dashboard import commands as C
from cobotguard.dashboard.history import CriticHistory
from cobotguard.dashboard.latency import LatencyTracker, latency_markdown
from cobotguard.dashboard.panels import EventLog, ToastThrottle, health_html, recorder_markdown, state_markdown
from cobotguard.dashboard.scene import (
    CUBE_FACES,
    CUBE_VERTICES,
    depth_points,
    goal_wxyz,
    height_colors,
    obstacles_from_status,
    tool_box_pose,
    voxel_view,
)
from cobotguard.geometry import matrix_to_quat, rot_z
from cobotguard.interface import messages as M
from cobotguard.interface.commands import DEFAULT_RPY, CommandError, Tool, command_state_json
from cobotguard.robot.gen import URDF_PATH
from cobotguard.robot.table import INDY7
from cobotguard.scenario import list_scenarios

log = logging.getLogger("cobotguard.dashboard")

HOME_GOAL_M = (0.45, 0.0, 0.35)
VOXEL_COLOR = np.array([70, 130, 230], np.uint8)  # measured input: blue
OCCUPANCY_COLOR = np.array([235, 80, 60], np.uint8)  # predicted collidable: red
PANEL_PERIOD_S = 0.5  # text panels (health, latency) refresh
SIM_STATUS_MAX_AGE_S = 3.0  # obstacles are drawn from a sim status answer at most this old (6 polls at 2 Hz)
PERCEPTION_MAX_AGE_S = 2.0  # a voxel view is hidden when no grid came for this long (perception stopped)


def _center_size(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    return (lo + hi) / 2.0, hi - lo


class DashboardView:
    def __init__(self, server: viser.ViserServer, bus, cfg):
        self.server, self.bus, self.cfg = server, bus, cfg
        self.latency = LatencyTracker(cfg.latency_window_s)
        self.critic = CriticHistory(cfg.critic_window_s)
        self.log = EventLog()
        self.toasts = ToastThrottle()
        self._log_lock = threading.Lock()  # the event log is written by GUI callbacks and the render thread
        self.controller: str | None = None
        self.command_state: dict | None = None
        self.sim_time_s: float | None = None
        self.q = np.array(INDY7.q_home_rad)
        self._sys_tool: dict | None = None
        self._texts: dict[str, str] = {}
        self._drawn_obstacles: tuple = ()  # the drawn obstacles less their positions
        self._obstacle_handles: list = []
        self._have_depth = False
        self._next_panels = 0.0
        self._rate_counts, self._rate_t, self.rates_hz = dict(bus.counts), time.monotonic(), {}
        self._build_scene()
        self._build_gui()

    # ================================================================== construction
    def _build_scene(self) -> None:
        from viser.extras import ViserUrdf

        s = self.server.scene
        s.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = (1.55, -1.45, 1.05), (0.3, 0.0, 0.3), (0.0, 0.0, 1.0)
        c, size = _center_size(INDY7.table.lower_m, INDY7.table.upper_m)
        s.add_box("/cell/table", color=(196, 186, 170), dimensions=size, position=c, cast_shadow=False)
        s.add_grid("/cell/grid", width=size[0], height=size[1], cell_size=0.1, section_size=0.5,
                   position=(c[0], c[1], 0.001), cell_color=(170, 160, 145), section_color=(120, 110, 100))
        ws = INDY7.workspace
        c, size = _center_size(ws.lower_m, ws.upper_m)
        self.workspace = s.add_box("/cell/workspace", color=(60, 120, 220), dimensions=size, position=c,
                                   wireframe=True)
        cam_spec = INDY7.camera
        s.add_camera_frustum("/cell/camera", fov=np.deg2rad(cam_spec.vfov_deg),
                             aspect=cam_spec.width_px / cam_spec.height_px, scale=0.07, thickness=0.006,
                             color=(90, 90, 90),
                             wxyz=matrix_to_quat(cam_spec.R_base_cam()), position=cam_spec.position_m)
        self.urdf = ViserUrdf(self.server, Path(URDF_PATH), root_node_name="/robot")
        self._n_actuated = len(self.urdf.get_actuated_joint_names())
        self._update_robot(self.q, 0.0)
        self.tool_box = s.add_box("/tool", color=(255, 150, 40), dimensions=Tool().size, opacity=0.35,
                                  cast_shadow=False)
        # Translation only: the orientation is typed (rpy). The browser's rotation handles report
        # equivalent-looking but different quaternions (seen: yaw flipped by pi), which would surprise users.
        self.goal_gizmo = s.add_transform_controls("/goal/gizmo", scale=0.2, line_width=2.0, disable_rotations=True,
                                                   position=HOME_GOAL_M, wxyz=goal_wxyz(DEFAULT_RPY))
        self.goal_accepted = s.add_frame("/goal_accepted", axes_length=0.07, axes_radius=0.005,
                                         origin_radius=0.012, origin_color=(40, 200, 90), visible=False)
        self.depth_cloud = s.add_point_cloud("/sensing/depth", points=np.zeros((1, 3), np.float32),
                                             colors=(0, 0, 0), point_size=0.005,
                                             point_shape="circle", visible=False)
        self.voxels: dict[str, viser.BatchedMeshHandle | None] = {"voxels": None, "occupancy": None}
        self._voxel_digest: dict[str, int] = {}
        self._voxel_count = {"voxels": 0, "occupancy": 0}
        self._voxel_size = {"voxels": 0.0, "occupancy": 0.0}
        self._voxel_t = {"voxels": -np.inf, "occupancy": -np.inf}  # monotonic time of the last grid

    def _build_gui(self) -> None:
        g = self.server.gui
        g.configure_theme(control_layout="fixed", control_width="large", show_share_button=False,
                          brand_color=(40, 110, 200))
        self.html_alert = g.add_html(self.log.alert_html())
        self.md_state = g.add_markdown(state_markdown(None, None, None))
        with g.add_folder("Operate"):
            self.mode = g.add_dropdown("Mode", ("Engage", "Protective"), initial_value="Engage",
                                       hint="Engage: the tool may touch; Protective: it may not")
            self.goal_xyz = g.add_vector3("Goal xyz (m)", HOME_GOAL_M, step=0.01,
                                          hint="TCP target in the base frame; or drag the gizmo")
            self.goal_rpy = g.add_vector3("Goal rpy (rad)", tuple(round(v, 4) for v in DEFAULT_RPY), step=0.01)
            self.btn_goal = g.add_button("Send goal", color="green", icon=viser.Icon.SEND)
            self.btn_stop = g.add_button("Stop", color="red", icon=viser.Icon.PLAYER_STOP,
                                         hint="Controlled stop: hold until the next goal")
        with g.add_folder("Safety critic"):
            self.plot = g.add_uplot(
                self.critic.uplot_data(time.time()),
                (
                    {"label": "t (s)"},
                    {"label": "body", "stroke": "#2f6fd6", "width": 2},
                    {"label": "tool", "stroke": "#e08a1e", "width": 2},
                    {"label": f"switch {self.critic.threshold:g}", "stroke": "#d33", "width": 1, "dash": [6, 4]},
                ),
                scales={"x": {"time": False, "auto": True}, "y": {"auto": False, "range": (0.0, 1.0)}},
                aspect=2.2,
            )
        with g.add_folder("Health"):
            self.html_health = g.add_html(health_html({}))
        with g.add_folder("Latency"):
            self.md_latency = g.add_markdown(latency_markdown({}))
        with g.add_folder("Tool box (TCP frame)"):
            t = Tool()
            size_rng, offset_rng = C.tool_slider_ranges()  # the trained tool range (the interface enforces it)
            self.tool_size = [g.add_slider(f"size {a} (m)", *size_rng[i], 0.005, t.size[i])
                              for i, a in enumerate("xyz")]
            self.tool_offset = [g.add_slider(f"offset {a} (m)", *offset_rng[i], 0.005, t.offset[i])
                                for i, a in enumerate("xyz")]
            self.btn_tool = g.add_button("Apply tool", icon=viser.Icon.TOOL)
        with g.add_folder("Simulation") as self.sim_folder:
            names = list_scenarios()
            self.scenario = g.add_dropdown("Scenario", names, initial_value=names[0] if names else None)
            self.btn_scenario = g.add_button("Load scenario", icon=viser.Icon.PLAYER_PLAY)
            self.ob_shape = g.add_dropdown("Obstacle", ("box", "cylinder"), initial_value="box")
            self.ob_size = g.add_vector3("size (m)", (0.1, 0.1, 0.3), step=0.01,
                                         hint="box: x y z extents; cylinder: radius, height (3rd ignored)")
            self.ob_pos = g.add_vector3("position (m)", (0.5, 0.3, 0.15), step=0.01)
            self.btn_add = g.add_button("Add obstacle", icon=viser.Icon.PLUS)
            self.btn_clear = g.add_button("Clear obstacles", icon=viser.Icon.TRASH)
        with g.add_folder("Recording", expand_by_default=False) as self.rec_folder:
            self.rec_name = g.add_text("File name prefix", "", hint="optional; the recorder picks the folder")
            self.btn_rec_start = g.add_button("Start recording", color="red", icon=viser.Icon.PLAYER_RECORD)
            self.btn_rec_stop = g.add_button("Stop recording", icon=viser.Icon.PLAYER_STOP)
            self.md_recorder = g.add_markdown(recorder_markdown(None, False))
        with g.add_folder("Layers", expand_by_default=False):
            self.show = {name: g.add_checkbox(label, True) for name, label in (
                ("depth", "depth point cloud"), ("voxels", "voxel input"), ("occupancy", "predicted occupancy"),
                ("workspace", "workspace box"), ("obstacles", "obstacles (sim)"))}
        with g.add_folder("Events", expand_by_default=False):
            self.md_events = g.add_markdown(self.log.markdown())
        self._wire_callbacks()

    def _wire_callbacks(self) -> None:
        def user(handler):  # ignore updates the server made itself (client is None)
            return lambda ev: None if ev.client is None else handler()

        self.mode.on_update(user(lambda: self._submit(lambda: C.mode_command(self.mode.value))))
        self.btn_goal.on_click(lambda _: self._submit(lambda: C.goal_command(self.goal_xyz.value,
                                                                              self.goal_rpy.value)))
        self.btn_stop.on_click(lambda _: self._submit(C.stop_command))
        self.btn_tool.on_click(lambda _: self._submit(lambda: C.tool_command(*self._tool_values())))
        self.btn_scenario.on_click(lambda _: self._submit(lambda: C.scenario_command(str(self.scenario.value))))
        self.btn_add.on_click(lambda _: self._submit(lambda: C.add_obstacle_command(
            [ob.to_dict() for ob in self._obstacles_now()], str(self.ob_shape.value), self.ob_size.value,
            self.ob_pos.value)))
        self.btn_clear.on_click(lambda _: self._submit(C.clear_obstacles_command))
        self.btn_rec_start.on_click(lambda _: self._submit(lambda: C.recorder_start_command(self.rec_name.value)))
        self.btn_rec_stop.on_click(lambda _: self._submit(C.recorder_stop_command))
        self.goal_xyz.on_update(user(self._goal_inputs_changed))
        self.goal_rpy.on_update(user(self._goal_inputs_changed))
        self.goal_gizmo.on_update(lambda _: self._gizmo_moved())
        self.show["workspace"].on_update(lambda _: setattr(self.workspace, "visible", self.show["workspace"].value))

    # ================================================================== GUI callbacks (viser threads)
    def _submit(self, build) -> None:
        try:
            out = build()
        except CommandError as exc:
            with self._log_lock:
                self.log.refuse(str(exc))
            self._notify("Not sent", str(exc))
            return
        self.bus.send(out)
        with self._log_lock:
            self.log.sent(out.attr, out.payload)

    def _tool_values(self) -> tuple[list[float], list[float]]:
        return [s.value for s in self.tool_size], [s.value for s in self.tool_offset]

    def _gizmo_moved(self) -> None:
        self.goal_xyz.value = tuple(round(float(v), 3) for v in self.goal_gizmo.position)

    def _goal_inputs_changed(self) -> None:
        self.goal_gizmo.position = tuple(self.goal_xyz.value)
        self.goal_gizmo.wxyz = goal_wxyz(self.goal_rpy.value)

    def _notify(self, title: str, body: str) -> None:
        for client in self.server.get_clients().values():
            client.add_notification(title, body, color="red", auto_close_seconds=8.0)

    # ================================================================== render thread
    def render_loop(self, stop: threading.Event) -> None:
        """``render_once`` at ``render_hz`` while a browser is connected, at ``idle_render_hz`` while none is
        (waking every 0.2 s to look, so a browser that connects gets the full rate at once)."""
        next_t, last_error_t = time.monotonic(), -1e9
        while not stop.is_set():
            try:
                self.render_once(time.time_ns())
            except Exception:  # a bad frame must not kill the view; the next one may be fine
                if time.monotonic() - last_error_t > 5.0:  # log it, but not 15 times a second
                    last_error_t = time.monotonic()
                    log.exception("dashboard render step failed")
            last_t = next_t
            while not stop.is_set():
                watched = bool(self.server.get_clients())
                next_t = last_t + 1.0 / (self.cfg.render_hz if watched else self.cfg.idle_render_hz)
                wait = next_t - time.monotonic()
                if wait <= 0:
                    next_t = max(next_t, time.monotonic())  # late: render now, no catch-up burst after
                    break
                stop.wait(wait if watched else min(wait, 0.2))

    def render_once(self, now_ns: int) -> None:
        with self.server.atomic():
            self._joint_state()
            self._joint_command()
            self._command_state()
            self._depth()
            for name in ("voxels", "occupancy"):
                self._voxels(name)
            self._critic()
            self._header_only("policy_target", M.PolicyTarget)
            self._obstacles()
            self.plot.data = self.critic.uplot_data(now_ns * 1e-9)
        self._events()
        self._panels(now_ns)

    def _decode(self, name: str, cls):
        item = self.bus.take(name)
        if item is None:
            return None
        payload, recv_ns = item
        try:
            msg = M.decode_stream(name, payload)  # the bus key's limits and checks
        except M.DecodeError as exc:
            log.debug("%s: %s", name, exc)
            return None
        self.latency.record(name, msg.header, recv_ns)
        return msg

    def _update_robot(self, q, gripper_m: float) -> None:
        cfg = np.zeros(self._n_actuated)
        cfg[:6] = q
        cfg[6:] = np.clip(gripper_m, 0.0, INDY7.gripper.stroke_m)  # both fingers open symmetrically
        self.urdf.update_cfg(cfg)

    def _joint_state(self) -> None:
        js = self._decode("joint_state", M.JointState)
        if js is None:
            return
        try:
            self.q = M.finite_vector(js.q_rad, 6, "JointState.q_rad")
        except M.DecodeError:
            return
        self.sim_time_s = js.sim_time_s
        self._update_robot(self.q, js.gripper_m if np.isfinite(js.gripper_m) else 0.0)
        size, offset = self._tool_values()
        centre, wxyz = tool_box_pose(self.q, Tool(tuple(size), tuple(offset)))  # type: ignore[arg-type]
        self.tool_box.dimensions = tuple(size)
        self.tool_box.position, self.tool_box.wxyz = centre, wxyz

    def _joint_command(self) -> None:
        jc = self._decode("joint_command", M.JointCommand)
        if jc is not None:
            self.controller = jc.controller

    def _command_state(self) -> None:
        item = self.bus.take("command_state")
        if item is None:
            return
        try:
            cs = command_state_json(item[0])  # validated and normalised (a CommandError is a ValueError)
        except ValueError:
            return
        if not isinstance(cs, dict):
            return
        self.command_state = cs
        goal = cs.get("goal")
        if isinstance(goal, dict):
            self.goal_accepted.position = goal.get("position", HOME_GOAL_M)
            self.goal_accepted.wxyz = goal_wxyz(goal.get("rpy", DEFAULT_RPY))
        self.goal_accepted.visible = isinstance(goal, dict)
        # Follow what the system runs (at start, and whenever any client changes it). The mode dropdown sends on
        # every pick, so it has no unsent edit to keep: it is compared with itself. (Compared with the last mode
        # seen, it stayed wrong when the render loop missed a sample: this dashboard's pick and another client's,
        # both taken within one frame.) The tool sliders hold unsent edits: only a change of the system's tool
        # moves them, so they are not overwritten twice a second.
        if cs.get("mode") in ("engage", "protective") and self.mode.value != cs["mode"].capitalize():
            self.mode.value = cs["mode"].capitalize()
        tool = cs.get("tool") or {}
        if tool != self._sys_tool:
            self._sys_tool = tool
            for handles, key in ((self.tool_size, "size"), (self.tool_offset, "offset")):
                if isinstance(tool.get(key), list) and len(tool[key]) == 3:
                    for h, v in zip(handles, tool[key]):
                        h.value = float(v)

    def _depth(self) -> None:
        frame = self._decode("depth", M.DepthFrame)
        visible = self.show["depth"].value
        self.depth_cloud.visible = visible and self._have_depth
        if frame is None or not visible:
            return
        try:
            pts = depth_points(frame, self.cfg.depth_stride, self.cfg.max_points, self.cfg.depth_min_z_m)
        except M.DecodeError as exc:
            log.debug("depth: %s", exc)
            return
        if len(pts):
            self.depth_cloud.points, self.depth_cloud.colors = pts, height_colors(pts)
            self._have_depth = self.depth_cloud.visible = True

    def _voxels(self, name: str) -> None:
        grid = self._decode(name, M.VoxelGrid)
        now = time.monotonic()
        if grid is not None:
            self._voxel_t[name] = now
        handle = self.voxels[name]
        if handle is not None:  # a stale grid is not drawn as if perception still saw it (it hides what is behind)
            handle.visible = (self.show[name].value and self._voxel_count[name] > 0
                              and now - self._voxel_t[name] < PERCEPTION_MAX_AGE_S)
        if grid is None or not self.show[name].value:
            return
        digest = hash((bytes(grid.data), tuple(grid.dims), tuple(grid.origin_m), grid.voxel_m))
        if digest == self._voxel_digest.get(name):
            return  # unchanged grid: resending it would only make the browser rebuild the same mesh
        self._voxel_digest[name] = digest
        try:
            v = voxel_view(grid, self.cfg.voxel_threshold, self.cfg.max_voxels)
        except M.DecodeError as exc:
            log.debug("%s: %s", name, exc)
            return
        n = len(v.positions_m)
        base = VOXEL_COLOR if name == "voxels" else OCCUPANCY_COLOR
        colours = ((0.55 + 0.45 * (v.values[:, None] / 255.0)) * base).astype(np.uint8)  # denser = brighter
        wxyzs = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1))
        if handle is not None and n == self._voxel_count[name] and v.voxel_m == self._voxel_size[name]:
            handle.batched_positions, handle.batched_colors = v.positions_m, colours  # same count: patch in place
        else:  # new count or size: one new batched mesh (the old one is replaced by name)
            self.voxels[name] = self.server.scene.add_batched_meshes_simple(
                f"/perception/{name}", CUBE_VERTICES * np.float32(0.9 * v.voxel_m), CUBE_FACES,
                batched_wxyzs=wxyzs, batched_positions=v.positions_m, batched_colors=colours,
                opacity=0.45 if name == "voxels" else 0.75, cast_shadow=False, receive_shadow=False,
                visible=n > 0,
            )
        self._voxel_count[name], self._voxel_size[name] = n, v.voxel_m

    def _critic(self) -> None:
        c = self._decode("critic", M.Critic)
        if c is None:
            return
        v = np.array([c.body, c.tool])
        if np.all(np.isfinite(v)) and np.all((v >= 0) & (v <= 1)):
            self.critic.append(time.time(), float(v[0]), float(v[1]))

    def _header_only(self, name: str, cls) -> None:
        self._decode(name, cls)

    def _obstacles_now(self):
        # Moved on from the last sim status answer (2 Hz polls; a late one keeps the last) by their velocity.
        return obstacles_from_status(self.bus.sim_status, time.monotonic() - self.bus.sim_status_t,
                                     SIM_STATUS_MAX_AGE_S)

    def _obstacles(self) -> None:
        """Scene nodes are (re)made only when the obstacle set changes; moves only set their position (a
        node re-added every frame is re-mounted by the client and, at 10 Hz, never gets drawn)."""
        obs = self._obstacles_now() if self.show["obstacles"].value else ()
        shapes = tuple(replace(ob, position=(0.0, 0.0, 0.0)) for ob in obs)
        if shapes != self._drawn_obstacles:
            for h in self._obstacle_handles:
                h.remove()
            s, color = self.server.scene, (150, 95, 200)
            self._obstacle_handles = [
                s.add_box(f"/obstacles/{i}", color=color, dimensions=ob.size, position=ob.position, opacity=0.85,
                          wxyz=matrix_to_quat(rot_z(ob.yaw)))
                if ob.shape == "box" else
                s.add_cylinder(f"/obstacles/{i}", radius=ob.size[0], height=ob.size[1], color=color,
                               position=ob.position, opacity=0.85)
                for i, ob in enumerate(obs)
            ]
            self._drawn_obstacles = shapes
            return
        for h, ob in zip(self._obstacle_handles, obs):
            if not np.allclose(h.position, ob.position, atol=1e-4):  # 0.1 mm: static ones send nothing
                h.position = ob.position

    def _events(self) -> None:
        events = self.bus.take_events()
        with self._log_lock:
            for ev in events:
                self.log.add_event(ev)
            alert, events_md = self.log.alert_html(), self.log.markdown()
        for ev in events:
            if ev.get("level") == "error" and (toast := self.toasts.admit(ev, time.monotonic())) is not None:
                self._notify(*toast)
        self._set_text("alert", self.html_alert, alert)
        self._set_text("events", self.md_events, events_md)
        critic = self.critic.latest()
        st = self.bus.status or {}
        if critic is None and isinstance(st.get("critic"), dict):
            critic = (st["critic"].get("body", 0.0), st["critic"].get("tool", 0.0))
        self._set_text("state", self.md_state, state_markdown(self.controller or st.get("controller"),
                                                              self.command_state, critic, self.sim_time_s,
                                                              st.get("controller_name"), st.get("perception")))

    def _panels(self, now_ns: int) -> None:
        now = time.monotonic()
        if now < self._next_panels:
            return
        self._next_panels = now + PANEL_PERIOD_S
        counts, dt = dict(self.bus.counts), now - self._rate_t
        self.rates_hz = {k: (counts[k] - self._rate_counts.get(k, 0)) / dt for k in counts}
        self._rate_counts, self._rate_t = counts, now
        alive = self.bus.health.snapshot()
        self.sim_folder.visible = bool(alive.get("sim"))
        self._set_text("health", self.html_health, health_html(alive))
        self._set_text("recorder", self.md_recorder, recorder_markdown(self.bus.recorder_status,
                                                                        bool(alive.get("recorder"))))
        self._set_text("latency", self.md_latency, latency_markdown(self.latency.summary(now_ns), self.rates_hz))

    def _set_text(self, key: str, handle, text: str) -> None:
        if self._texts.get(key) != text:  # only send what changed
            self._texts[key] = text
            handle.content = text

"""Pure parts of the browser dashboard (``services/dashboard``): no viser, no Zenoh, tested without a browser.

- :mod:`.scene`: decoded messages -> what the 3D view draws (voxel instances, depth points, tool box pose);
- :mod:`.latency`: per-stage and end-to-end latency from message headers, p50/p99 over a window;
- :mod:`.history`: the critic's scrolling plot buffers (with the switch threshold line);
- :mod:`.commands`: JSON commands built from GUI values and validated with ``cobotguard.interface.commands``;
- :mod:`.panels`: the text panels (health, controller, events and rejections).
"""

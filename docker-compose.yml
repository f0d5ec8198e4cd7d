# GENERATED from shared/cobotguard/graph.py by `python -m cobotguard.graph --write`: edit the graph, not this
# file (tests/test_graph.py fails when it is stale).
#
# cobotguard on Docker compose: `make docker-up` (builds what is missing, then `up -d`), or by hand:
#   make docker-base docker-build && docker-compose up -d     (or `docker compose up -d`)
# Works with both the `docker compose` plugin and the `docker-compose` 1.29 tool (no `version:` key, no
# features newer than the compose spec of 1.29). Configuration by environment (or an `.env` file here):
#   COBOTGUARD_ROBOT          robot key chunk of every key (default indy7)
#   COBOTGUARD_LOG            log level of every service (default INFO)
#   COBOTGUARD_ROUTER_PORT    host port of the router, published on 127.0.0.1 only (default 7447): host tools
#                             connect with COBOTGUARD_ZENOH_CONNECT=tcp/127.0.0.1:<port>
#   COBOTGUARD_<NODE>_ARGS    extra `cobotguard <node>` arguments, e.g. COBOTGUARD_SIM_ARGS=`--scenario crossing_0.2
#                             --no-camera`, COBOTGUARD_IK_ARGS, COBOTGUARD_DASHBOARD_ARGS, COBOTGUARD_RECORDER_ARGS
#   COBOTGUARD_DASHBOARD_PORT host port of the dashboard, on 127.0.0.1 only (default 8080)
#   BASE_IMAGE                base of every image (default: the public python:3.11-slim-bookworm; on machines
#                             without a registry `make docker-base` builds a local image under that name)
# Profiles: (none) the nodes of the graph that need no GPU, with the sim; `gpu` adds the torch nodes (perception,
# policy); `real` adds the Indy7 bridge and the RealSense bridge, which run *in place of* the sim: `--profile real
# up -d --scale sim=0` (what `make docker-up ARM=real` runs; the bridges neither move the arm nor publish depth
# while a sim is alive on the bus).
#
# Topology (Zenoh): the router is found by its service name; every other service is a peer that connects to it,
# listens on all container interfaces (peers gossip their locators through the router and connect to each
# other directly), multicast scouting off (it fails silently in containers).

x-build: &build
  context: .
  dockerfile: docker/Dockerfile
  target: core
  args:
    BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim-bookworm}

x-env: &env
  COBOTGUARD_ROBOT: ${COBOTGUARD_ROBOT:-indy7}
  COBOTGUARD_LOG: ${COBOTGUARD_LOG:-INFO}
  COBOTGUARD_PRIORITY: ${COBOTGUARD_PRIORITY:-on}
  COBOTGUARD_ZENOH_CONNECT: tcp/router:7447
  COBOTGUARD_ZENOH_LISTEN: tcp/0.0.0.0:0

# Health = the service's liveliness token on the bus (`cobotguard health <service>`: a Zenoh client that asks
# the router for alive/<service>; ~0.25 s of CPU). A service holds it only while its loops meet their
# deadlines (cobotguard.node). Each service restates `test` with its own name.
x-health: &health
  interval: 5s
  timeout: 5s
  retries: 3
  start_period: 30s

x-service: &service
  image: cobotguard:core
  build: *build
  init: true  # a real PID 1 that forwards SIGTERM and reaps; services stop cleanly on `down`
  restart: unless-stopped  # a node ends with exit 70 when a supervised loop crashes: compose starts it again
  stop_grace_period: 5s
  environment: *env
  logging:
    driver: json-file
    options: { max-size: 10m, max-file: "3" }

x-needs-router: &needs-router
  router:
    condition: service_healthy

# For the torch nodes (profile gpu, image learn): one NVIDIA GPU (needs the NVIDIA container toolkit). Spelled as
# `deploy: *gpu` beside `<<: *service`, not as a merge of two anchors: which of `<<: [*a, *b]` wins differs
# between YAML libraries (PyYAML 6.0 and 6.0.4 disagree).
x-gpu: &gpu
  resources:
    reservations:
      devices:
        - driver: nvidia
          count: 1
          capabilities: [gpu]

services:
  router:
    <<: *service
    command: ["router"]
    environment:
      <<: *env
      COBOTGUARD_ZENOH_LISTEN: tcp/0.0.0.0:7447
      COBOTGUARD_ZENOH_CONNECT: tcp/127.0.0.1:7447  # only its own health check connects
    ports:
      - "127.0.0.1:${COBOTGUARD_ROUTER_PORT:-7447}:7447"
    cpu_shares: 9537
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "router", "--quiet"] }

  sim:
    <<: *service
    command: sim ${COBOTGUARD_SIM_ARGS:-}
    depends_on: *needs-router
    cpu_shares: 9537
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "sim", "--quiet"] }

  # indy7_bridge (image bridge: core + the bridge extra, neuromeka without its pins) runs in the real profile
  # only, in place of the sim: `make docker-up ARM=real` (compose `--profile real up -d --scale sim=0`). The
  # controller's address goes in COBOTGUARD_INDY7_BRIDGE_ARGS='--robot-ip 192.168.0.10' (docs/real_robot.md). It
  # refuses to move while a sim is alive on the bus.
  indy7_bridge:
    <<: *service
    image: cobotguard:bridge
    build: { <<: *build, target: bridge }
    profiles: ["real"]
    command: indy7_bridge ${COBOTGUARD_INDY7_BRIDGE_ARGS:-}
    depends_on: *needs-router
    cpu_shares: 9537
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "indy7_bridge", "--quiet"] }

  # realsense_bridge (image bridge: core + the bridge extra, pyrealsense2 and libusb) runs in the real profile
  # only, in place of the sim's camera. It reads the camera extrinsics ./calibration/camera_extrinsics.yaml
  # (`cobotguard calibrate-camera` writes it; read-only here) and refuses to start without it. The camera over
  # USB: /dev/bus/usb mounted and USB character devices (major 189) allowed, so a camera that re-enumerates
  # (unplugged, reset) is found again; the host needs librealsense's udev rule for a non-root user
  # (docs/real_robot.md). Other modes: COBOTGUARD_REALSENSE_BRIDGE_ARGS='--width-px 640 --height-px 480'.
  realsense_bridge:
    <<: *service
    image: cobotguard:bridge
    build: { <<: *build, target: bridge }
    profiles: ["real"]
    command: realsense_bridge ${COBOTGUARD_REALSENSE_BRIDGE_ARGS:-}
    volumes:
      - ./calibration:/var/lib/cobotguard/calibration:ro
      - /dev/bus/usb:/dev/bus/usb
    device_cgroup_rules: ["c 189:* rmw"]
    depends_on: *needs-router
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "realsense_bridge", "--quiet"] }

  # ik needs no sim to start: without joint state it holds, and picks the arm up when the state appears. It runs
  # the nominal controller; with the gpu profile (perception and policy) set COBOTGUARD_IK_ARGS='--controller
  # ours' (`cobotguard launch` does so itself when both model files exist).
  ik:
    <<: *service
    command: ik ${COBOTGUARD_IK_ARGS:-}
    depends_on: *needs-router
    cpu_shares: 9537
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "ik", "--quiet"] }

  # perception (torch, image learn) runs in the gpu profile only, on the GPU; the default profile stays
  # torch-free. Its model comes from the checkout's models/ (read-only); on the CPU it runs with `cobotguard
  # launch` or `cobotguard perception`.
  perception:
    <<: *service
    image: cobotguard:learn
    build: { <<: *build, target: learn }
    profiles: ["gpu"]
    deploy: *gpu
    command: perception --device cuda ${COBOTGUARD_PERCEPTION_ARGS:-}
    volumes:
      - ./models:/var/lib/cobotguard/models:ro
    depends_on: *needs-router
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "perception", "--quiet"] }

  # policy (torch, image learn) runs in the gpu profile only, beside perception; its model comes from the
  # checkout's models/ (read-only). On the CPU it runs with `cobotguard launch` or `cobotguard policy`.
  policy:
    <<: *service
    image: cobotguard:learn
    build: { <<: *build, target: learn }
    profiles: ["gpu"]
    deploy: *gpu
    command: policy --device cuda ${COBOTGUARD_POLICY_ARGS:-}
    volumes:
      - ./models:/var/lib/cobotguard/models:ro
    depends_on: *needs-router
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "policy", "--quiet"] }

  # The dashboard (viser) listens on all interfaces inside its container; the host sees it on 127.0.0.1 only.
  dashboard:
    <<: *service
    image: cobotguard:ui
    build: { <<: *build, target: ui }
    command: dashboard --host 0.0.0.0 --port 8080 ${COBOTGUARD_DASHBOARD_ARGS:-}
    ports:
      - "127.0.0.1:${COBOTGUARD_DASHBOARD_PORT:-8080}:8080"
    depends_on: *needs-router
    cpu_shares: 336
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "dashboard", "--quiet"] }

  # The recorder waits for `recorder/start` (or `--autostart` in COBOTGUARD_RECORDER_ARGS); MCAP files go to the
  # `recordings` volume (`docker cp` or `docker run -v cobotguard_recordings:/r ...` to get them out).
  recorder:
    <<: *service
    image: cobotguard:ui
    build: { <<: *build, target: ui }
    command: recorder --recorder.out-dir /var/lib/cobotguard/recordings ${COBOTGUARD_RECORDER_ARGS:-}
    volumes:
      - recordings:/var/lib/cobotguard/recordings
    depends_on: *needs-router
    healthcheck: { <<: *health, test: ["CMD", "cobotguard", "health", "recorder", "--quiet"] }

volumes:
  recordings:

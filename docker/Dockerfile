# cobotguard images: one Dockerfile, a shared build stage, one small target per dependency set.
#
#   core   router, sim, ik (and every service that needs only the base dependencies): no torch, no viser
#   ui     core + the `ui` extra less rerun-sdk (dashboard, recorder; rerun is for offline viewing)
#   bridge core + the `bridge` extra and neuromeka without its pins (indy7_bridge, realsense_bridge; profile `real`)
#   learn  core + the `learn` extra (perception, policy; torch)
#
# Each service runs the same image with its own command (`cobotguard <service>`), set in docker-compose.yml.
#
# BASE_IMAGE defaults to the public Python image. On machines without a registry `make docker-base` builds a
# local image under that same name (debootstrap + docker import), so this file needs no branch per machine.
#
# Dependencies: from docker/wheels/ when it holds wheels (`make docker-wheels` fills it on the host with
# `pip download`, which trusts the host's TLS proxy), else from PyPI. Either way only the virtualenv reaches
# the final image: no wheels, no CA bundle, no pip cache.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
COPY docker/wheels/ /wheels/
COPY docker/requirements.py docker/install.sh /docker/
COPY pyproject.toml /src/
# The dependency layer depends only on pyproject.toml (and the wheelhouse): source edits don't reinstall it.
RUN sh /docker/install.sh deps /src/pyproject.toml && sh /docker/install.sh slim

# The package itself, staged apart (/opt/app mirrors the paths it has in the venv) so that a source edit
# rebuilds only this small layer, not the ~400 MB dependency layer of the images.
FROM build AS build-app
COPY setup.py README.md /src/
COPY shared /src/shared
COPY services /src/services
COPY training /src/training
RUN sh /docker/install.sh self /src && sh /docker/install.sh stage /opt/app

# Runtime images: the base plus the virtualenv, nothing else.
FROM ${BASE_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    COBOTGUARD_ROBOT=indy7 \
    COBOTGUARD_ZENOH_CONNECT=tcp/router:7447 \
    COBOTGUARD_ZENOH_LISTEN=tcp/0.0.0.0:0
# Libraries the wheels link against but don't bundle (Pinocchio: libgomp; Boost: libquadmath). The local base
# from `make docker-base` has them already; the public image gets them from Debian.
RUN ldconfig -p | grep -q libgomp.so.1 && ldconfig -p | grep -q libquadmath.so.0 || { \
      apt-get update && apt-get install -y --no-install-recommends libgomp1 libquadmath0 && \
      rm -rf /var/lib/apt/lists/*; }
RUN useradd --uid 10001 --home-dir /var/lib/cobotguard --create-home cobotguard
WORKDIR /var/lib/cobotguard
USER cobotguard
# Mount point of the recorder's volume; a fresh named volume takes this owner.
RUN mkdir -p /var/lib/cobotguard/recordings
ENTRYPOINT ["cobotguard"]
CMD ["--help"]

FROM runtime AS core
COPY --from=build /opt/venv /opt/venv
COPY --from=build-app /opt/app/ /

# The classic builder (no BuildKit here) builds every stage *before* the target in file order, so the big
# targets come after `core`, and every build names its --target (compose does).
FROM build AS build-ui
# rerun-sdk (~500 MB) is only used by offline tools (`.rrd` export, replay), not by any service.
ARG UI_EXCLUDE=rerun-sdk
RUN sh /docker/install.sh deps /src/pyproject.toml ui "$UI_EXCLUDE" && sh /docker/install.sh slim

FROM runtime AS ui
COPY --from=build-ui /opt/venv /opt/venv
COPY --from=build-app /opt/app/ /

# The Indy7 bridge: the extra, then the packages installed without their dependencies (pyproject.toml
# [tool.cobotguard.no-deps]: neuromeka's own pins would downgrade numpy and protobuf). Before `learn` in the file,
# so building the bridge never builds torch; building `learn` passes through here (DOCKER_EXTRAS needs `bridge`).
FROM build AS build-bridge
RUN sh /docker/install.sh deps /src/pyproject.toml bridge && sh /docker/install.sh nodeps /src/pyproject.toml bridge \
    && sh /docker/install.sh slim

FROM runtime AS bridge
# pyrealsense2's wheel links libusb-1.0 and libudev (its RSUSB backend: no kernel module) but does not bundle them.
# The local base from `make docker-base` has them already; the public image gets them from Debian.
USER root
RUN ldconfig -p | grep -q libusb-1.0.so.0 && ldconfig -p | grep -q libudev.so.1 || { \
      apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libudev1 && \
      rm -rf /var/lib/apt/lists/*; }
USER cobotguard
COPY --from=build-bridge /opt/venv /opt/venv
COPY --from=build-app /opt/app/ /

FROM build AS build-learn
RUN sh /docker/install.sh deps /src/pyproject.toml learn && sh /docker/install.sh slim

FROM runtime AS learn
COPY --from=build-learn /opt/venv /opt/venv
COPY --from=build-app /opt/app/ /

# The image deploy/compose.yaml runs (not built in CI). EXTRAS picks what it can run:
#   edge,sim,gateway (default: router, sim, controller, gateway; no torch), all (+ policy, recorder).
#   docker build -f deploy/Dockerfile --build-arg EXTRAS=all -t compvla:gpu .
FROM python:3.12-slim-bookworm
ARG EXTRAS=edge,sim,gateway
# Mesa EGL for MuJoCo's off-screen rendering (MUJOCO_GL=egl); FFmpeg for lerobot's video decoding.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 \
    && case ",$EXTRAS," in *,all,*|*,policy,*|*,recorder,*) apt-get install -y --no-install-recommends ffmpeg ;; esac \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/compvla
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
RUN python -m venv .venv && .venv/bin/pip install --no-cache-dir ".[${EXTRAS}]"
# Configs only: credentials are mounted at run time (compose secrets), never baked in.
COPY deploy/zenoh deploy/zenoh
ENV PATH=/opt/compvla/.venv/bin:$PATH
RUN useradd --system --uid 10001 --home-dir /var/lib/compvla --create-home compvla
USER compvla

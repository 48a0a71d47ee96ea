# syntax=docker/dockerfile:1
# One image for every CLARE process: the command picks the role (`clare serve`, `clare worker`,
# `clare db upgrade`). Build from the repository root:
#   docker build -f docker/Dockerfile -t clare .                              # CPU torch
#   docker build -f docker/Dockerfile -t clare:cuda \
#     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .    # CUDA torch, for GPU workers
# Without a container engine or registry: docker/build_image.sh (buildah, a debootstrapped base).
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------------------------------------- build
FROM ${PYTHON_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Or a directory of wheels holding torch, mounted into the build (docker/build_image.sh mounts this
# machine's: buildah bud -v /opt/wheels:/wheels:ro --build-arg TORCH_WHEELS=/wheels); when set, torch
# comes from there instead of TORCH_INDEX_URL.
ARG TORCH_WHEELS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends build-essential \
 && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/clare
ENV PATH=/opt/clare/bin:$PATH
# torch first, from the index the build argument names (the CPU build unless told otherwise), so the
# project's torch range is already satisfied and pip never swaps it for PyPI's default CUDA build.
RUN pip install --upgrade pip \
 && if [ -n "${TORCH_WHEELS}" ]; then \
      pip install --find-links "${TORCH_WHEELS}" "torch==${TORCH_VERSION}"; \
    else \
      pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"; \
    fi
WORKDIR /app
# The robot's client, which the service depends on (the words they share), is a distribution of its own.
COPY client ./client
RUN pip install ./client
# Dependencies in their own layer: a change of the code alone does not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p clare clare_cli service worker \
 && pip install '.[sim,text]' \
 && pip uninstall -y clare
COPY clare ./clare
COPY clare_cli ./clare_cli
COPY service ./service
COPY worker ./worker
COPY migrations ./migrations
COPY assets ./assets
# Editable: `clare db upgrade` finds migrations/ beside the packages, as in a checkout.
RUN pip install --no-deps -e . \
 && python -m compileall -q clare clare_cli service worker migrations
# Routing's native scoring kernel, built here because the runtime has no compiler: for x86-64-v3, so it
# loads on any x86 CPU with AVX2 and FMA; elsewhere routing scores with torch (clare/continual/native.py).
RUN if [ "$(uname -m)" = x86_64 ]; then \
      CLARE_NATIVE_DIR=/opt/clare/native CLARE_NATIVE_MARCH=x86-64-v3 \
      python -c "from clare.continual import native; assert native.kernel() is not None"; \
    fi

# -------------------------------------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE} AS runtime
# Runtime libraries only (no compiler): EGL/GL for MuJoCo's offscreen rendering of rgb evaluations.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --home-dir /var/lib/clare --create-home clare
COPY --from=build /opt/clare /opt/clare
COPY --from=build /app /app
ENV PATH=/opt/clare/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=egl \
    CLARE_NATIVE_DIR=/opt/clare/native \
    CLARE_NATIVE_MARCH=x86-64-v3 \
    CLARE_DATA_DIR=/var/lib/clare
WORKDIR /var/lib/clare
USER clare
VOLUME ["/var/lib/clare"]
EXPOSE 8000
# Probes whatever the container runs: /readyz of `clare serve`, a Celery ping of `clare worker`.
HEALTHCHECK --interval=15s --timeout=10s --start-period=60s --retries=3 CMD ["clare", "healthcheck"]
CMD ["clare", "serve", "--host", "0.0.0.0", "--port", "8000"]

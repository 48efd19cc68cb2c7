# One image for every role of a run: `docker compose up` starts it as replay, learner and actors
# (docker-compose.yml); `docker run IMAGE actor --connect tcp/HOST:7447 --run NAME` attaches an
# actor from any host. Written for the classic builder as well as BuildKit (docs/compose.md).
#
# Build arguments:
#   BASE_IMAGE        python:3.11-slim, or any image with Python 3.11+ and venv; a Debian-like
#                     base without them (debian:bookworm-slim) gets python3 and python3-venv by apt
#   TORCH_VERSION     2.13.0
#   TORCH_INDEX_URL   where torch comes from: the CPU build by default (a plain `pip install
#                     torch` pulls a CUDA build of several GB); docker-compose.gpu.yml names a
#                     CUDA index for the learner's image
#   TORCH_FIND_LINKS  offline torch: a folder (or URL) holding its wheel, e.g. /wheels, where the
#                     build context's wheels/ is copied; torch then comes from there only, and
#                     TORCH_INDEX_URL is not used
#   PIP_CERT, PIP_INDEX_URL, PIP_EXTRA_INDEX_URL   pip's own settings, for the build only (a CA
#                     bundle in the base image, a mirror); none is kept in the image
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS base
RUN if python3 -c "import ensurepip, venv" 2>/dev/null; then :; \
    elif command -v apt-get >/dev/null; then \
        apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y \
            --no-install-recommends python3 python3-venv && rm -rf /var/lib/apt/lists/*; \
    else echo "BASE_IMAGE has no python3 with venv and no apt-get to install them" >&2; exit 1; \
    fi && \
    python3 -c "import sys; sys.exit(0 if sys.version_info >= (3, 11) else \
        'hdqn needs Python 3.11 or newer; BASE_IMAGE has ' + sys.version.split()[0])"
ENV PYTHONUNBUFFERED=1 \
    PATH=/opt/hdqn/bin:$PATH

# hdqn and its dependencies in a virtual environment (a Debian python3 lets pip install only
# there), built in a stage of its own so that wheels copied in for the build stay out of the image.
FROM base AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
ARG PIP_CERT
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/hdqn
COPY wheels/ /wheels/
RUN if [ -n "${TORCH_FIND_LINKS}" ]; then \
        pip install --no-index --find-links "${TORCH_FIND_LINKS}" --no-deps \
            "torch==${TORCH_VERSION}" && \
        pip install "torch==${TORCH_VERSION}"; \
    else \
        pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"; \
    fi
# (With TORCH_FIND_LINKS the second install finds torch installed and adds only its
# dependencies, from the package index.)

WORKDIR /src
COPY pyproject.toml README.md ./
COPY common common
COPY actors actors
COPY learner learner
COPY replay_server replay_server
# torch is already there, so this adds only the other dependencies and hdqn itself.
RUN pip install . && pip check && hdqn --help >/dev/null

FROM base
COPY --from=build /opt/hdqn /opt/hdqn
# Run data (metrics, checkpoints, replay snapshots) lives in the volumes compose mounts here.
WORKDIR /runs
EXPOSE 6006
ENTRYPOINT ["hdqn"]
CMD ["--help"]

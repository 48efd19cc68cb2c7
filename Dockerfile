# One image for every role of a run: `docker compose up` starts it as replay, learner and actors
# (docker-compose.yml); `docker run IMAGE actor --connect tcp/HOST:7447 --run NAME` attaches an
# actor from any host.
FROM python:3.11-slim

# The CPU build of torch by default: a plain `pip install torch` pulls a CUDA build of several
# GB. docker-compose.gpu.yml builds the learner's image from a CUDA index instead.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

WORKDIR /src
COPY pyproject.toml README.md ./
COPY common common
COPY actors actors
COPY learner learner
COPY replay_server replay_server
# torch is already there, so this adds only the other dependencies and hdqn itself.
RUN pip install . && cd / && rm -rf /src

# Run data (metrics, checkpoints, replay snapshots) lives in the volumes compose mounts here.
WORKDIR /runs
EXPOSE 6006
ENTRYPOINT ["hdqn"]
CMD ["--help"]

# The learner on a GPU, over docker-compose.yml:
#
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up -d --scale actor=8
#
# Needs the NVIDIA Container Toolkit on the host. The learner's image is built with a CUDA
# build of torch (HDQN_TORCH_INDEX_URL picks the CUDA version that suits the host's driver);
# the other services keep the CPU image. The command is the base file's with `--device cuda`,
# as `hdqn train --device cuda` gives it.
services:
  learner:
    image: ${HDQN_GPU_IMAGE:-hdqn:cuda}
    build:
      context: .
      args:
        TORCH_INDEX_URL: ${HDQN_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cu128}
    command: ["--log-level", "${HDQN_LOG_LEVEL:-INFO}", "learner",
              "--connect", "${HDQN_CONNECT:-tcp/router:7447}",
              "--profile", "${HDQN_PROFILE:-paper}", "--domain", "${HDQN_DOMAIN:-montezuma}",
              "--agent", "${HDQN_AGENT:-hdqn}", "--run", "${HDQN_RUN:-default}",
              "--set", "run.run_dir=/runs/${HDQN_RUN:-default}",
              "--device", "cuda"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

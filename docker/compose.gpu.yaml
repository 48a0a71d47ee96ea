# Gives worker-1 the host's NVIDIA GPUs (needs the NVIDIA Container Toolkit). Use it with an image
# built with CUDA torch (TORCH_INDEX_URL in .env):
#   docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml up -d --build
services:
  worker-1:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

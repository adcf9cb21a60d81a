# GPU override: the graph and policy services run the torch backend on one NVIDIA GPU.
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up
# Needs the NVIDIA Container Toolkit on the host. These two services run an image of their own,
# built with PyPI's CUDA build of torch (TORCH_INDEX empty) instead of the CPU one.
x-cuda-build: &cuda
  build:
    context: .
    args:
      TORCH_INDEX: ""
  image: compose-by-focus:0.1.0-cuda

services:
  graph:
    <<: *cuda
    environment:
      CBF_POLICY_BACKEND: torch
      CBF_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
  policy:
    <<: *cuda
    environment:
      CBF_POLICY_BACKEND: torch
      CBF_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

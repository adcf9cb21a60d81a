# GPU override: the graph and policy services run the torch backend on one NVIDIA GPU.
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up
# Needs the NVIDIA Container Toolkit on the host.
services:
  graph:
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

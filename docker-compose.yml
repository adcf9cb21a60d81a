# The whole stack: redis + five services from one image, the planner and the policy as replicas
# behind a balancer (the official nginx image, deploy/nginx.conf). CPU by default; for a GPU add
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up
# Replicas: CBF_PLANNER_REPLICAS and CBF_POLICY_REPLICAS (2 and 1); the planners keep every
# episode's state in Redis, so the balancer may send any request to any of them.
# Bearer-token auth is on, and compose refuses to start without a token: set CBF_AUTH_TOKEN to a
# secret (see the README's config table).
x-service: &service
  build: .
  image: compose-by-focus:0.1.0
  restart: unless-stopped
  volumes:
    - checkpoints:/checkpoints
  environment: &env
    CBF_HOST: 0.0.0.0
    CBF_AUTH_TOKEN: ${CBF_AUTH_TOKEN:?set CBF_AUTH_TOKEN to a secret; every service asks for it as a bearer token}
    CBF_REDIS_URL: redis://redis:6379/0
    CBF_PERCEPTION_URL: http://perception:8001
    CBF_RELATIONS_URL: http://relations:8002
    CBF_GRAPH_URL: http://graph:8003
    CBF_POLICY_URL: http://policy:8004
    CBF_CHECKPOINT: ${CBF_CHECKPOINT:-}
    CBF_MODEL_DIRS: /checkpoints:/app/checkpoints   # model files only from the volume and the image's own
    CBF_SEGMENTER: ${CBF_SEGMENTER:-oracle}
    CBF_RELATIONS_BACKEND: ${CBF_RELATIONS_BACKEND:-geometric}
    CBF_TORCH_THREADS: ${CBF_TORCH_THREADS:-1}

services:
  redis:
    image: redis:7-bookworm
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  perception:
    <<: *service
    command: ["python", "-m", "services.perception"]
    ports: ["127.0.0.1:8001:8001"]
    healthcheck: &health
      test: ["CMD", "python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ['PORT'], timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 30
    environment:
      <<: *env
      PORT: "8001"

  relations:
    <<: *service
    command: ["python", "-m", "services.relations"]
    ports: ["127.0.0.1:8002:8002"]
    healthcheck: *health
    environment:
      <<: *env
      PORT: "8002"

  graph:
    <<: *service
    command: ["python", "-m", "services.graph"]
    ports: ["127.0.0.1:8003:8003"]
    healthcheck: *health
    environment:
      <<: *env
      PORT: "8003"
    depends_on:
      redis:
        condition: service_healthy

  policy:
    <<: *service
    command: ["python", "-m", "services.policy"]
    deploy:
      replicas: ${CBF_POLICY_REPLICAS:-1}
    healthcheck: *health
    environment:
      <<: *env
      PORT: "8004"

  planner:
    <<: *service
    command: ["python", "-m", "services.planner"]
    deploy:
      replicas: ${CBF_PLANNER_REPLICAS:-2}
    healthcheck: *health
    environment:
      <<: *env
      PORT: "8000"
      CBF_POLICY_URL: http://balancer:8004   # the policy replicas, through the balancer
    depends_on:
      balancer:
        condition: service_started
      redis:
        condition: service_healthy
      perception:
        condition: service_healthy
      relations:
        condition: service_healthy
      graph:
        condition: service_healthy
      policy:
        condition: service_healthy

  balancer:
    image: nginx:1.27-alpine       # 1.27.3 or newer: `resolve` finds replicas again as they come and go
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    ports: ["127.0.0.1:8000:8000", "127.0.0.1:8004:8004"]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "nginx", "-t", "-q"]
      interval: 10s
      timeout: 5s
      retries: 5
    depends_on:
      policy:
        condition: service_healthy

volumes:
  checkpoints:

# One image for every service; the services differ only in their command.
# The install is scripts/setup.sh, the same one `make demo` / `make test` run, with the serving
# extras only: no simulator (the services import none, tests/test_imports.py), no test tools, and
# PyTorch's CPU build (the GPU override builds with TORCH_INDEX empty: PyPI's CUDA build).
FROM python:3.11-slim-bookworm
ARG EXTRAS=model,serve,client
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

ENV PYTHONUNBUFFERED=1 \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    MS_SKIP_ASSET_DOWNLOAD_PROMPT=1 \
    VENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

RUN apt-get update && apt-get install -y --no-install-recommends build-essential libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY scripts scripts
COPY src src
COPY services services
COPY clients clients
COPY harness harness
# the shipped checkpoint, served by default (CBF_CHECKPOINT overrides it; "fresh" asks for the untrained stand-in)
COPY checkpoints checkpoints
RUN PYTHON=python3 EXTRAS=$EXTRAS TORCH_INDEX=$TORCH_INDEX scripts/setup.sh /opt/venv

# the services run as an unprivileged user; it owns only what they write: the cache (ONNX exports,
# the planner's spilled episode states) and the checkpoints volume
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin cbf \
    && mkdir -p /app/.cache /checkpoints && chown -R cbf:cbf /app/.cache /checkpoints
USER cbf

EXPOSE 8000 8001 8002 8003 8004
# Overridden per service in docker-compose.yml: python -m services.<name>
CMD ["python", "-m", "services.planner"]

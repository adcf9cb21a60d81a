"""``python -m services.<name>``: run one service with uvicorn on its configured port."""

from __future__ import annotations

import os

import uvicorn

from services.common.app import configure_logging
from services.common.settings import StackSettings


def set_threads(settings: StackSettings) -> None:
    """Pin thread pools before torch / numpy start them (2 cores are shared by every service)."""
    n = str(max(1, settings.torch_threads))
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, n)
    try:
        import torch
        torch.set_num_threads(max(1, settings.torch_threads))
        torch.set_num_interop_threads(1)
    except (ImportError, RuntimeError):
        pass


def run(service: str, make_app) -> None:
    settings = StackSettings()
    set_threads(settings)
    configure_logging()
    uvicorn.run(make_app(settings), host=settings.host, port=settings.port(service), log_level="warning",
                access_log=False, http="httptools", loop="uvloop")

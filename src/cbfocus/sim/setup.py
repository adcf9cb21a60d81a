"""Environment for SAPIEN on this kind of machine: Mesa lavapipe (CPU Vulkan) and no asset
download prompts. ``scripts/setup_vulkan.sh`` unpacks lavapipe into ``.cache/vulkan``."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def cache_dir() -> Path:
    """The project's cache folder (``CBF_CACHE``, default ``.cache`` in the checkout)."""
    return Path(os.environ.get("CBF_CACHE", ROOT / ".cache"))


def prepare() -> None:
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    if os.environ.get("VK_ICD_FILENAMES"):
        return
    cache = cache_dir() / "vulkan" / "lvp_icd.json"
    script = ROOT / "scripts" / "setup_vulkan.sh"
    err = ""
    if not cache.is_file() and script.is_file():
        r = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=600)
        err = r.stderr[-2000:]
    if not cache.is_file():
        raise RuntimeError("no CPU Vulkan driver for SAPIEN: run scripts/setup_vulkan.sh (it unpacks Mesa 25 "
                           f"lavapipe from Debian's bookworm-backports) or set VK_ICD_FILENAMES. {err}")
    os.environ["VK_ICD_FILENAMES"] = str(cache)

"""Environment for SAPIEN on this kind of machine: Mesa lavapipe (CPU Vulkan) and no asset
download prompts.

Preparing the driver is an explicit step, never an import side effect: ``make sim-setup``
(which ``make test`` and the benchmarks run), ``python -m cbfocus.sim setup`` (which every
``python -m cbfocus.sim`` command runs first) or ``scripts/setup_vulkan.sh`` unpack lavapipe
into ``$CBF_CACHE/vulkan`` (apt-get, once). Importing :mod:`cbfocus.sim.tasks` only calls
:func:`prepare`, which reads the environment and the file system and starts no process.
"""

from __future__ import annotations

import os
import subprocess
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
SCRIPT = ROOT / "scripts" / "setup_vulkan.sh"
SETUP_COMMAND = "make sim-setup (or python -m cbfocus.sim setup, or scripts/setup_vulkan.sh)"


def cache_dir() -> Path:
    """The project's cache folder (``CBF_CACHE``, default ``.cache`` in the checkout)."""
    return Path(os.environ.get("CBF_CACHE", ROOT / ".cache"))


def lavapipe_icd() -> Path:
    """The ICD file of the unpacked lavapipe (it exists once the setup step has run)."""
    return cache_dir() / "vulkan" / "lvp_icd.json"


def prepare() -> bool:
    """Point Vulkan at the unpacked lavapipe when it is there; ``True`` when a driver is set.

    Cheap and without a subprocess: it runs when :mod:`cbfocus.sim.tasks` is imported. A
    ``VK_ICD_FILENAMES`` already set is kept. Without lavapipe it warns with the command to
    run: SAPIEN then looks for the machine's own Vulkan driver and fails at the first render
    when there is none.
    """
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    if os.environ.get("VK_ICD_FILENAMES"):
        return True
    icd = lavapipe_icd()
    if icd.is_file():
        os.environ["VK_ICD_FILENAMES"] = str(icd)
        return True
    warnings.warn(f"no CPU Vulkan driver for SAPIEN ({icd} is missing; SAPIEN falls back on the machine's "
                  f"own driver, if any): run {SETUP_COMMAND} or set VK_ICD_FILENAMES", RuntimeWarning, stacklevel=2)
    return False


def setup(script: Path | str = SCRIPT, timeout: float = 900) -> Path | None:
    """The explicit setup step: unpack lavapipe (``scripts/setup_vulkan.sh``, which calls
    apt-get) unless ``VK_ICD_FILENAMES`` is set or it is unpacked already, then
    :func:`prepare`. Returns the ICD file in use (``None`` when the caller's own
    ``VK_ICD_FILENAMES`` is kept); raises ``RuntimeError`` with the script's error otherwise."""
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    if os.environ.get("VK_ICD_FILENAMES"):
        return None
    icd = lavapipe_icd()
    err = ""
    if not icd.is_file():
        env = {**os.environ, "CBF_CACHE": str(cache_dir().absolute())}   # the script runs in the checkout
        try:
            r = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=timeout, env=env)
            err = r.stderr[-2000:]
        except (OSError, subprocess.TimeoutExpired) as exc:
            err = str(exc)
    if not icd.is_file():
        raise RuntimeError(f"no CPU Vulkan driver for SAPIEN: {script} (Mesa 25 lavapipe from Debian's "
                           f"bookworm-backports, via apt-get) did not produce {icd}; fix that or set "
                           f"VK_ICD_FILENAMES. {err}".rstrip())
    prepare()
    return icd

"""The ManiSkill3 benchmark of atomic skills and their compositions (``sim`` extra).

Import :func:`cbfocus.sim.setup.prepare` (or ``cbfocus.sim.tasks``, which calls it) before
SAPIEN starts: it points Vulkan at the CPU renderer prepared by ``scripts/setup_vulkan.sh``.
"""

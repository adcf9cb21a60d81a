from tests.stack import free_ports, planner, stack  # noqa: F401

"""Planner logic without HTTP: sub-goals, atomic skills, decomposition, completion."""

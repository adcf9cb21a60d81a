"""Compose by Focus: focused scene graphs, a GAT graph encoder and a diffusion policy.

The core modules (``cbfocus.graph``, ``cbfocus.relations``, ``cbfocus.perception``,
``cbfocus.planner``, ``cbfocus.wire``) need only numpy, msgpack, pydantic and OpenCV.
The neural parts (``cbfocus.models``, ``cbfocus.policy``, ``cbfocus.training``) need the
``model`` extra (torch, diffusers, ...).
"""

__version__ = "0.1.0"

"""The one relation vocabulary of the project.

Every relation is directed: ``src --rel--> dst`` reads "src <rel> dst", e.g.
``gripper --grasping--> red cube``, ``red cube --inside--> bin``,
``stick --blocking--> blue cube`` (the stick lies on the straight path of the blue cube).

Indices are stable: they are stored in datasets and checkpoints, so new relations are
only ever appended. Two extra edge types exist only inside the network: ``self`` for the
self-loop every node gets, and ``none`` for context edges between nodes that hold no
relation (see ``GATConfig.context_edges``).
"""

from __future__ import annotations

from enum import Enum


class Relation(str, Enum):
    GRASPING = "grasping"   # gripper holds the object (closed fingers around it)
    INSIDE = "inside"       # src's centre lies within dst's container footprint, below its rim
    ON = "on"               # src rests on top of dst (touching)
    ABOVE = "above"         # src is over dst's footprint and higher, not touching
    NEXT_TO = "next_to"     # close in the table plane, neither on nor inside
    BLOCKING = "blocking"   # src lies on the straight path of dst towards its goal

    @classmethod
    def parse(cls, value: "str | Relation") -> "Relation":
        if isinstance(value, Relation):
            return value
        norm = str(value).strip().lower().replace(" ", "_").replace("-", "_")
        aliases = {"nextto": "next_to", "near": "next_to", "in": "inside", "grasp": "grasping",
                   "holding": "grasping", "on_top_of": "on", "blocks": "blocking"}
        norm = aliases.get(norm, norm)
        try:
            return cls(norm)
        except ValueError:
            raise ValueError(
                f"unknown relation {value!r}; the vocabulary is {[r.value for r in cls]}"
            ) from None


RELATIONS: tuple[Relation, ...] = tuple(Relation)
SELF_EDGE = len(RELATIONS)        # edge-type index of self-loops
NONE_EDGE = len(RELATIONS) + 1    # edge-type index of context edges without relation
NUM_EDGE_TYPES = len(RELATIONS) + 2


def relation_index(rel: "str | Relation") -> int:
    return RELATIONS.index(Relation.parse(rel))

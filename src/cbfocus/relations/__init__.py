"""Typed, directed relations between scene-graph nodes.

``cbfocus.relations.vocab`` holds the vocabulary, ``.base`` the backend interface and
``.geometric`` the default backend.
"""

from cbfocus.relations.vocab import NUM_EDGE_TYPES, RELATIONS, Relation, relation_index

__all__ = ["Relation", "RELATIONS", "relation_index", "NUM_EDGE_TYPES"]

import pytest

from cbfocus.relations.vocab import NONE_EDGE, NUM_EDGE_TYPES, RELATIONS, SELF_EDGE, Relation, relation_index


def test_vocabulary_is_stable_and_complete():
    assert [r.value for r in RELATIONS] == ["grasping", "inside", "on", "above", "next_to", "blocking"]
    assert (SELF_EDGE, NONE_EDGE, NUM_EDGE_TYPES) == (6, 7, 8)
    assert relation_index("next to") == 4
    assert Relation.parse("Holding") is Relation.GRASPING
    with pytest.raises(ValueError, match="vocabulary"):
        Relation.parse("under")

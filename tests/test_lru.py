from cbfocus.lru import LRU


def test_lru_evicts_the_least_recently_used():
    c = LRU(2)
    c.put_many({"a": 1, "b": 2})
    assert c.get_many(["a", "x"]) == {"a": 1}   # touches a
    c.put_many({"c": 3})                         # evicts b
    assert c.get_many(["a", "b", "c"]) == {"a": 1, "c": 3} and len(c) == 2

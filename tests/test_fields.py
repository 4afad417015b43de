"""teleview.fields: the one way an unknown key is reported (rig files, study plans, topologies, sim specs)."""

from teleview.fields import hint, unknown


def test_hint_names_the_nearest_key_or_lists_the_allowed_ones():
    assert hint("fxx", {"fx", "fy", "cx"}) == "did you mean 'fx'?"
    assert hint("zzz", {"b", "a"}) == "expected one of: a, b"
    assert unknown({"a": 1, "zz": 2, "b": 3, "c": 4}, {"a", "b"}) == ["c", "zz"]

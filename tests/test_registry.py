import pytest

from unisplat.registry import Registry


def test_register_get_and_list():
    reg = Registry("widgets")

    @reg.register("a")
    class A:
        pass

    @reg.register()
    def make_b():
        return "b"

    assert reg.get("a") is A and reg.build("make_b") == "b"
    assert reg.names() == ["a", "make_b"] and "a" in reg and len(reg) == 2


def test_duplicate_names_raise():
    reg = Registry("widgets")
    reg.register("a")(int)
    with pytest.raises(KeyError, match="'a' is already registered"):
        reg.register("a")(float)


def test_unknown_name_lists_the_known_ones():
    reg = Registry("widgets")
    reg.register("alpha")(int)
    reg.register("beta")(float)
    with pytest.raises(KeyError, match=r"widgets registry has no 'gamma'; known: alpha, beta"):
        reg.get("gamma")

"""Bad input gets a clear error naming the key or argument and the allowed range, never a
traceback from deep inside numpy, numba or the standard library, never a hang, never silent
acceptance (the safety issue's items 9 and 12): scenario files and the Python API, the batched
core's reset, the vector, Gymnasium and AEC faces, and a small fixed slice of the scenario fuzz
(``make fuzz`` runs 500 cases)."""

from __future__ import annotations

import copy

import pytest

from auv_marl.scenarios import load_scenario, scenario_to_dict
from auv_marl.validation import integer, number, show, vector

WC1 = scenario_to_dict(load_scenario("paper_wc1"))


def _with(dotted: str, value, data=None) -> dict:
    out = copy.deepcopy(WC1 if data is None else data)
    node = out
    *head, last = dotted.split(".")
    for k in head:
        node = node.setdefault(k, {})
    node[last] = value
    return out


def _file(tmp_path, text: str, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _wc1_text(**top) -> str:
    """paper_wc1's TOML with top-level lines replaced by raw TOML text (values tomli_w cannot
    write, such as a 5,000-deep array)."""
    import tomli_w

    data = copy.deepcopy(WC1)
    for k in top:
        data.pop(k, None)
    return "".join(f"{k} = {v}\n" for k, v in top.items()) + tomli_w.dumps(data)


# ------------------------------------------------------------------ validation helpers
def test_show_is_bounded_for_deep_long_and_huge_values():
    deep = 0.0
    for _ in range(5000):
        deep = [deep]
    assert len(show(deep)) < 100  # repr() would raise RecursionError
    assert len(show("x" * 10**6)) < 100
    assert show(10**5000) == "<a 5001-digit integer>"  # repr() raises past 4,300 digits
    assert show(True) == "True" and show((0.1, 2.0)) == "(0.1, 2.0)"


@pytest.mark.parametrize("value", [10**400, -(10**400), [1.0, 10**400, 0.0]])
def test_an_integer_beyond_the_float_range_is_a_value_error_naming_the_key(value):
    with pytest.raises(ValueError, match=r"^key must be") as e:
        vector("key", value, 3) if isinstance(value, list) else number("key", value)
    assert "digit integer" in str(e.value) or "within the float range" in str(e.value)


def test_integer_names_the_range():
    with pytest.raises(ValueError, match=r"k must be in \[1, 64\], got <a 5001-digit integer>"):
        integer("k", 10**5000, 1, 64)

import pytest

from unveiler.core.options import OptionsError, format_component, parse_component, parse_options, parse_value, split_outside_brackets
from unveiler.core.policy_spec import PolicySpec


def test_values_read_as_bools_numbers_lists_then_text():
    assert parse_value(" TRUE ") is True and parse_value("false") is False
    assert parse_value("3") == 3 and isinstance(parse_value("3"), int)
    assert parse_value("0.25") == 0.25 and parse_value("1e-3") == 0.001
    assert parse_value("[8,16,32]") == [8, 16, 32]
    assert parse_value("runs/sre.safetensors") == "runs/sre.safetensors"
    with pytest.raises(OptionsError, match="JSON"):
        parse_value("[8,16")


def test_components_parse_and_format_back_unchanged():
    name, options = parse_component("sre[weights=runs/a.safetensors,channels=[8,16,32],collision_check=false]")
    assert name == "sre" and options == {"weights": "runs/a.safetensors", "channels": [8, 16, 32], "collision_check": False}
    text = format_component(name, options)
    assert text == "sre[channels=[8,16,32],collision_check=false,weights=runs/a.safetensors]"
    assert parse_component(text) == (name, options)
    assert parse_component("heuristic") == ("heuristic", {})
    assert format_component("heuristic", {}) == "heuristic"


@pytest.mark.parametrize(
    "bad, message",
    [("[x=1]", "needs a name"), ("sre[x=1", "in brackets"), ("sre[x]", "not key=value"), ("sre[x=1,x=2]", "twice"), ("sre[=1]", "not key=value")],
)
def test_malformed_components_name_what_is_wrong(bad, message):
    with pytest.raises(OptionsError, match=message):
        parse_component(bad)


def test_option_lists_without_brackets_follow_the_same_rules():
    assert parse_options("binary_masks=true, lr=0.001,,") == {"binary_masks": True, "lr": 0.001}


def test_splitting_respects_brackets_and_maxsplit():
    assert split_outside_brackets("a[x=1,y=[2,3]],b", ",") == ["a[x=1,y=[2,3]]", "b"]
    assert split_outside_brackets("a[k=x+y]+b+c", "+", maxsplit=1) == ["a[k=x+y]", "b+c"]
    assert split_outside_brackets("a", "+", maxsplit=1) == ["a"]


def test_a_policy_splits_at_the_first_plus_outside_brackets():
    spec = PolicySpec.parse("vlm[model=a+b]+fcn[collision_check=false]")
    assert (spec.selector, spec.selector_config, spec.executor) == ("vlm", {"model": "a+b"}, "fcn")
    assert PolicySpec.parse(spec.label) == spec
    for bad in ("heuristic", "heuristic+", "+analytic", "vlm[model=a+b]"):
        with pytest.raises(ValueError, match="selector\\+executor"):
            PolicySpec.parse(bad)

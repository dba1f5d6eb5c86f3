"""Component option checks (issue 17, finding 10): a wrong type is a ValueError naming the option
and what it takes, for the shared validators and every built-in selector and executor."""

import numpy as np
import pytest

from unveiler import make_executor, make_selector
from unveiler.core.options import parse_component
from unveiler.core.validation import OptionError, boolean, integer, non_negative_number, one_of, optional_path, positive_number, real_number


def test_the_validators_return_canonical_values():
    """Issue 17, finding 10: numbers (numpy's too) come back as float / int, bools as bools."""
    assert positive_number("t", 1) == 1.0 and isinstance(positive_number("t", np.float32(0.5)), float)
    assert non_negative_number("m", 0) == 0.0 and integer("n", np.int64(3), minimum=0) == 3
    assert boolean("b", False) is False and one_of("v", "a", ("a", "b")) == "a"
    assert optional_path("w", None) is None and optional_path("w", "x.safetensors") == "x.safetensors"
    assert real_number("x", -2.5, maximum=1.0) == -2.5


@pytest.mark.parametrize(
    "check, value, message",
    [
        (positive_number, "hot", "temperature must be a finite number > 0, got 'hot' (str)"),
        (positive_number, 0, "temperature must be a finite number > 0, got 0"),
        (positive_number, float("nan"), "temperature must be a finite number > 0, got nan"),
        (positive_number, True, "temperature must be a finite number > 0, got True (bool)"),
        (positive_number, [1], "temperature must be a finite number > 0, got [1] (list)"),
        (non_negative_number, -1e-3, "temperature must be a finite number >= 0, got -0.001"),
        (boolean, "no", "temperature must be true or false, got 'no' (str)"),
        (boolean, 1, "temperature must be true or false, got 1 (int)"),
        (optional_path, 123, "temperature must be a file path (text), got 123 (int)"),
        (optional_path, "", "temperature must be a file path"),
    ],
)
def test_the_validators_name_the_option_and_the_expected_type(check, value, message):
    """Issue 17, finding 10: the message names the option, what it takes and what it got."""
    with pytest.raises(OptionError) as err:
        check("temperature", value)
    assert str(err.value) == message or str(err.value).startswith(message)
    assert isinstance(err.value, ValueError)


def test_integer_refuses_floats_bools_and_small_values():
    """Issue 17, finding 10."""
    for value, message in [(2.0, "got 2.0 (float)"), (True, "got True (bool)"), ("3", "got '3' (str)"), (-1, "an integer >= 0, got -1")]:
        with pytest.raises(OptionError, match=message.replace("(", r"\(").replace(")", r"\)")):
            integer("clearance_px", value, minimum=0)


@pytest.mark.parametrize(
    "kind, spec, option",
    [
        ("selector", "heuristic[temperature=hot]", "temperature"),
        ("selector", "heuristic[direct_grasp_max_objects=many]", "direct_grasp_max_objects"),
        ("selector", "heuristic[clearance_px=1.5]", "clearance_px"),
        ("selector", "proximity[temperature=hot]", "temperature"),
        ("selector", "proximity[clearance_px=wide]", "clearance_px"),
        ("selector", "random[seed=abc]", "seed"),
        ("selector", "vlm[client=stub,timeout=soon]", "timeout"),
        ("selector", "vlm[client=stub,max_retries=often]", "max_retries"),
        ("selector", "vlm[client=stub,scale=big]", "scale"),
        ("selector", "clip[window_px=wide]", "window_px"),
        ("selector", "clip[max_height=tall]", "max_height"),
        ("selector", "sre[weights=123]", "weights"),
        ("selector", "sre[seed=abc]", "seed"),
        ("executor", "analytic[temperature=hot]", "temperature"),
        ("executor", "analytic[side_margin=wide]", "side_margin"),
        ("executor", "analytic[descent_margin=wide]", "descent_margin"),
        ("executor", "analytic[intruder_tolerance_px=few]", "intruder_tolerance_px"),
        ("executor", "analytic[seed=abc]", "seed"),
        ("executor", "analytic[avoid_repeats=no]", "avoid_repeats"),
        ("executor", "analytic[variant=3]", "variant"),
        ("executor", "fcn[weights=123]", "weights"),
        ("executor", "fcn[descent_margin=wide]", "descent_margin"),
        ("executor", "fcn[edge_margin=wide]", "edge_margin"),
        ("executor", "fcn[target_guard_margin=wide]", "target_guard_margin"),
        ("executor", "fcn[collision_check=maybe]", "collision_check"),
        ("executor", "fcn[channels=[8,16]]", "channels"),
        ("executor", "fcn[dropout=hot]", "dropout"),
        ("executor", "ppg[weights=123]", "weights"),
        ("executor", "ppg[avoid_repeats=no]", "avoid_repeats"),
    ],
)
def test_option_type_errors_of_built_in_components_name_the_option(kind, spec, option):
    """Issue 17, finding 10: e.g. `heuristic[temperature=hot]` is a ValueError naming the option and
    the expected type, not Python's "'>' not supported between instances of 'str' and 'int'"."""
    name, options = parse_component(spec)
    make = make_selector if kind == "selector" else make_executor
    with pytest.raises(ValueError, match=option) as err:
        make(name, **options)
    assert "not supported between instances" not in str(err.value)
    assert any(word in str(err.value) for word in ("must be", "must have")), str(err.value)

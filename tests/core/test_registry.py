import pytest

from tests.fakes import ScriptedSelector
from unveiler import available_executors, available_selectors, make_executor, make_selector
from unveiler.core.registry import UnknownComponentError, register_selector


def test_builtins_are_registered():
    assert {"heuristic", "random", "proximity", "oracle", "sre"} <= set(available_selectors())
    assert {"analytic", "fcn"} <= set(available_executors())


def test_unknown_names_list_the_known_ones():
    with pytest.raises(UnknownComponentError) as err:
        make_selector("sre-large")
    assert "unknown selector 'sre-large'" in str(err.value) and "heuristic" in str(err.value)
    with pytest.raises(UnknownComponentError, match="known executors: analytic, fcn"):
        make_executor("fcnn")


def test_bad_config_names_the_component_and_its_options():
    with pytest.raises(TypeError, match="selector 'heuristic': bad configuration \\['temprature'\\]") as err:
        make_selector("heuristic", temprature=0.2)
    assert "temperature" in str(err.value)


def test_config_values_reach_the_component():
    assert make_selector("heuristic", temperature=0.5).temperature == 0.5
    assert make_executor("analytic", variant="sample").variant == "sample"
    with pytest.raises(ValueError, match="variant must be one of"):
        make_executor("analytic", variant="magic")


def test_registering_a_name_twice_is_refused():
    register_selector("scripted-test")(ScriptedSelector)
    assert isinstance(make_selector("scripted-test", script=[0]), ScriptedSelector)
    with pytest.raises(ValueError, match="already registered"):
        register_selector("scripted-test")(dict)

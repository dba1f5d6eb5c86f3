import subprocess
import sys

import pytest

from tests.fakes import ScriptedSelector
from unveiler import available_executors, available_selectors, make_executor, make_selector
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.registry import EnvironmentRequiredError, UnknownComponentError, needs_env, register_lazy_selector, register_selector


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


class LazyThing:
    """A selector declared lazily by this test module's name (see below)."""

    def select(self, obs):
        raise NotImplementedError


class OtherThing(LazyThing):
    pass


def test_lazy_entries_are_filled_by_their_own_module_only():
    register_lazy_selector("lazy-test", f"{__name__}:LazyThing")
    register_lazy_selector("lazy-test", f"{__name__}:LazyThing")  # the same declaration again is fine
    with pytest.raises(ValueError, match="already declared as"):
        register_selector("lazy-test")(OtherThing)
    register_selector("lazy-test")(LazyThing)  # the module the entry names registering itself
    assert isinstance(make_selector("lazy-test"), LazyThing)
    with pytest.raises(ValueError, match="already registered"):
        register_lazy_selector("lazy-test", f"{__name__}:OtherThing")
    with pytest.raises(ValueError, match="package.module:attribute"):
        register_lazy_selector("lazy-test-2", "no_colon_here")


def test_names_that_clash_with_the_spec_syntax_are_refused():
    for bad in ("a:b", "a[b]", "a+b", "", "a b"):
        with pytest.raises(ValueError, match="name"):
            register_selector(bad)


def test_heavy_builtins_load_only_when_built():
    code = (
        "import sys, unveiler; from unveiler.core.registry import needs_env;"
        "assert 'sre' in unveiler.available_selectors() and 'fcn' in unveiler.available_executors();"
        "print('unveiler.selectors.sre' in sys.modules, 'torch' in sys.modules, needs_env('selector', 'sre'), 'unveiler.selectors.sre' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False", "False", "True"]


def test_privileged_selectors_say_they_need_the_environment():
    assert needs_env("selector", "oracle") and needs_env("selector", "noisy[rate=0.5]") and not needs_env("selector", "heuristic")
    assert not needs_env("executor", "analytic")
    with pytest.raises(EnvironmentRequiredError, match=r"selector 'oracle' reads the simulator's ground truth .*make_selector\('oracle', env=env\)"):
        make_selector("oracle")
    with pytest.raises(EnvironmentRequiredError, match="selector 'noisy'"):
        PolicySpec.parse("noisy[base=heuristic,rate=0.5]+analytic").build(None)
    with pytest.raises(ValueError, match="not as an option"):
        make_selector("oracle[env=x]")

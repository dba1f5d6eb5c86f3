import pytest

from unveiler.core.options import format_component, parse_component, parse_options, parse_value, split_outside_brackets
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.validation import OptionError


def test_values_read_as_bools_numbers_lists_then_text():
    assert parse_value(" TRUE ") is True and parse_value("false") is False
    assert parse_value("3") == 3 and isinstance(parse_value("3"), int)
    assert parse_value("0.25") == 0.25 and parse_value("1e-3") == 0.001
    assert parse_value("[8,16,32]") == [8, 16, 32]
    assert parse_value("runs/sre.safetensors") == "runs/sre.safetensors"
    with pytest.raises(OptionError, match="JSON"):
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
    with pytest.raises(OptionError, match=message):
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


class DeclaresSecret:
    """A selector declaring an option secret whose name alone does not say so."""

    secret_options = ("session",)

    def __init__(self, session: str = "", temperature: float = 1.0) -> None:
        self.session = session

    def select(self, obs):
        raise NotImplementedError


def test_secret_options_are_redacted_in_labels_and_masked_in_text():
    """Issue 17, finding 1: api_key, *_key, *_token, *secret, *password and declared options are
    *** in a policy's label (and so in its path name); the real value stays in the config."""
    from unveiler.core.options import REDACTED, is_secret_option, mask_secrets, redact_options

    for name in ("api_key", "openai_key", "hf_token", "client_secret", "db_password", "API_KEY"):
        assert is_secret_option(name)
    for name in ("keys", "monkey", "weights", "token_count", "model"):
        assert not is_secret_option(name)
    assert redact_options({"api_key": "sk-1", "model": "m", "hf_token": None}) == {"api_key": REDACTED, "model": "m", "hf_token": None}
    spec = PolicySpec.parse("vlm[client=stub,api_key=sk-live-abcdef123456]+analytic")
    assert spec.label == "vlm[api_key=***,client=stub]+analytic" and spec.selector_config["api_key"] == "sk-live-abcdef123456"
    assert "sk-live" not in spec.path_name and spec.secrets() == ["sk-live-abcdef123456"]
    declared = PolicySpec.parse(f"{__name__}:DeclaresSecret[session=abc123,temperature=0.5]+analytic")
    assert "session=***" in declared.label and "abc123" not in declared.label and "temperature=0.5" in declared.label
    assert declared.secrets() == ["abc123"]
    assert (
        mask_secrets("unveiler eval --policies 'vlm[api_key=sk-1,model=m]+fcn' --x my_token=zz")
        == "unveiler eval --policies 'vlm[api_key=***,model=m]+fcn' --x my_token=***"
    )
    assert mask_secrets("Bearer sk-live-abcdef12", ["sk-live-abcdef123456"]) == "Bearer ***"  # a cut-off key is masked too

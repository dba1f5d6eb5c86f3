"""The gripper presets (compact and household) and the collection configs that name one."""

from dataclasses import asdict

import pytest

from unveiler.core.geometry import GRIPPERS, HOUSEHOLD_GRIPPER, GripperSpec, gripper_for


def test_the_compact_preset_is_the_default_spec():
    assert tuple(GRIPPERS) == ("compact", "household")
    assert gripper_for("compact") == GripperSpec()
    assert GripperSpec() == GripperSpec(0.02, 0.10, 0.01, 0.02, 0.015, 0.12, 0.06, 0.14, 0.03)  # unchanged by the presets


def test_the_household_preset_is_larger_everywhere_it_matters():
    compact, household = gripper_for("compact"), gripper_for("household")
    assert household is HOUSEHOLD_GRIPPER
    assert (household.aperture_max, household.finger_length, household.grasp_height, household.push_distance) == (0.12, 0.155, 0.02, 0.15)
    for name in ("aperture_max", "finger_length", "grasp_height", "push_distance", "finger_thickness", "finger_width", "palm_width", "palm_depth"):
        assert getattr(household, name) > getattr(compact, name), name
    # The palm clears the widest commanded opening with a centimetre beyond each finger.
    assert household.palm_width >= household.aperture_max + 2 * household.finger_thickness + 0.02 - 1e-12
    assert household.grasp_height + household.finger_length == pytest.approx(0.175)


def test_an_unknown_gripper_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown gripper 'giant'; known grippers: compact, household"):
        gripper_for("giant")
    with pytest.raises(ValueError, match="unknown gripper"):
        gripper_for(None)  # type: ignore[arg-type]


def test_the_presets_cannot_be_changed():
    with pytest.raises(TypeError):
        GRIPPERS["compact"] = HOUSEHOLD_GRIPPER  # type: ignore[index]


def test_collection_configs_name_a_known_gripper():
    from unveiler.training.demonstrations import DemoConfig
    from unveiler.training.outcomes import ExploreConfig

    for config_type in (DemoConfig, ExploreConfig):
        assert config_type().gripper == "compact"
        config = config_type(gripper="household", object_set="household-seen")
        assert asdict(config)["gripper"] == "household"  # what the manifest stores
        with pytest.raises(ValueError, match=rf"{config_type.__name__}.gripper must be one of \('compact', 'household'\), got 'giant'"):
            config_type(gripper="giant")


def test_the_collection_flags_offer_the_presets():
    import argparse

    from unveiler.cli.config_flags import add_dataclass_flags, config_from_args
    from unveiler.training.demonstrations import DemoConfig

    parser = argparse.ArgumentParser()
    add_dataclass_flags(parser, DemoConfig)
    assert config_from_args(DemoConfig, parser.parse_args(["--gripper", "household"])).gripper == "household"
    with pytest.raises(SystemExit):
        parser.parse_args(["--gripper", "giant"])

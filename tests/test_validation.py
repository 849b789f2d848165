"""Bad input to the public constructors is refused with a one-line ConfigError
that names the field, before anything is compiled."""

import math

import numpy as np
import pytest

from jaxdem import ConfigError, Scene, Wall, prepare_configuration


def refused(field, make):
    with pytest.raises(ConfigError) as info:
        make()
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{field}:") or f" {field}" in msg or f"'{field}'" in msg, msg
    return msg


@pytest.mark.parametrize("field,value", [
    ("aspect_ratio", 0.5), ("aspect_ratio", 0.0), ("aspect_ratio", -3.0),
    ("bond_number", -1.0), ("bond_number", -1e-12),
    ("mu", -0.1),
    ("n_grains", 0), ("n_grains", -5),
    ("width", 0.0), ("density", -1.0), ("k_n", 0.0), ("gravity", -10.0),
    ("kt_over_kn", -0.1), ("gamma_t", -1.0), ("gamma_n_over_gamma_t", -3.0),
    ("cohesion_range", -1e-4), ("skin", 0.0), ("dt", -1e-6), ("dt_fraction", 0.0),
    ("box_width_factor", 0.0), ("box_width_factor", 1.0),  # box narrower than a grain
    ("drop_height", 0.0), ("feed_number", -0.1), ("insert_speed", -0.1), ("release_speed", -0.5),
    ("relax_threshold", 0.0),
    ("max_relax_time", -1.0), ("neighbor_capacity", -1), ("chunk_steps", 0), ("seed", -1),
    ("integrator", "euler"), ("insertion", "side"), ("dtype", "float16"),
])
def test_out_of_range_values_are_refused(field, value):
    refused(field, lambda: Scene(**{field: value}))


FLOAT_FIELDS = ["aspect_ratio", "bond_number", "width", "density", "k_n", "kt_over_kn", "gamma_t",
                "gamma_n_over_gamma_t", "mu", "cohesion_range", "gravity", "box_width_factor",
                "box_height", "feed_rate", "feed_number", "drop_height", "insert_speed", "release_speed",
                "relax_threshold",
                "max_relax_time", "dt", "dt_fraction", "skin", "checkpoint_seconds"]


@pytest.mark.parametrize("field", FLOAT_FIELDS)
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_values_are_refused(field, value):
    msg = refused(field, lambda: Scene(**{field: value}))
    assert "finite" in msg or ">" in msg


def test_a_feed_given_both_as_a_rate_and_as_a_number_is_refused():
    msg = refused("feed_number", lambda: Scene(feed_rate=100.0, feed_number=0.1))
    assert "not both" in msg


@pytest.mark.parametrize("field,value", [
    ("n_grains", 2.5), ("n_grains", float("nan")), ("n_grains", "300"), ("n_grains", True),
    ("seed", 1.5), ("chunk_steps", None), ("neighbor_capacity", 2.0 + 0.5),
])
def test_wrong_integer_types_are_refused(field, value):
    refused(field, lambda: Scene(**{field: value}))


@pytest.mark.parametrize("field,value", [("aspect_ratio", "3"), ("bond_number", None), ("mu", [0.5])])
def test_non_numbers_in_float_fields_are_refused(field, value):
    refused(field, lambda: Scene(**{field: value}))


@pytest.mark.parametrize("field,value", [("aspect_ratio", True), ("wall_cohesion", "yes"),
                                         ("wall_cohesion", 1)])
def test_booleans_and_numbers_are_not_confused(field, value):
    refused(field, lambda: Scene(**{field: value}))


def test_messages_name_the_field_first():
    for field, value in (("aspect_ratio", 0.5), ("bond_number", -1.0), ("mu", -0.1),
                         ("n_grains", 0), ("k_n", float("nan"))):
        with pytest.raises(ConfigError) as info:
            Scene(**{field: value})
        assert str(info.value).split(":")[0] == field


def test_config_error_is_a_value_error_and_valid_scenes_pass():
    assert issubclass(ConfigError, ValueError)
    Scene(aspect_ratio=1.0, bond_number=0.0, mu=0.0, n_grains=1)  # edge values are allowed
    Scene(aspect_ratio=10.0, bond_number=1e4, dtype="float64", integrator="gear")


def test_toml_and_dict_input_is_checked():
    refused("colour", lambda: Scene.from_dict({"colour": "red"}))
    refused("aspect_ratio", lambda: Scene.from_dict({"aspect_ratio": "three"}))
    refused("n_grains", lambda: Scene.from_toml("n_grains = 2.5"))
    refused("bond_number", lambda: Scene.from_toml("bond_number = -1.0"))
    refused("aspect_ratio", lambda: Scene.from_toml("aspect_ratio = nan"))
    with pytest.raises(ConfigError) as info:
        Scene.from_toml("aspect_ratio = = 3")
    assert "\n" not in str(info.value)
    assert Scene.from_toml(Scene(aspect_ratio=5.0, bond_number=1e3).to_toml()) == Scene(
        aspect_ratio=5.0, bond_number=1e3)


# ---------------------------------------------------------------- explicit configurations
GOOD = dict(position=[[0.0, 0.0]], angle=[0.0])


@pytest.mark.parametrize("field,changes", [
    ("position", dict(position=[[math.nan, 0.0]])),
    ("angle", dict(angle=[0.0, 1.0])),
    ("velocity", dict(velocity=[[math.inf, 0.0]])),
    ("half_length", dict(half_length=[-1.0])),
    ("dt", dict(dt=-1e-6)),
    ("walls", dict(walls=[Wall((0.0, -5.0), (1.0, -5.0), radius=-0.5)])),
    ("walls", dict(walls=[Wall((0.0, math.nan), (1.0, -5.0))])),
])
def test_prepare_configuration_refuses_bad_arrays(field, changes):
    kw = {**GOOD, **changes}
    refused(field, lambda: prepare_configuration(Scene(dtype="float64"), **kw))


def test_prepare_configuration_accepts_good_input():
    sim = prepare_configuration(Scene(dtype="float64"), **GOOD, walls=[Wall((-5.0, -1.0), (5.0, -1.0))])
    assert np.asarray(sim.state.grains.active).all()

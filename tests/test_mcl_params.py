"""AMCL parameters: nav2 names and defaults, validation, nav2 parameter files."""

import math

import numpy as np
import pytest
import yaml

from tagloc_cli.errors import ParamError
from tagloc_cli.mcl.params import IGNORED_NAV2_KEYS, AmclParams, load_amcl_params


def test_defaults_are_nav2s():
    p = AmclParams()
    assert (p.alpha1, p.alpha2, p.alpha3, p.alpha4, p.alpha5) == (0.2,) * 5
    assert p.robot_model_type == "nav2_amcl::DifferentialMotionModel"
    assert p.motion_model == "differential"
    # the one departure: tagloc's default laser model is its own (nav2: likelihood_field)
    assert p.laser_model_type == "beam_tempered" and p.tempered_effective_beams == 5.0
    assert (p.z_hit, p.z_short, p.z_max, p.z_rand, p.sigma_hit) == (0.5, 0.05, 0.05, 0.5, 0.2)
    assert (p.lambda_short, p.laser_likelihood_max_dist, p.max_beams) == (0.1, 2.0, 60)
    assert (p.laser_min_range, p.laser_max_range) == (-1.0, 100.0)
    assert (p.do_beamskip, p.beam_skip_distance, p.beam_skip_threshold,
            p.beam_skip_error_threshold) == (False, 0.5, 0.3, 0.9)
    assert (p.min_particles, p.max_particles, p.pf_err, p.pf_z) == (500, 2000, 0.05, 0.99)
    assert (p.recovery_alpha_slow, p.recovery_alpha_fast, p.resample_interval) == (0.0, 0.0, 1)
    assert (p.update_min_d, p.update_min_a) == (0.25, 0.2)
    assert p.kld_bin_xy_m == 0.5 and math.isclose(p.kld_bin_yaw_rad, math.radians(10))
    assert p.selective_resampling is False


def test_unknown_name_suggests_the_closest():
    with pytest.raises(ParamError, match=r"'alpah1'.*did you mean 'alpha1'"):
        AmclParams.from_mapping({"alpah1": 0.1})


@pytest.mark.parametrize("mapping, name", [
    ({"z_hit": 1.5}, "z_hit"),
    ({"max_particles": 10, "min_particles": 100}, "max_particles"),
    ({"laser_model_type": "lidar"}, "laser_model_type"),
    ({"robot_model_type": "tank"}, "robot_model_type"),
    ({"max_beams": 2.5}, "max_beams"),
    ({"do_beamskip": "maybe"}, "do_beamskip"),
    ({"sigma_hit": "wide"}, "sigma_hit"),
    ({"resample_interval": 0}, "resample_interval"),
])
def test_bad_values_name_the_parameter(mapping, name):
    with pytest.raises(ParamError, match=repr(name)):
        AmclParams.from_mapping(mapping)


def test_short_model_names_and_roundtrip():
    p = AmclParams.from_mapping({"robot_model_type": "omnidirectional", "max_particles": 3000,
                                 "initial_pose": {"x": 1.0, "y": 2.0, "z": 0.0, "yaw": 0.5}})
    assert p.motion_model == "omnidirectional"
    assert p.initial_pose == (1.0, 2.0, 0.5)
    assert AmclParams.from_mapping(p.to_dict()) == p


def test_nav2_parameter_file_loads_unchanged(tmp_path):
    doc = {"amcl": {"ros__parameters": {
        "use_sim_time": True, "alpha1": 0.3, "base_frame_id": "base_footprint",
        "global_frame_id": "map", "laser_model_type": "beam", "max_particles": 4000,
        "robot_model_type": "nav2_amcl::OmniMotionModel", "scan_topic": "scan",
        "tf_broadcast": True, "transform_tolerance": 1.0, "set_initial_pose": True,
        "initial_pose": {"x": 0.5, "y": -1.0, "z": 0.0, "yaw": 1.0}}},
        "bt_navigator": {"ros__parameters": {"foo": 1}}}
    path = tmp_path / "nav2.yaml"
    path.write_text(yaml.safe_dump(doc))
    p = load_amcl_params(path)
    assert p.alpha1 == 0.3 and p.laser_model_type == "beam" and p.max_particles == 4000
    assert p.motion_model == "omnidirectional"
    assert p.set_initial_pose and p.initial_pose == (0.5, -1.0, 1.0)
    assert "tf_broadcast" in IGNORED_NAV2_KEYS
    plain = tmp_path / "plain.yaml"
    plain.write_text(yaml.safe_dump({"z_rand": 0.3}))
    assert load_amcl_params(plain, overrides={"z_hit": 0.7}).z_rand == 0.3


def test_bad_files(tmp_path):
    with pytest.raises(ParamError, match="does not exist"):
        load_amcl_params(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("amcl: [1, 2\n")
    with pytest.raises(ParamError, match="not valid YAML"):
        load_amcl_params(bad)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text(yaml.safe_dump({"amcl": {"ros__parameters": {"zhit": 0.1}}}))
    with pytest.raises(ParamError, match=r"wrong.yaml.*'zhit'.*'z_hit'"):
        load_amcl_params(wrong)


@pytest.mark.parametrize("kind", ["likelihood_field", "beam", "likelihood_field_prob"])
def test_a_nav2_file_naming_a_model_gets_exactly_nav2s_model(tmp_path, kind):
    from tagloc_cli.maps import OccupancyMap
    from tagloc_cli.mcl.laser import LikelihoodFieldModel, LikelihoodFieldProbModel
    from tagloc_cli.mcl.laser_beam import BeamModel
    from tagloc_cli.mcl.laser_models import make_laser_model

    f = tmp_path / "nav2.yaml"
    f.write_text(f"amcl:\n  ros__parameters:\n    laser_model_type: {kind}\n")
    p = load_amcl_params(f)
    assert p.laser_model_type == kind
    m = OccupancyMap(grid=np.zeros((4, 4), dtype=np.int8), resolution_m=0.1, origin=np.zeros(3))
    want = {"likelihood_field": LikelihoodFieldModel, "beam": BeamModel,
            "likelihood_field_prob": LikelihoodFieldProbModel}[kind]
    assert type(make_laser_model(p, m)) is want

"""The typed configuration: defaults, ROS 2 params YAML, validation messages."""
import textwrap

import numpy as np
import pytest

from loglio2_ros.core.config import Config, ConfigError, load_params_yaml, param_specs

ISSUE_KEYS = """common.lid_topic common.imu_topic preprocess.lidar_type preprocess.scan_line preprocess.blind
preprocess.point_filter_num mapping.down_sample_size mapping.max_iteration mapping.voxel_size mapping.max_layer
mapping.layer_point_size mapping.plannar_threshold mapping.max_points_size mapping.extrinsic_T mapping.extrinsic_R
noise_model.ranging_cov noise_model.angle_cov noise_model.acc_cov noise_model.gyr_cov noise_model.b_acc_cov
noise_model.b_gyr_cov cov_scale.roughness_cov_scale cov_scale.incident_cov_scale cov_scale.incident_cov_max
cov_incremental.lambda_cov_threshold cov_incremental.normal_cov_threshold cov_incremental.normal_cov_incre_min
cov_incremental.normal_cov_update_interval""".split()


def write(tmp_path, text):
    p = tmp_path / "params.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def test_every_reference_key_is_accepted():
    names = {s.name for s in param_specs()}
    assert set(ISSUE_KEYS) <= names


def test_defaults_are_the_m2dgr_reference():
    c = Config()
    assert c.mapping.voxel_size == 1.6 and c.mapping.max_layer == 3 and c.mapping.max_points_size == 1000
    assert c.cov_incremental.normal_cov_incre_min == 200 and c.cov_incremental.normal_cov_update_interval == 100
    assert c.noise_model.ranging_cov == 0.04
    assert c.sigma_omega_rad == pytest.approx(np.deg2rad(0.1))
    R, t = c.extrinsic
    assert np.allclose(R, np.eye(3)) and np.allclose(t, [0.27255, -0.00053, 0.17954])


def test_shipped_yaml_loads_to_the_defaults():
    from pathlib import Path

    cfg = Config.from_yaml(Path(__file__).parents[1] / "config" / "velodyne32.yaml")
    assert cfg.flat() == Config().flat()


def test_ros2_params_yaml_with_int_for_float_and_lidar_type_integer(tmp_path):
    p = write(tmp_path, """
        /**:
          ros__parameters:
            use_sim_time: true
            common: {lid_topic: /points}
            preprocess: {lidar_type: 3, blind: 1}
            mapping:
              voxel_size: 2
              extrinsic_R: [0, -1, 0, 1, 0, 0, 0, 0, 1]
        """)
    cfg = Config.from_yaml(p)
    assert cfg.common.lid_topic == "/points"
    assert cfg.preprocess.lidar_type == "ouster"
    assert cfg.preprocess.blind == 1.0 and isinstance(cfg.preprocess.blind, float)
    assert cfg.mapping.voxel_size == 2.0
    R, _ = cfg.extrinsic
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


def test_node_specific_section(tmp_path):
    p = write(tmp_path, """
        loglio2_odom:
          ros__parameters:
            mapping: {voxel_size: 0.8}
        other_node:
          ros__parameters:
            mapping: {voxel_size: 9.0}
        """)
    assert load_params_yaml(p, node_name="loglio2_odom") == {"mapping.voxel_size": 0.8}


@pytest.mark.parametrize("key,value,fragment", [
    ("mapping.voxel_size", -1.0, "mapping.voxel_size = -1.0 must be > 0"),
    ("mapping.max_layer", 9, "mapping.max_layer = 9 must be in [0, 6]"),
    ("preprocess.lidar_type", "lidarx", "preprocess.lidar_type = 'lidarx' is unknown"),
    ("preprocess.lidar_type", 7, "preprocess.lidar_type = 7 is unknown"),
    ("mapping.extrinsic_T", [0.0, 1.0], "mapping.extrinsic_T = [0.0, 1.0] must have 3 values"),
    ("mapping.extrinsic_R", [1.0] * 9, "must be a rotation matrix"),
    ("mapping.max_iteration", 2.5, "mapping.max_iteration: expected an integer"),
    ("normal.check_normal", "yes", "normal.check_normal: expected a boolean"),
    ("mapping.voxel_sise", 1.0, "did you mean 'mapping.voxel_size'"),
])
def test_invalid_parameters_are_refused_with_the_key_named(key, value, fragment):
    with pytest.raises(ConfigError) as e:
        Config.from_flat({key: value})
    assert fragment in str(e.value)


def test_yaml_round_trip(tmp_path):
    cfg = Config().replace(**{"mapping.voxel_size": 0.8, "odometry.mode": "pvlio", "noise_model.b_gyr_cov": 4e-6,
                              "noise_model.acc_cov": 1e20, "common.lid_topic": "/a:b"})
    p = tmp_path / "out.yaml"
    p.write_text(cfg.to_yaml())
    assert Config.from_yaml(p).flat() == cfg.flat()


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        Config.from_yaml(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        Config.from_yaml(bad)


@pytest.mark.parametrize("name", ["velodyne32.yaml", "vlp16.yaml", "ouster64.yaml"])
def test_every_shipped_params_file_loads(name):
    from pathlib import Path

    cfg = Config.from_yaml(Path(__file__).parents[1] / "config" / name)
    assert cfg.preprocess.scan_line in (16, 32, 64)


# the reference LOG-LIO2 config/m2dgr.yaml as published (ROS 1 layout: groups at the top level)
M2DGR_REFERENCE = """
common: {lid_topic: /velodyne_points, imu_topic: /handsfree/imu, time_sync_en: false, lidar_time_offset: 0.0}
preprocess: {lidar_type: 2, scan_line: 32, scan_rate: 10, timestamp_unit: 2, Horizon_SCAN: 1800, blind: 2,
             point_filter_num: 4}
mapping: {down_sample_size: 0.4, max_iteration: 3, voxel_size: 1.6, max_layer: 3,
          layer_point_size: [5, 5, 5, 5, 5], plannar_threshold: 0.01, max_points_size: 1000,
          max_cov_points_size: 1000, fov_degree: 360, det_range: 100, extrinsic_est_en: false,
          extrinsic_T: [0.27255, -0.00053, 0.17954], extrinsic_R: [1, 0, 0, 0, 1, 0, 0, 0, 1]}
noise_model: {ranging_cov: 0.04, angle_cov: 0.1, acc_cov: 3.7686306102624571e-02,
              gyr_cov: 2.3417543020438883e-03, b_acc_cov: 1.1416642385952368e-03,
              b_gyr_cov: 1.4428407712885209e-05}
publish: {pub_voxel_map: true, publish_max_voxel_layer: 1, path_en: true, scan_publish_en: true,
          dense_publish_en: true, scan_bodyframe_pub_en: true}
pcd_save: {pcd_save_en: false, interval: -1}
log: {enable: true}
normal: {project_name: log_lio, compute_table: false, ring_table_dir: /config/m2dgr, compute_normal: true,
         check_normal: true}
cov_scale: {roughness_cov_scale: 0.005, incident_cov_max: 0.005, incident_cov_scale: 0.5,
            visual_ray_scale: 0.05, visual_tan_scale: 1.0, visual_a_scale: 0.5}
cov_incremental: {lambda_cov_threshold: 0.001, normal_cov_threshold: 0.001, normal_cov_incre_min: 200,
                  normal_cov_update_interval: 100}
"""


def test_reference_m2dgr_yaml_loads_and_names_what_it_does_not_use(tmp_path, caplog):
    p = write(tmp_path, M2DGR_REFERENCE)
    with caplog.at_level("WARNING", logger="loglio2_ros.core.config"):
        c = Config.from_yaml(p)
    assert c.preprocess.lidar_type == "velodyne"
    assert c.cov_scale.roughness_cov_scale == 0.005 and c.cov_scale.incident_cov_scale == 0.5
    assert c.noise_model.acc_cov == pytest.approx(3.7686306102624571e-02, rel=0, abs=0)
    assert c.mapping.extrinsic_T == [0.27255, -0.00053, 0.17954]
    assert c.preprocess.timestamp_unit == 2 and c.time_unit == "us"  # the reference's code: forced to us
    assert Config().time_unit == "auto"
    unused = sorted(r.getMessage().split("'")[1] for r in caplog.records if "is not used" in r.getMessage())
    assert unused == sorted(["mapping.max_cov_points_size", "mapping.fov_degree",
                             "mapping.extrinsic_est_en", "log.enable", "normal.project_name", "normal.compute_table",
                             "normal.ring_table_dir", "cov_scale.visual_ray_scale", "cov_scale.visual_tan_scale",
                             "cov_scale.visual_a_scale"])


def test_a_typo_next_to_the_reference_keys_is_still_refused(tmp_path):
    p = write(tmp_path, M2DGR_REFERENCE.replace("max_cov_points_size", "max_cov_point_size"))
    with pytest.raises(ConfigError, match=r"unknown parameter 'mapping.max_cov_point_size'.*did you mean"):
        Config.from_yaml(p)

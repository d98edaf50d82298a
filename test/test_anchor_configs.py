"""Every configuration file the reference systems publish loads, offline and in the node, and every key in it is
either used (under our name or an alias of the same meaning) or named in a warning with the reason.

The files are written here from the published key sets (LOG-LIO2 config/*.yaml: ROS 1 layout; FAST-LIO's ROS 2
branch config/*.yaml: `/**: ros__parameters:`), with their values, including the YAML 1.1 float `4e-06`."""
import logging
import textwrap

import pytest
from conftest import capture_node_warnings

from loglio2_ros.core.config import (REFERENCE_ALIASES, Config, ConfigError, load_params_yaml, param_specs,
                                     reference_key_unused)

LOGLIO2_COMMON = """
        normal: {project_name: log_lio, compute_table: false, ring_table_dir: "/config/{name}",
                 compute_normal: true{check}}
        log: {enable: true}
        pcd_save: {pcd_save_en: false, interval: -1}
        publish: {pub_voxel_map: {voxmap}, publish_max_voxel_layer: 1, path_en: true, scan_publish_en: true,
                  dense_publish_en: true, scan_bodyframe_pub_en: true}
        """

LOGLIO2 = {  # tiev-tongji/LOG-LIO2 config/
    "m2dgr.yaml": """
        common: {lid_topic: "/velodyne_points", imu_topic: "/handsfree/imu", time_sync_en: false, lidar_time_offset: 0.0}
        preprocess: {lidar_type: 2, scan_line: 32, scan_rate: 10, timestamp_unit: 2, Horizon_SCAN: 1800, blind: 2,
                     point_filter_num: 4}
        mapping:
            down_sample_size: 0.4
            max_iteration: 3
            voxel_size: 1.6
            max_layer: 3
            layer_point_size: [ 5, 5, 5, 5, 5 ]
            plannar_threshold: 0.01
            max_points_size: 1000
            max_cov_points_size: 1000
            fov_degree:    360
            det_range:     100.0
            extrinsic_est_en:  false
            extrinsic_T: [ 0.27255, -0.00053, 0.17954 ]
            extrinsic_R: [ 1, 0, 0, 0, 1, 0, 0, 0, 1 ]
        noise_model: {ranging_cov: 0.04, angle_cov: 0.1, acc_cov: 3.7686306102624571e-02,
                      gyr_cov: 2.3417543020438883e-03, b_acc_cov: 1.1416642385952368e-03,
                      b_gyr_cov: 1.4428407712885209e-05}
        cov_scale: {roughness_cov_scale: 0.005, incident_cov_max: 0.005, incident_cov_scale: 0.5,
                    visual_ray_scale: 0.05, visual_tan_scale: 1.0, visual_a_scale: 0.5}
        cov_incremental: {lambda_cov_threshold: 0.001, normal_cov_threshold: 0.001, normal_cov_incre_min: 200,
                          normal_cov_update_interval: 100, num_update_thread: 4}
        ground_truth: {extrinsic_T: [ 0.16, 0.0, 0.84 ], extrinsic_R: [ 1, 0, 0, 0, 1, 0, 0, 0, 1 ]}
        """ + LOGLIO2_COMMON.replace("{name}", "m2dgr").replace("{check}", ", check_normal: true")
                            .replace("{voxmap}", "true"),
    "newer_college.yaml": """
        common: {lid_topic: "/os1_cloud_node/points", imu_topic: "/os1_cloud_node/imu", time_sync_en: false}
        preprocess: {lidar_type: 3, scan_line: 64, scan_rate: 10, timestamp_unit: 3, Horizon_SCAN: 1024, blind: 2,
                     point_filter_num: 4}
        mapping:
            down_sample_size: 0.4
            max_iteration: 3
            voxel_size: 3.2
            max_layer: 3
            layer_point_size: [ 5, 5, 5, 5, 5 ]
            plannar_threshold: 0.01
            max_points_size: 2000
            max_cov_points_size: 2000
            fov_degree:    360
            det_range:     120.0
            extrinsic_est_en:  false
            extrinsic_T: [-0.006253, 0.011775, -0.028535]
            extrinsic_R: [ -1, 0, 0, 0, -1, 0, 0, 0, 1 ]
        noise_model:
            ranging_cov: 0.04
            angle_cov: 0.1
            acc_cov: 0.1
            gyr_cov: 0.1
            b_acc_cov: 0.000106
            b_gyr_cov: 4e-06
        cov_scale: {roughness_cov_scale: 0.01, incident_cov_max: 0.01, incident_cov_scale: 0.8,
                    visual_ray_scale: 0.05, visual_tan_scale: 1.0, visual_a_scale: 0.5}
        cov_incremental: {lambda_cov_threshold: 0.0001, normal_cov_threshold: 0.00001, normal_cov_incre_min: 400000,
                          normal_cov_update_interval: 100, num_update_thread: 4}
        ground_truth:
            extrinsic_T: [ 0.04249269, 0.06466842, -0.01845775 ]
            extrinsic_R: [ 0.70992163,  0.02460003,  0.70385092, -0.70414167,  0.00493623,  0.71004236,
                           0.01399269, -0.99968519,  0.02082624 ]
        """ + LOGLIO2_COMMON.replace("{name}", "newer_college").replace("{check}", "").replace("{voxmap}", "false"),
    "viral.yaml": """
        common: {lid_topic: "/os1_cloud_node1/points", imu_topic: "/imu/imu", time_sync_en: false,
                 lidar_time_offset: -0.10}
        preprocess: {lidar_type: 3, scan_line: 16, scan_rate: 10, timestamp_unit: 3, Horizon_SCAN: 1024, blind: 2,
                     point_filter_num: 4}
        mapping: {down_sample_size: 0.5, max_iteration: 3, voxel_size: 2.0, max_layer: 3,
                  layer_point_size: [ 5, 5, 5, 5, 5 ], plannar_threshold: 0.01, max_points_size: 1000,
                  max_cov_points_size: 1000, fov_degree: 360, det_range: 100.0, extrinsic_est_en: false,
                  extrinsic_T: [ -0.05, 0.0, 0.055 ], extrinsic_R: [ 1, 0, 0, 0, 1, 0, 0, 0, 1 ]}
        noise_model: {ranging_cov: 0.04, angle_cov: 0.1, acc_cov: 6.0e-2, gyr_cov: 5.0e-3, b_acc_cov: 8.0e-5,
                      b_gyr_cov: 3.0e-6}
        cov_scale: {roughness_cov_scale: 0.005, incident_cov_max: 0.005, incident_cov_scale: 0.5,
                    visual_ray_scale: 300.0, visual_tan_scale: 300.0, visual_a_scale: 0.3}
        cov_incremental: {lambda_cov_threshold: 0.001, normal_cov_threshold: 0.001, normal_cov_incre_min: 200,
                          normal_cov_update_interval: 100, num_update_thread: 4}
        ground_truth: {extrinsic_T: [ -0.293656, -0.012288, -0.273095 ], extrinsic_R: [ 1, 0, 0, 0, 1, 0, 0, 0, 1 ]}
        """ + LOGLIO2_COMMON.replace("{name}", "viral").replace("{check}", ", check_normal: false")
                            .replace("{voxmap}", "false"),
}


def _fastlio(lid, imu, pre, mapping, pfn=4):
    """FAST-LIO ROS 2 (hku-mars/FAST_LIO, ROS2 branch) config/*.yaml: top-level keys and the groups."""
    return f"""
        /**:
            ros__parameters:
                feature_extract_enable: false
                point_filter_num: {pfn}
                max_iteration: 3
                filter_size_surf: 0.5
                filter_size_map: 0.5
                cube_side_length: 1000.0
                runtime_pos_log_enable: false
                map_file_path: "./test.pcd"
                common:
                    lid_topic:  "{lid}"
                    imu_topic:  "{imu}"
                    time_sync_en: false
                    time_offset_lidar_to_imu: 0.0
                preprocess: {pre}
                mapping:
                    acc_cov: 0.1
                    gyr_cov: 0.1
                    b_acc_cov: 0.0001
                    b_gyr_cov: 0.0001
                    {mapping}
                    extrinsic_est_en:  false
                    extrinsic_R: [ 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
                publish:
                    path_en:  true
                    effect_map_en: false
                    map_en: false
                    scan_publish_en:  true
                    dense_publish_en: true
                    scan_bodyframe_pub_en: true
                pcd_save:
                    pcd_save_en: true
                    interval: -1
        """


FASTLIO = {
    "velodyne.yaml": _fastlio("/velodyne_points", "/imu/data",
                              "{lidar_type: 2, scan_line: 32, scan_rate: 10, timestamp_unit: 2, blind: 2.0}",
                              "fov_degree: 180.0\n                    det_range: 100.0\n"
                              "                    extrinsic_T: [ 0.0, 0.0, 0.28]"),
    "ouster64.yaml": _fastlio("/os_cloud_node/points", "/os_cloud_node/imu",
                              "{lidar_type: 3, scan_line: 64, timestamp_unit: 3, blind: 4.0}",
                              "fov_degree: 180.0\n                    det_range: 150.0\n"
                              "                    extrinsic_T: [ 0.0, 0.0, 0.0 ]"),
    "mid360.yaml": _fastlio("/livox/lidar", "/livox/imu", "{lidar_type: 1, scan_line: 4, blind: 0.5}",
                            "fov_degree: 360.0\n                    det_range: 100.0\n"
                            "                    extrinsic_T: [ -0.011, -0.02329, 0.04412 ]", pfn=3),
    "avia.yaml": _fastlio("/livox/lidar", "/livox/imu", "{lidar_type: 1, scan_line: 6, blind: 4.0}",
                          "fov_degree: 90.0\n                    det_range: 450.0\n"
                          "                    extrinsic_T: [ 0.04165, 0.02326, -0.0284 ]", pfn=3),
}
ANCHORS = {**{f"LOG-LIO2/{k}": v for k, v in LOGLIO2.items()}, **{f"FAST-LIO/{k}": v for k, v in FASTLIO.items()}}


def write(tmp_path, name, text):
    p = tmp_path / name.replace("/", "_")
    p.write_text(textwrap.dedent(text))
    return p


def unaccounted(keys, warned):
    """Keys neither ours, nor an alias of ours, nor named in a warning that gives the reason."""
    ours = {s.name for s in param_specs()}
    return sorted(k for k in keys if k not in ours and k not in REFERENCE_ALIASES
                  and not (k in warned and reference_key_unused(k)))


@pytest.mark.parametrize("name", sorted(ANCHORS))
def test_anchor_config_loads_offline_with_every_key_accounted_for(tmp_path, caplog, name):
    p = write(tmp_path, name, ANCHORS[name])
    keys = load_params_yaml(p)
    assert len(keys) > 30
    with caplog.at_level(logging.INFO, logger="loglio2_ros.core.config"):
        cfg = Config.from_yaml(p)
    warned = {r.getMessage().split("'")[1] for r in caplog.records if r.levelno == logging.WARNING}
    read_as = {r.getMessage().split("'")[1] for r in caplog.records if "read as" in r.getMessage()}
    assert unaccounted(keys, warned) == []
    assert read_as == {k for k in keys if k in REFERENCE_ALIASES}  # each alias said once
    for alias, key in REFERENCE_ALIASES.items():  # the value of an alias reached our key
        if alias in keys:
            assert cfg.flat()[key] == pytest.approx(keys[alias]) if isinstance(keys[alias], float) \
                else cfg.flat()[key] == keys[alias]
    if name.startswith("FAST-LIO"):
        assert cfg.noise_model.acc_cov == 0.1 and cfg.noise_model.b_gyr_cov == 0.0001
        assert cfg.mapping.down_sample_size == 0.5 and cfg.pcd_save.pcd_save_en
        assert cfg.pcd_save.map_file_path == "./test.pcd" and cfg.publish.map_en is False


def test_yaml_1_1_exponent_without_a_dot_is_a_number(tmp_path):
    cfg = Config.from_yaml(write(tmp_path, "nc", LOGLIO2["newer_college.yaml"]))
    assert cfg.noise_model.b_gyr_cov == 4e-06 and isinstance(cfg.noise_model.b_gyr_cov, float)
    assert cfg.cov_incremental.normal_cov_threshold == 1e-05


def test_fastlio_time_offset_and_filter_num_reach_our_keys(tmp_path):
    text = FASTLIO["mid360.yaml"].replace("time_offset_lidar_to_imu: 0.0", "time_offset_lidar_to_imu: -0.05")
    cfg = Config.from_yaml(write(tmp_path, "m", text))
    assert cfg.common.lidar_time_offset == -0.05 and cfg.preprocess.point_filter_num == 3
    assert cfg.mapping.extrinsic_T == [-0.011, -0.02329, 0.04412] and cfg.preprocess.lidar_type == "livox"


def test_alias_and_key_that_disagree_are_refused(tmp_path):
    p = write(tmp_path, "c", "mapping: {acc_cov: 0.1}\nnoise_model: {acc_cov: 0.2}\n")
    with pytest.raises(ConfigError, match="'mapping.acc_cov' = 0.1 and 'noise_model.acc_cov' = 0.2"):
        Config.from_yaml(p)
    p = write(tmp_path, "d", "mapping: {acc_cov: 0.1}\nnoise_model: {acc_cov: 0.1}\n")
    assert Config.from_yaml(p).noise_model.acc_cov == 0.1


# ------------------------------------------------------------------------------------------------ in the node
def _as_ros2(text):
    body = textwrap.indent(textwrap.dedent(text), " " * 8)
    return "/**:\n    ros__parameters:\n" + body


@pytest.mark.parametrize("name", sorted(ANCHORS))
def test_anchor_config_in_the_node(ros_context, tmp_path, monkeypatch, name):
    """ROS 1 layout files are refused in one line; in the ROS 2 layout the node runs on exactly the offline
    configuration and every key is declared, read through an alias, or warned about with the reason."""
    pytest.importorskip("rclpy")
    from loglio2_ros.ros import odom_node

    ctx, _ = ros_context
    monkeypatch.chdir(tmp_path)  # FAST-LIO's files save the map (pcd_save_en: true) to ./test.pcd at shutdown
    text = ANCHORS[name]
    offline = Config.from_yaml(write(tmp_path, name, text))
    if name.startswith("LOG-LIO2"):
        with pytest.raises(ConfigError, match="ros__parameters") as e:
            odom_node.OdomNode(context=ctx, cli_args=["--ros-args", "--params-file",
                                                      str(write(tmp_path, name, text))])
        assert "\n" not in str(e.value)
        text = _as_ros2(text)
    p = write(tmp_path, name + ".ros2", text)
    warned = capture_node_warnings(monkeypatch)
    node = odom_node.OdomNode(context=ctx, cli_args=["--ros-args", "--params-file", str(p)])
    try:
        assert node.config.flat() == offline.flat()
        for alias, key in REFERENCE_ALIASES.items():  # `ros2 param get` shows the value read via the alias
            if alias in load_params_yaml(p):
                assert node.get_parameter(key).value == pytest.approx(offline.flat()[key]) \
                    if isinstance(offline.flat()[key], float) else node.get_parameter(key).value == offline.flat()[key]
    finally:
        node.destroy_node()
    named = {w.split("'")[1] for w in warned if "is not used by loglio2_ros" in w}
    assert unaccounted(load_params_yaml(p), named) == []
    assert not [w for w in warned if "unknown parameter" in w or "no section" in w]
    if name.startswith("FAST-LIO"):
        assert (tmp_path / "test.pcd").is_file()  # pcd_save honoured

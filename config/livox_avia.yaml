# Livox Avia (livox_ros_driver2, PointCloud2 with xfer_format 0 or CustomMsg): 6 lines, non-repetitive
# rosette, 10 Hz. Sensor keys for the Avia; the estimator keys are the defaults of velodyne32.yaml.
# ros2 run loglio2_ros odom_node --ros-args --params-file config/livox_avia.yaml
/**:
  ros__parameters:
    common:
      lid_topic: /livox/lidar
      imu_topic: /livox/imu
      lidar_time_offset: 0.0
      time_sync_en: false
    preprocess:
      lidar_type: livox
      scan_line: 6
      scan_rate: 10.0
      blind: 1.0
      max_range: 200.0
      point_filter_num: 3
      timestamp_unit: -1  # -1 detect the per-point time unit (the driver writes ns)
      livox_tag_filter: noise  # drop the points the driver tags as noise (counted)
    mapping:
      down_sample_size: 0.4
      max_iteration: 3
      voxel_size: 1.6
      max_layer: 3
      layer_point_size: [5, 5, 5, 5, 5]
      plannar_threshold: 0.01
      max_points_size: 1000
      det_range: 100.0
      extrinsic_T: [0.04165, 0.02326, -0.0284]
      extrinsic_R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    noise_model:
      ranging_cov: 0.04
      angle_cov: 0.1
      acc_cov: 0.03768630610262457
      gyr_cov: 0.0023417543020438883
      b_acc_cov: 0.0011416642385952368
      b_gyr_cov: 1.4428407712885209e-05
    cov_scale:
      roughness_cov_scale: 0.005
      incident_cov_scale: 0.5
      incident_cov_max: 0.005
    cov_incremental:
      lambda_cov_threshold: 0.001
      normal_cov_threshold: 0.001
      normal_cov_incre_min: 200
      normal_cov_update_interval: 100
    normal:
      compute_normal: true
      normal_method: auto  # neighbour normals: the non-repetitive pattern has no rings for Ring FALS
      check_normal: true
    odometry:
      mode: log2i
      undistort: true
      init_time: 0.0
      init_imu_samples: 20
      max_gyro: 10.0
      max_acc: 100.0
      imu_max_gap: 0.05
      imu_wait: 0.5
      max_velocity: 50.0
      degeneracy_threshold: 0.01
      degeneracy_suppress: 0.003
    publish:
      path_en: true
      scan_publish_en: true
      dense_publish_en: false
      pub_voxel_map: true
      publish_max_voxel_layer: 1
      planes_rate: 1.0
      scan_queue_size: 5
      odom_frame: camera_init
      body_frame: body

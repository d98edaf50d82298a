# Ouster OS1-64 (1024 columns, 10 Hz), values after the reference's newer_college.yaml;
# extrinsic: the OS1's internal IMU -> LiDAR transform (check your sensor's metadata).
/**:
  ros__parameters:
    common:
      lid_topic: /os_cloud_node/points
      imu_topic: /os_cloud_node/imu
      lidar_time_offset: 0.0
      time_sync_en: false
    preprocess:
      lidar_type: ouster
      scan_line: 64
      scan_rate: 10.0
      Horizon_SCAN: 1024
      blind: 0.5
      max_range: 200.0
      point_filter_num: 4
      timestamp_unit: -1  # -1 detect the per-point time unit; 0 s, 1 ms, 2 us, 3 ns force it
    mapping:
      down_sample_size: 0.4
      max_iteration: 3
      voxel_size: 3.2
      max_layer: 3
      layer_point_size: [5, 5, 5, 5, 5]
      plannar_threshold: 0.01
      max_points_size: 2000
      det_range: 100.0
      extrinsic_T: [-0.006253, 0.011775, 0.028535]
      extrinsic_R: [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0]
    noise_model:
      ranging_cov: 0.04
      angle_cov: 0.1
      acc_cov: 0.1
      gyr_cov: 0.1
      b_acc_cov: 0.000106
      b_gyr_cov: 4.0e-06
    cov_scale:
      roughness_cov_scale: 0.01
      incident_cov_scale: 0.8
      incident_cov_max: 0.01
    cov_incremental:
      lambda_cov_threshold: 0.001
      normal_cov_threshold: 0.001
      normal_cov_incre_min: 200
      normal_cov_update_interval: 100
    normal:
      compute_normal: true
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
    startup:
      zero_velocity_updates: true
      zupt_sigma: 0.01
      zupt_motion: 0.05
      zupt_max_displacement: 0.1
      zupt_max_time: 10.0
      rest_max_speed: 0.05
      rest_window: 0.5
      moving_start_speed: 0.5
      moving_gravity_sigma: 0.5
      imu_motion_gyro: 0.05
      imu_motion_acc: 0.02
    axis_features:
      enable: true
      normal_min: 0.6
      max_candidates: 400
      radius: 0.5
      neighbors: 20
      min_neighbors: 6
      normal_agree: 0.7
      thickness: 0.03
      max_points: 20000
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
      base_frame: ""  # "" publishes the IMU (body) pose; e.g. base_link with base_extrinsic_T/R = the IMU in it
      base_extrinsic_T: [0.0, 0.0, 0.0]
      base_extrinsic_R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
      base_extrinsic_from_tf: false
      lidar_frame: ""  # "" takes the clouds' frame_id for the static body -> lidar transform
      tf: true
      invert_tf: false
      scan_bodyframe_pub_en: true
      map_en: true
      map_rate: 0.2
      map_voxel_size: 0.2
      planes_full_period: 10.0
      no_data_timeout: 5.0
      diagnostics_rate: 1.0
    pcd_save:
      pcd_save_en: false
      interval: -1
      map_file_path: PCD/scans.pcd

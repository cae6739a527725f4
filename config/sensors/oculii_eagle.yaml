# Oculii Eagle 4D imaging radar as driven by the Oculii ROS driver.
name: oculii_eagle
topic: /radar_enhanced_pcl          # sensor_msgs/PointCloud, channels below
topic_pcl2: /radar_enhanced_pcl2    # sensor_msgs/PointCloud2, 17 FLOAT32 fields
frame_id: oculii
rate_hz: 14.0
doppler_sign: 1.0          # +1: this driver reports positive when receding (our convention);
                           # the adapters multiply by it, the simulator writes our sign
fov_azimuth_deg: 113.0
fov_elevation_deg: 45.0
max_range_m: 120.0
min_range_m: 1.0
range_resolution_m: 0.86
azimuth_resolution_deg: 0.5
elevation_resolution_deg: 1.0
# Rays cast per frame to sample the scene before binning into resolution cells.
ray_azimuth_step_deg: 0.8
ray_elevation_step_deg: 1.5
points_budget: 320         # mean detections a frame the driver emits in a rich scene
antenna_rolloff_db: 10.0   # two-way gain loss at the FOV edge (quadratic pattern)
# Radar equation P = K A^2 cos^2(theta) / d^4, in dB above the noise floor.
power_constant_db: 85.0
detection_threshold_db: 12.0
fading_sigma_db: 4.0       # log-normal fading of each cell's power
doppler_noise_mps: 0.03
position_noise_fraction: 0.3   # 1-sigma noise as a fraction of a resolution cell
# Multipath: ground bounce mirrors a detection below the ground; wall bounce puts a
# ghost behind a strong specular reflector at the total path length.
ground_ghost_probability: 0.12
ground_ghost_loss_db: 6.0
wall_ghost_probability: 0.25
wall_ghost_loss_db: 8.0
clutter_points_mean: 12.0
pedestrian_transmission: 0.5   # chance a ray continues past a pedestrian
# Driver adapter (ltr2_cmr.adapters; the simulator ignores these). Same names for the
# PointCloud channels and the PointCloud2 fields; every other field goes to extras.
field_names: {x: x, y: y, z: z, doppler: Doppler, power: Power}
power_kind: snr_db         # snr_db (Oculii Power) or rcs_dbsm
check_frame_id: true       # reject frames whose header.frame_id is not frame_id

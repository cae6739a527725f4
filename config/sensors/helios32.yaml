# RoboSense RS-Helios-32 (5515) as driven by rslidar_sdk, XYZIRT build.
name: rs_helios_32
topic: /rslidar_points
frame_id: rslidar
layout: XYZIRT            # XYZIRT (point_step 26) or XYZI (point_step 16)
width_is_rings: true      # rslidar_sdk default: width = rings, height = columns
rate_hz: 10.0
columns: 1800             # 0.2 deg azimuth resolution
min_range_m: 0.4
max_range_m: 150.0
range_noise_m: 0.02
# Ring elevations in ring order (ring 0 first), degrees. Non-uniform: dense near the
# horizon, sparse towards the ground, -55..+15 deg as the Helios 5515 datasheet gives.
ring_elevations_deg: [-55.0, -49.5, -44.5, -40.0, -36.0, -32.0, -28.5, -25.0, -22.0, -19.0,
                      -16.0, -14.67, -13.33, -12.0, -10.67, -9.33, -8.0, -6.67, -5.33, -4.0,
                      -2.67, -1.33, 0.0, 1.33, 2.67, 4.0, 5.5, 7.0, 9.0, 11.0, 13.0, 15.0]
# Intensity model rho0 cos(theta) / d^2 * exp(-2 alpha d), scaled to 0..255.
intensity_scale: 2500.0
atmospheric_alpha_per_km: 0.03
dropout_probability: 0.01        # random missing returns (dark or specular spots)
min_detectable_intensity: 0.05   # below this (after attenuation) the return is lost
# Smoke: extinction coefficient inside the cloud (1/m) and what a scattering event does.
smoke_extinction_per_m: 0.6
smoke_early_return_probability: 0.7   # else the scattered beam is lost
smoke_return_intensity: 4.0
# Driver adapter (ltr2_cmr.adapters; the simulator ignores these). Layout "generic" reads
# any PointCloud2 through field_names (null: the message has no such field).
field_names: {x: x, y: y, z: z, intensity: intensity, ring: ring, timestamp: timestamp}
timestamp_mode: absolute  # per-point time: absolute (rslidar_sdk), relative (to header stamp) or auto
timestamp_scale: 1.0      # multiply the timestamp field by this to get seconds (1e-9 for ns)
check_frame_id: true      # reject clouds whose header.frame_id is not frame_id

# Simulator settings beyond the sensors (config/sensors/*.yaml) and the base.
physics_dt_s: 0.01          # integration step of the base
ground_truth_rate_hz: 50.0
lidar_config: sensors/helios32.yaml
radar_config: sensors/oculii_eagle.yaml
base_config: sensors/scout2.yaml
# Scripted teach pilot: drives the scenario path like a person with a joystick would.
pilot:
  cruise_speed_mps: 1.2
  speed_variation_mps: 0.15     # slow random speed changes around the cruise speed
  lateral_wobble_m: 0.12        # amplitude of the lateral weave around the path
  wobble_wavelength_m: 14.0
  lookahead_m: 1.6
  max_lateral_accel_mps2: 0.6   # slows down in curves
  stops_per_100m: 0.6           # short stops (looking around, waiting for people)
  stop_duration_s: [1.5, 4.0]
  end_tolerance_m: 0.5
# World generation.
world:
  terrain_cell_m: 2.0
  terrain_margin_m: 60.0        # terrain exists this far from the path
  path_clearance_m: 1.4         # no object closer than this to the path centre line

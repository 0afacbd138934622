# Parameters of the `estimator` node: live GPS (sensor_msgs/NavSatFix), IMU (sensor_msgs/Imu) and
# rudder (std_msgs/Float64 or sensor_msgs/JointState) topics -> /ship/state, /ship/rudder, /ship/odom
# as the simulator publishes them, and /diagnostics (ship_ident/ros/estimator_node.py, docs/bags.md).
# The built-in defaults; the extraction settings are those of `ship-ident extract` and the player:
#   ros2 run ship_ident estimator --ros-args --params-file $(ros2 pkg prefix ship_ident)/share/ship_ident/config/estimator.yaml
estimator:
  ros__parameters:
    rudder_type: auto                   # type of the rudder topic: 'float64' (std_msgs/Float64), 'jointstate' (sensor_msgs/JointState, joint rudder_joint) or 'auto' (that of its first publisher) (auto | float64 | jointstate)
    sensor_qos: best_effort             # reliability of the sensor subscriptions: 'best_effort' (matches every driver) or 'reliable' (best_effort | reliable)
    qos_depth: 100                      # keep-last depth of the sensor subscriptions [1, 10000]
    diagnostics_period_s: 1.0           # wall seconds between /diagnostics messages [0.05, 3600]
    executor: events                    # 'events': rclpy's EventsExecutor (C++; the SingleThreadedExecutor where rclpy has none) or 'single' (events | single)
    log_period_s: 10.0                  # sensor seconds between log lines (0 = quiet) [0, 1e+07]
    gps_topic: '/gps/fix'               # extract: GPS topic (sensor_msgs/NavSatFix)
    imu_topic: '/imu/data'              # extract: IMU topic (sensor_msgs/Imu: orientation of the FLU body in ENU, REP 145)
    rudder_topic: '/rudder'             # extract: rudder indicator topic (std_msgs/Float64, or sensor_msgs/JointState when stamped)
    rudder_joint: rudder                # extract: name of the rudder joint in a JointState rudder topic
    rudder_unit: rad                    # extract: unit of the rudder value in the bag: 'rad' or 'deg' (rad | deg)
    rudder_sign: 1.0                    # extract: sign of the rudder value: +1 if positive turns the ship to starboard, -1 if to port
    imu_yaw_offset_deg: 0.0             # extract: IMU mounting yaw: angle of the IMU x axis from the bow, counter-clockwise (deg) [-360, 360]
    rate_hz: 10.0                       # extract: identification rate: the output grid (Hz) [0.1, 1000]
    stamp_source: header                # extract: time of each message: 'header' (its stamp; Float64 has none and uses the log time) or 'log' (the bag's receive time) (header | log)
    gps_latency_s: 0.0                  # extract: subtracted from GPS times (use when the fixes are stamped on reception) [-10, 10]
    max_stamp_skew_s: 5.0               # extract: a header stamp farther than this from the message's log time is rejected (a broken or unsynchronised clock: use stamp_source log for such bags) (s) [0.001, 1e+09]
    gps_sigma_m: 1.0                    # extract: horizontal GPS noise, 1 sigma (m), for the Kalman filter [0.001, 1000]
    accel_noise: 0.005                  # extract: accelerometer white noise density (m/s^2/sqrt(Hz)) for the Kalman filter [1e-06, 100]
    accel_bias_walk: 0.0005             # extract: random walk of the accelerometer bias (m/s^2/sqrt(s)) [1e-09, 10]
    accel_bias_sigma: 0.02              # extract: initial uncertainty (1 sigma) of the horizontal accelerometer bias, levelling error included (m/s^2) [1e-06, 10]
    estimate_gyro_bias: true            # extract: remove the gyro bias, estimated from the heading (offline: its mean; live: a bias filter)
    gyro_bias_sigma_deg_s: 0.2          # extract: live (causal) estimate: prior uncertainty (1 sigma) of the gyro bias, its turn-on bias (deg/s); the bias is then estimated from the heading [1e-06, 100]
    use_accel: true                     # extract: aid the velocity filter with the IMU's accelerations (when the IMU provides them)
    no_accel_noise: 0.05                # extract: without accelerations: random-walk density of body u, v (m/s^2/sqrt(Hz)) [1e-06, 100]
    max_speed_mps: 25.0                 # extract: a fix implying a higher speed from the last good one is an impossible jump (m/s) [0.1, 1000]
    jump_tolerance_m: 10.0              # extract: allowance added to the jump test for GPS noise (m) [0, 1e+06]
    max_gps_gap_s: 1.0                  # extract: grid points inside a longer gap between good fixes are dropped (s) [0.01, 3600]
    max_imu_gap_s: 0.2                  # extract: grid points inside a longer gap between IMU samples are dropped (s) [0.001, 3600]
    max_rudder_age_s: 1.0               # extract: grid points whose last rudder reading is older are dropped (s) [0.001, 3600]
    rudder_mode: hold                   # extract: rudder on the grid: 'hold' (last reading) or 'interp' (linear between readings; offline only, the live estimate holds) (hold | interp)
    gps_antenna_x_m: 0.0                # extract: GPS antenna position relative to the IMU (the body origin), forward (m, body FLU) [-1000, 1000]
    gps_antenna_y_m: 0.0                # extract: GPS antenna position relative to the IMU (the body origin), to port (m, body FLU) [-1000, 1000]
    gps_covariance: message             # extract: GPS noise of each fix: 'message' (its position_covariance when the type is not UNKNOWN, else gps_sigma_m) or 'fixed' (gps_sigma_m) (message | fixed)
    output_lag_s: 2.0                   # extract: live (causal) estimate: the state at t is published once the sensors have reported up to t + this lag, and uses them (fixed-lag smoother; 0 = forward filter only) (s) [0, 10]
    max_wait_s: 0.5                     # extract: live (causal) estimate: a GPS or rudder stream that has not reported past a grid time is waited for at most this long, on the IMU's clock (s) [0, 10]
    startup_s: 30.0                     # extract: live (causal) estimate: the states of the first this many seconds after the filter starts (the first fix; again after a restart) are not published, counted: its velocity and accelerometer bias are still converging from their priors (0 = publish from the start) (s) [0, 600]
    gps_velocity_topic: ''              # extract: live (causal) estimate: the GPS receiver's own velocity (Doppler), ENU, geometry_msgs/TwistWithCovarianceStamped (ublox_gps fix_velocity) or TwistStamped (nmea_navsat_driver vel), type taken from the topic; '' = not used
    gps_velocity_sigma: 0.1             # extract: noise of the GPS velocity per axis, 1 sigma (m/s), when the message has no usable covariance (TwistStamped, or gps_covariance 'fixed') [0.001, 100]

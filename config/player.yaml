# Parameters of the `player` node: replay a bag of GPS, IMU and rudder messages and publish the
# estimated /ship/state, /ship/rudder, /ship/odom as the simulator does (ship_ident/ros/player_node.py,
# docs/bags.md). The built-in defaults; bag_path must be given:
#   ros2 run ship_ident player --ros-args --params-file $(ros2 pkg prefix ship_ident)/share/ship_ident/config/player.yaml \
#     -p bag_path:=bags/usv_zigzag_15_train
player:
  ros__parameters:
    bag_path: ''                        # the bag to replay: rosbag2 directory (mcap or sqlite3), bare .mcap file or ROS 1 .bag (required)
    rate: 1.0                           # replay speed: bag seconds per wall second (5 = five times real time); 0 = as fast as the consumer keeps up [0, 10000]
    loop: false                         # replay the bag again and again (stamps keep increasing)
    start_offset_s: 0.0                 # skip this many seconds at the start of the bag [0, 1e+07]
    publish_clock: true                 # publish /clock = the replayed bag time, for use_sim_time
    republish_raw: true                 # republish the accepted raw sensor messages on their bag topics
    causal: false                       # publish the forward Kalman filter (live-like, lags) instead of the smoother that ship-ident extract uses
    time_origin: bag                    # stamps: 'bag' = the bag's clock; 'zero' = seconds from the bag's first whole second (the CSV's t, the simulator's convention) (bag | zero)
    wait_for_subscribers_s: 0.0         # before the first message, wait up to this many wall seconds for a subscriber on every ship/* topic (0 = start at once) [0, 3600]
    max_samples_per_s: 500.0            # rate 0 only: at most this many estimated samples per wall second [1, 100000]
    max_unacked_samples: 400            # rate 0 only: at most this many samples published and not yet acknowledged by every reliable subscriber; then wait (at most 1 s) for the acknowledgements (20 = a wait every 20 samples, the flow control before 2026-12-17) [20, 900]
    log_period_s: 10.0                  # bag seconds between log lines (0 = quiet) [0, 1e+07]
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

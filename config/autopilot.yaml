# Parameters of the `autopilot` node (ship_ident/ros/autopilot_node.py): the built-in defaults.
#   ros2 run ship_ident autopilot --ros-args --params-file $(ros2 pkg prefix ship_ident)/share/ship_ident/config/autopilot.yaml
# pd: PID pole placement on the Nomoto model (Fossen 2011 15.3.1); mpc: needs model_path.
# Gains, tuning and the MPC cost: ship_ident/control.py and docs/closed_loop.md.
autopilot:
  ros__parameters:
    controller: pd
    ship: mariner
    heading_setpoint_deg: 0.0
    control_period_s: 0.0
    nomoto_k: 0.0
    nomoto_t: 0.0
    pd_zeta: 0.9
    pd_saturation_error_deg: 20.0
    model_path: ''
    wait_for_model: false
    model_check_period_s: 2.0
    horizon_s: 0.0
    mpc_blocks: 5
    mpc_max_iter: 6
    mpc_disturbance_gain: 0.5
    max_heading_age_s: 1.0
    qos_depth: 10

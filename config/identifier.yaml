# Parameters of the `identifier` node: its declared defaults (the working defaults), repeated here.
#   ros2 run ship_ident identifier --ros-args --params-file $(ros2 pkg prefix ship_ident)/share/ship_ident/config/identifier.yaml
# Topics (relative, remappable): ship/state, ship/rudder, ship/odom in; ship/prediction, /diagnostics out.
# Services: ~/save, ~/reset (std_srvs/Trigger). See ship_ident/ros/identifier_node.py and docs/online.md.
identifier:
  ros__parameters:
    dt: 0.0                  # transition interval (s); 0 = the stream's median interval (or the resumed model's)
    warmup_samples: 500      # transitions before the agent fixes its scaler and before publishing
    updates_per_sample: 0.0  # agent updates per transition; 0 = as many as the training worker can
    method: best             # published: best (agent, rls, stack, persistence: lower window RMSE, with hysteresis) | per-ddpg | rls
    shrink_to_persistence: true  # publish s + lambda (f(s) - s), lambda per DOF from the window: never worse than persistence
    diagnostics_horizon_s: 5.0   # horizon (s) of the rolling rollout skill on /diagnostics; 0 = off
    agent: per-ddpg          # trained online: per-ddpg | per-ddpg-faithful | ddpg | none
    hyperparameters: '{}'    # agent hyperparameter overrides, a JSON object, e.g. '{"buffer_size": 100000}'
    rls_forgetting: 0.9995   # RLS forgetting factor (memory ~ 1/(1 - lambda) samples)
    model_path: ''           # model directory to save to and resume from ('' = no saving); RLS: <model_path>-rls
    save_period_s: 60.0      # wall seconds between saves
    diagnostics_window: 600  # transitions in the sliding window of the /diagnostics metrics
    rudder_timeout: 0.0      # a rudder older than this (s) is stale; 0 = 2.5 dt
    max_forward_jump_s: 60.0 # a state this far (s) ahead of the last is a candidate segment: alone rejected (future_stamp)
    lr_final_fraction: 0.1   # floor of the agent's cosine lr schedule (final/initial): keeps a long-running node adapting
    seed: 0                  # agent seed
    trainer: process         # process | thread: where the agent trains
    trainer_priority: idle   # idle (SCHED_IDLE: trains on spare CPU only) | background (nice 10) | normal
    trainer_duty: 1.0        # at most this fraction of wall time (one core) spent training (the worker rests between bursts)
    trainer_between_states: true   # the worker times its updates to fall between states (lower latency)
    sync_period_s: 1.0       # wall seconds between weight syncs from the training worker
    state_source: twist      # where the state comes from: 'twist' (geometry_msgs/TwistStamped on ship/state) or 'odometry' (the body twist of a nav_msgs/Odometry on ship/odom, REP 105, e.g. -r ship/odom:=/odometry/filtered of robot_localization) (twist | odometry)
    qos_depth: 100           # keep-last depth of the best-effort input subscriptions
    diagnostics_period_s: 1.0 # wall seconds between /diagnostics messages

"""
Simulator -> identifier (learning online) -> autopilot (MPC on the identifier's latest save).

    ros2 launch ship_ident sim_identify_autopilot.launch.py model_path:=/tmp/ship_model
        [ship:=usv] [real_time_factor:=1.0]

The simulator (config/<ship>.yaml, maneuver external) is steered by the autopilot; the identifier
(config/identifier.yaml) learns from the same topics and saves its model to model_path every
save_period_s. Until the first save the autopilot steers with pd (wait_for_model), then the MPC
takes over and reloads each new save. Excite the ship while it learns by changing the setpoint,
e.g. ``ros2 param set /autopilot heading_setpoint_deg 20.0`` and back to 340.0, a few times.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    share = FindPackageShare('ship_ident')
    ship = LaunchConfiguration('ship')
    model_path = LaunchConfiguration('model_path')
    use_sim_time = ParameterValue(LaunchConfiguration('use_sim_time'), value_type=bool)
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                'ship',
                default_value='mariner',
                choices=['mariner', 'usv'],
                description='simulated ship; selects config/<ship>.yaml',
            ),
            DeclareLaunchArgument(
                'model_path',
                description='where the identifier saves its model '
                '(and the autopilot loads it from)',
            ),
            DeclareLaunchArgument(
                'real_time_factor',
                default_value='1.0',
                description='simulated seconds per wall second',
            ),
            DeclareLaunchArgument(
                'use_sim_time',
                default_value='true',
                choices=['true', 'false'],
                description='identifier on the simulator /clock',
            ),
            Node(
                package='ship_ident',
                executable='simulator',
                name='simulator',
                output='screen',
                parameters=[
                    [PathJoinSubstitution([share, 'config']), '/', ship, '.yaml'],
                    {
                        'maneuver': 'external',
                        'publish_clock': True,
                        'real_time_factor': ParameterValue(
                            LaunchConfiguration('real_time_factor'), value_type=float
                        ),
                    },
                ],
            ),
            Node(
                package='ship_ident',
                executable='identifier',
                name='identifier',
                output='screen',
                parameters=[
                    PathJoinSubstitution([share, 'config', 'identifier.yaml']),
                    {'model_path': model_path, 'use_sim_time': use_sim_time},
                ],
            ),
            Node(
                package='ship_ident',
                executable='autopilot',
                name='autopilot',
                output='screen',
                parameters=[
                    PathJoinSubstitution([share, 'config', 'autopilot.yaml']),
                    {
                        'ship': ship,
                        'controller': 'mpc',
                        'model_path': model_path,
                        'wait_for_model': True,
                    },
                ],
            ),
        ]
    )

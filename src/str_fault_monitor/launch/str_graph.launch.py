"""ROS 2 launch file of the STR graph, for robots with an apt-installed Jazzy (`ros2 launch`).

    ros2 launch str_fault_monitor str_graph.launch.py namespace:=/str_a \
        weights:=/path/weights.npz thresholds:=/path/thresholds.yaml backend:=firmata

It starts the same nodes with the same parameters file as the `bringup` executable
(which is what this repository's tests and demo use, since launch is not available as
wheels here).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    params = os.path.join(get_package_share_directory('str_fault_monitor'), 'config',
                          'graph.yaml')
    ns = LaunchConfiguration('namespace')
    sim_time = LaunchConfiguration('use_sim_time')
    common = [params, {'use_sim_time': sim_time}]
    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value=''),
        DeclareLaunchArgument('use_sim_time', default_value='false'),
        DeclareLaunchArgument('backend', default_value='sim'),
        DeclareLaunchArgument('weights'),
        DeclareLaunchArgument('thresholds'),
        Node(package='str_driver', executable='driver', namespace=ns,
             parameters=common + [{'backend': LaunchConfiguration('backend')}]),
        Node(package='str_dl_estimator', executable='estimator', namespace=ns,
             parameters=common + [{'weights': LaunchConfiguration('weights')}]),
        Node(package='str_fault_monitor', executable='monitor', namespace=ns,
             parameters=common + [{'thresholds': LaunchConfiguration('thresholds')}]),
    ])

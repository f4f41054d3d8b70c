<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>str_driver</name>
  <version>0.1.0</version>
  <description>Soft Trunk Robot driver: physical simulator with four faults, StandardFirmata stepper backend with a motion-capture tip, recording, replay and the dataset generator.</description>
  <maintainer email="str-team@example.com">STR fault monitor team</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>       <!-- rclpy.lifecycle: managed nodes -->
  <exec_depend>str_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- pip-only rosdep keys (rosdistro rosdep/python.yaml); on Ubuntu 24.04 (PEP 668) install
       them with pip into the workspace venv, see docs/install.md -->
  <exec_depend>python3-rosbags-pip</exec_depend>        <!-- rosbags: bag I/O (bagio) -->
  <exec_depend>mcap-ros2-support</exec_depend>          <!-- mcap: tolerant bag scan (bagio);
       no key for `mcap` itself: mcap-ros2-support requires it -->
  <exec_depend>python3-pyfirmata2-pip</exec_depend>     <!-- pyfirmata2: backend firmata -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-yaml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

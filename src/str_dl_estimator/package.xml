<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>str_dl_estimator</name>
  <version>0.1.0</version>
  <description>Deterministic learning (RBF lattice, Eqs. 3-5) of the trunk dynamics, the train command and the real-time estimator node (Eq. 6).</description>
  <maintainer email="str-team@example.com">STR fault monitor team</maintainer>
  <license>Apache-2.0</license>

  <build_depend>python3-dev</build_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>str_msgs</exec_depend>
  <exec_depend>str_driver</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>

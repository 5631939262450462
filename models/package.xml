<?xml version="1.0"?>
<package format="2">
  <name>teleop_vf_models</name>
  <version>0.1.0</version>
  <description>
    Robot, tool and scene models of teleop_vf (a primitive-geometry KUKA LBR iiwa 14 and a
    compliant-hydroelastic probe tool), referenced as package://teleop_vf_models/...
  </description>
  <maintainer email="maintainers@example.invalid">teleop_vf maintainers</maintainer>
  <license>Same as the teleop_vf repository</license>
</package>

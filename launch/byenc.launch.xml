<?xml version="1.0"?>
<!--
  The live BYE pipeline: mapper, encoder and association as separate processes.
  Usage: ros2 launch byenc_ros byenc.launch.xml model_dir:=/tmp/model [namespace:=robot1] [params_file:=my.yaml]
  With namespace:=robot1 every node and its relative topics move under /robot1 (e.g. /robot1/byenc/associations).
-->
<launch>
  <arg name="model_dir" description="trained scene model directory written by `trainer` (required)"/>
  <arg name="params_file" default="$(find-pkg-share byenc_ros)/config/byenc.yaml"
       description="parameters of the three nodes (sections /**/mapper, /**/encoder, /**/association)"/>
  <arg name="namespace" default="" description="namespace of all three nodes and their topics (empty: root)"/>

  <group>
    <push_ros_namespace namespace="$(var namespace)"/>
    <node pkg="byenc_ros" exec="mapper" name="mapper" output="screen">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
    </node>
    <node pkg="byenc_ros" exec="encoder" name="encoder" output="screen">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
    </node>
    <node pkg="byenc_ros" exec="association" name="association" output="screen">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
    </node>
  </group>
</launch>

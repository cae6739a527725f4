cmake_minimum_required(VERSION 3.10)
project(ltr2_ros)

# Messages and services are optional: they are generated only once msg/ or srv/ holds files.
file(GLOB ltr2_ros_MSGS CONFIGURE_DEPENDS RELATIVE ${CMAKE_CURRENT_SOURCE_DIR}/msg ${CMAKE_CURRENT_SOURCE_DIR}/msg/*.msg)
file(GLOB ltr2_ros_SRVS CONFIGURE_DEPENDS RELATIVE ${CMAKE_CURRENT_SOURCE_DIR}/srv ${CMAKE_CURRENT_SOURCE_DIR}/srv/*.srv)
set(MSG_DEPS std_msgs geometry_msgs sensor_msgs nav_msgs)

if(ltr2_ros_MSGS OR ltr2_ros_SRVS)
  find_package(catkin REQUIRED COMPONENTS message_generation ${MSG_DEPS})
else()
  find_package(catkin REQUIRED)
endif()

catkin_python_setup()

if(ltr2_ros_MSGS OR ltr2_ros_SRVS)
  if(ltr2_ros_MSGS)
    add_message_files(FILES ${ltr2_ros_MSGS})
  endif()
  if(ltr2_ros_SRVS)
    add_service_files(FILES ${ltr2_ros_SRVS})
  endif()
  generate_messages(DEPENDENCIES ${MSG_DEPS})
  catkin_package(CATKIN_DEPENDS message_runtime ${MSG_DEPS})
else()
  catkin_package()
endif()

# Every executable file under scripts/ is a node: catkin_install_python puts a relay
# in devel/lib/ltr2_ros/ whose shebang is PYTHON_EXECUTABLE (the venv's python, see
# scripts/setup.sh), so roslaunch/rosrun start nodes with the venv's packages.
file(GLOB ltr2_ros_SCRIPTS LIST_DIRECTORIES false CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/scripts/*)
list(FILTER ltr2_ros_SCRIPTS EXCLUDE REGEX "(\\.pyc|~|/__pycache__|/\\.[^/]*)$")
if(ltr2_ros_SCRIPTS)
  catkin_install_python(PROGRAMS ${ltr2_ros_SCRIPTS}
    DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
endif()

foreach(dir launch config)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${dir})
    install(DIRECTORY ${dir} DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
  endif()
endforeach()

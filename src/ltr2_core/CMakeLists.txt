cmake_minimum_required(VERSION 3.10)
project(ltr2_core)

find_package(catkin REQUIRED)

catkin_python_setup()

catkin_package()

# Every executable file under scripts/ is a node: catkin_install_python puts a relay
# in devel/lib/ltr2_core/ whose shebang is PYTHON_EXECUTABLE (the venv's python, see
# scripts/setup.sh), so roslaunch/rosrun start nodes with the venv's packages.
file(GLOB ltr2_core_SCRIPTS LIST_DIRECTORIES false CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/scripts/*)
list(FILTER ltr2_core_SCRIPTS EXCLUDE REGEX "(\\.pyc|~|/__pycache__|/\\.[^/]*)$")
if(ltr2_core_SCRIPTS)
  catkin_install_python(PROGRAMS ${ltr2_core_SCRIPTS}
    DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
endif()

foreach(dir launch config)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${dir})
    install(DIRECTORY ${dir} DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
  endif()
endforeach()

# Helpers shared by the interface packages in msg_schemas/.
#
# v2x_fix_wheel_python_includes(): the ROS 2 PyPI wheels carry the include paths of the
#   machine they were built on (/opt/python/cp3xx-cp3xx/include/python3.x and numpy's include
#   under it) in their exported CMake targets. Rewrite those to this interpreter's paths, or the
#   generated Python C extensions fail to compile. Harmless for a regular ROS install.
# v2x_provided_elsewhere(<pkg> <out_var>): sets <out_var> to the prefix of an installed <pkg>
#   that is not our own bundled copy (marker file share/<pkg>/v2x_ahd_vendored), so the bundled
#   upstream copies (vision_msgs, tf2_msgs) are only built where the environment lacks them.

function(v2x_fix_wheel_python_includes)
  find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module NumPy)
  get_directory_property(_targets IMPORTED_TARGETS)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs OR NOT _dirs MATCHES "/opt/python/")
      continue()
    endif()
    set(_fixed "")
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^/opt/python/.*numpy")
        list(APPEND _fixed ${Python3_NumPy_INCLUDE_DIRS})
      elseif(_dir MATCHES "^/opt/python/")
        list(APPEND _fixed ${Python3_INCLUDE_DIRS})
      else()
        list(APPEND _fixed "${_dir}")
      endif()
    endforeach()
    list(REMOVE_DUPLICATES _fixed)
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
  endforeach()
endfunction()

function(v2x_provided_elsewhere pkg out_var)
  set(_found "")
  get_filename_component(_own "${CMAKE_INSTALL_PREFIX}" REALPATH)
  string(REPLACE ":" ";" _prefixes "$ENV{AMENT_PREFIX_PATH}")
  foreach(_prefix IN LISTS _prefixes)
    if(NOT _prefix)
      continue()
    endif()
    get_filename_component(_real "${_prefix}" REALPATH)
    if(_real STREQUAL _own)
      continue()
    endif()
    if(EXISTS "${_prefix}/share/ament_index/resource_index/packages/${pkg}"
        AND NOT EXISTS "${_prefix}/share/${pkg}/v2x_ahd_vendored")
      set(_found "${_prefix}")
      break()
    endif()
  endforeach()
  set(${out_var} "${_found}" PARENT_SCOPE)
endfunction()

# Installs the marker that tells v2x_provided_elsewhere() and scripts/setup_env.sh that this
# copy of the package is the bundled one (safe to rebuild or replace).
function(v2x_install_vendored_marker)
  set(_marker "${CMAKE_CURRENT_BINARY_DIR}/v2x_ahd_vendored")
  file(WRITE "${_marker}"
    "${PROJECT_NAME} built by v2x_ahd_ros from msg_schemas/${PROJECT_NAME} (upstream .msg text)\n")
  install(FILES "${_marker}" DESTINATION "share/${PROJECT_NAME}")
endfunction()

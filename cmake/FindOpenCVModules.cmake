# Finds the OpenCV 4 modules the project uses (core, imgproc, imgcodecs, videoio, calib3d) from Debian's
# per-module -dev packages, which ship headers and libraries but no CMake config or pkg-config file
# (those come only with libopencv-dev, which pulls in VTK, MPI and every other module).
# Defines the imported target OpenCV::opencv.
find_path(OpenCVModules_INCLUDE_DIR opencv2/core.hpp PATH_SUFFIXES opencv4)
set(_cv_libs)
foreach(_m core imgproc imgcodecs videoio calib3d)
  find_library(OpenCVModules_${_m}_LIBRARY NAMES opencv_${_m})
  list(APPEND _cv_libs OpenCVModules_${_m}_LIBRARY)
endforeach()
include(FindPackageHandleStandardArgs)
find_package_handle_standard_args(OpenCVModules REQUIRED_VARS OpenCVModules_INCLUDE_DIR ${_cv_libs})
if(OpenCVModules_FOUND AND NOT TARGET OpenCV::opencv)
  add_library(OpenCV::opencv INTERFACE IMPORTED)
  set_target_properties(OpenCV::opencv PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${OpenCVModules_INCLUDE_DIR}")
  foreach(_lib ${_cv_libs})
    target_link_libraries(OpenCV::opencv INTERFACE "${${_lib}}")
  endforeach()
endif()

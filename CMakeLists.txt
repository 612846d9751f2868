cmake_minimum_required(VERSION 3.25)
project(roadcalib VERSION 0.1.0 LANGUAGES CXX)

# roadcalib: calibration of roadside sensors and pixel -> WGS84 location, as a gRPC service.
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
set(CMAKE_LIBRARY_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/lib)
set(CMAKE_ARCHIVE_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/lib)
option(ROADCALIB_CORE_ONLY "Build only core/ (algorithm work without gRPC)" OFF)
add_compile_options(-Wall -Wextra -Wno-unused-parameter)

# Debian 12 quirks: PCL's config pulls in VTK, whose config fails on a missing MPI target; the
# GeographicLib find module lives outside CMake's default module path.
set(CMAKE_DISABLE_FIND_PACKAGE_VTK ON)
list(APPEND CMAKE_MODULE_PATH /usr/share/cmake/geographiclib)

find_package(Threads REQUIRED)
find_package(absl REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs calib3d)
find_package(PCL REQUIRED COMPONENTS common io)
find_package(GeographicLib REQUIRED)
if(NOT ROADCALIB_CORE_ONLY)
  find_package(Protobuf REQUIRED)
  find_package(gRPC CONFIG REQUIRED)
endif()
find_package(yaml-cpp REQUIRED)
find_package(GTest REQUIRED)
find_package(OpenSSL REQUIRED)

enable_testing()

# roadcalib_add_test(NAME SOURCES... LIBS ...): a GoogleTest binary in build/bin, registered with
# ctest. Tests run from the source tree root so that they find tests/data and ../shared.
function(roadcalib_add_test name)
  cmake_parse_arguments(ARG "" "TIMEOUT" "SOURCES;LIBS;LABELS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest GTest::gtest_main)
  add_test(NAME ${name} COMMAND ${name} WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  if(NOT ARG_TIMEOUT)
    set(ARG_TIMEOUT 300)
  endif()
  set_tests_properties(${name} PROPERTIES TIMEOUT ${ARG_TIMEOUT}
    ENVIRONMENT "ROADCALIB_SOURCE_DIR=${PROJECT_SOURCE_DIR};ROADCALIB_BINARY_DIR=${CMAKE_BINARY_DIR}")
  if(ARG_LABELS)
    set_tests_properties(${name} PROPERTIES LABELS "${ARG_LABELS}")
  endif()
endfunction()

add_subdirectory(core)
if(NOT ROADCALIB_CORE_ONLY)
  add_subdirectory(proto)
  add_subdirectory(server)
  add_subdirectory(client)
  add_subdirectory(tests)
endif()

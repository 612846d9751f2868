# core/: algorithms on Eigen, OpenCV, PCL and GeographicLib. No gRPC or protobuf here.
# One library target per module; each module's test sits beside it.

add_library(rc_types INTERFACE)
target_include_directories(rc_types INTERFACE ${PROJECT_SOURCE_DIR})
target_link_libraries(rc_types INTERFACE Eigen3::Eigen absl::status absl::statusor absl::strings)

add_library(rc_json json.cc)
target_link_libraries(rc_json PUBLIC rc_types PRIVATE absl::str_format)

add_library(rc_image image.cc)
target_link_libraries(rc_image PUBLIC rc_types PRIVATE rc_camera ${OpenCV_LIBS})

add_library(rc_camera camera.cc)
target_link_libraries(rc_camera PUBLIC rc_types PRIVATE ${OpenCV_LIBS})

add_library(rc_intrinsics intrinsics.cc)
target_link_libraries(rc_intrinsics PUBLIC rc_types PRIVATE rc_camera rc_image ${OpenCV_LIBS})

add_library(rc_calib_io calib_io.cc)
target_link_libraries(rc_calib_io PUBLIC rc_types PRIVATE rc_camera ${OpenCV_LIBS})

add_library(rc_calib_formats calib_formats.cc)
target_link_libraries(rc_calib_formats PUBLIC rc_types
  PRIVATE rc_calib_io rc_image rc_camera ${OpenCV_LIBS} yaml-cpp)

add_library(rc_extrinsics extrinsics.cc)
target_link_libraries(rc_extrinsics PUBLIC rc_types PRIVATE rc_camera absl::str_format ${OpenCV_LIBS})

add_library(rc_geodesy geodesy.cc)
target_link_libraries(rc_geodesy PUBLIC rc_types PRIVATE ${GeographicLib_LIBRARIES})
target_include_directories(rc_geodesy PRIVATE ${GeographicLib_INCLUDE_DIRS})

add_library(rc_georeference georeference.cc)
target_link_libraries(rc_georeference PUBLIC rc_types rc_geodesy)

# PCL stays inside this one .cc (its headers are heavy).
add_library(rc_pointcloud_io pointcloud_io.cc)
target_link_libraries(rc_pointcloud_io PUBLIC rc_types PRIVATE ${PCL_LIBRARIES})
target_include_directories(rc_pointcloud_io SYSTEM PRIVATE ${PCL_INCLUDE_DIRS})
target_compile_definitions(rc_pointcloud_io PRIVATE ${PCL_DEFINITIONS})

add_library(rc_road road.cc)
target_link_libraries(rc_road PUBLIC rc_types)

add_library(rc_forest forest.cc)
target_link_libraries(rc_forest PUBLIC rc_types)

add_library(rc_mapper mapper.cc)
target_link_libraries(rc_mapper PUBLIC rc_types rc_road PRIVATE rc_camera rc_forest ${OpenCV_LIBS})

add_library(rc_pixel_table pixel_table.cc)
target_link_libraries(rc_pixel_table PUBLIC rc_mapper)

# The simulator computes its ground truth with OpenCV's model, GeographicLib and its own PCD writer,
# independently of the modules it is used to test.
add_library(rc_simulator simulator.cc)
target_link_libraries(rc_simulator PUBLIC rc_types
  PRIVATE absl::str_format ${OpenCV_LIBS} ${GeographicLib_LIBRARIES})
target_include_directories(rc_simulator PRIVATE ${GeographicLib_INCLUDE_DIRS})

add_library(rc_command_line command_line.cc)
target_link_libraries(rc_command_line PRIVATE absl::flags_parse absl::flags_usage
  absl::flags_usage_internal)
target_include_directories(rc_command_line PUBLIC ${PROJECT_SOURCE_DIR})

add_executable(roadcalib-sim simulator_main.cc)
target_link_libraries(roadcalib-sim PRIVATE rc_simulator rc_command_line absl::flags
  absl::flags_parse absl::flags_usage absl::str_format)

roadcalib_add_test(json_test SOURCES json_test.cc LIBS rc_json)
roadcalib_add_test(camera_test SOURCES camera_test.cc LIBS rc_camera ${OpenCV_LIBS})
roadcalib_add_test(intrinsics_test SOURCES intrinsics_test.cc LIBS rc_intrinsics rc_camera ${OpenCV_LIBS})
roadcalib_add_test(extrinsics_test SOURCES extrinsics_test.cc LIBS rc_extrinsics rc_camera ${OpenCV_LIBS})
roadcalib_add_test(geodesy_test SOURCES geodesy_test.cc LIBS rc_geodesy ${GeographicLib_LIBRARIES} yaml-cpp)
roadcalib_add_test(georeference_test SOURCES georeference_test.cc LIBS rc_georeference ${GeographicLib_LIBRARIES} yaml-cpp)
roadcalib_add_test(pointcloud_io_test SOURCES pointcloud_io_test.cc LIBS rc_pointcloud_io)
roadcalib_add_test(road_test SOURCES road_test.cc LIBS rc_road rc_pointcloud_io rc_simulator yaml-cpp)
roadcalib_add_test(pixel_table_test SOURCES pixel_table_test.cc LIBS rc_pixel_table rc_road
  rc_pointcloud_io rc_calib_io rc_simulator yaml-cpp)
roadcalib_add_test(forest_test SOURCES forest_test.cc LIBS rc_forest)
roadcalib_add_test(mapper_test SOURCES mapper_test.cc LIBS rc_mapper rc_camera rc_road)
roadcalib_add_test(real_data_test SOURCES real_data_test.cc LIBS rc_mapper rc_road rc_camera rc_pointcloud_io yaml-cpp)
roadcalib_add_test(simulator_test SOURCES simulator_test.cc LIBS rc_simulator rc_pointcloud_io
  ${OpenCV_LIBS} ${GeographicLib_LIBRARIES} yaml-cpp)
roadcalib_add_test(calib_io_test SOURCES calib_io_test.cc LIBS rc_calib_io)
roadcalib_add_test(image_test SOURCES image_test.cc LIBS rc_image ${OpenCV_LIBS})
roadcalib_add_test(calib_formats_test SOURCES calib_formats_test.cc LIBS rc_calib_formats
  ${OpenCV_LIBS} yaml-cpp)

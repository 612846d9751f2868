# client/: the C++ client library, the site-bundle reader, the `roadcalib` CLI and (under
# python/) the Python package whose stubs proto/ generates at build time.
add_library(rc_client client.cc)
target_link_libraries(rc_client PUBLIC rc_proto gRPC::grpc++ absl::status absl::statusor
  absl::strings absl::str_format)
target_include_directories(rc_client PUBLIC ${PROJECT_SOURCE_DIR})

add_library(rc_bundle bundle.cc csv.cc)
target_link_libraries(rc_bundle PUBLIC rc_proto absl::status absl::statusor absl::strings
  PRIVATE rc_calib_io rc_camera rc_extrinsics rc_georeference rc_intrinsics rc_pointcloud_io
  rc_convert
  yaml-cpp)
target_include_directories(rc_bundle PUBLIC ${PROJECT_SOURCE_DIR})

add_library(rc_report report.cc)
target_link_libraries(rc_report PUBLIC rc_proto rc_types PRIVATE rc_camera rc_convert
  absl::str_format ${OpenCV_LIBS})
target_include_directories(rc_report PUBLIC ${PROJECT_SOURCE_DIR})

add_library(rc_cli cli.cc batch.cc)
target_link_libraries(rc_cli PUBLIC rc_client rc_bundle rc_report rc_calib_formats PRIVATE rc_convert rc_pointcloud_io rc_geodesy rc_json absl::str_format
  OpenSSL::Crypto)

add_executable(roadcalib main.cc)
target_link_libraries(roadcalib PRIVATE rc_cli)

roadcalib_add_test(bundle_test SOURCES bundle_test.cc LIBS rc_bundle ${OpenCV_LIBS})
roadcalib_add_test(report_test SOURCES report_test.cc LIBS rc_report rc_convert ${OpenCV_LIBS})
roadcalib_add_test(batch_test SOURCES batch_test.cc LIBS rc_cli)
roadcalib_add_test(cli_test SOURCES cli_test.cc LIBS rc_cli)

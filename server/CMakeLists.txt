# server/: the gRPC service, the file-backed registry and the server binary.
add_library(rc_registry registry.cc)
target_include_directories(rc_registry PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(rc_registry PUBLIC rc_proto absl::status absl::statusor absl::strings
  absl::str_format absl::time PRIVATE OpenSSL::Crypto)

add_library(rc_server_log log.cc)
target_link_libraries(rc_server_log PUBLIC absl::strings absl::str_format absl::time PRIVATE rc_json)
target_include_directories(rc_server_log PUBLIC ${PROJECT_SOURCE_DIR})

add_library(rc_convert convert.cc)
target_link_libraries(rc_convert PUBLIC rc_proto rc_types rc_camera rc_road rc_mapper rc_georeference)

add_library(rc_auth auth.cc)
target_include_directories(rc_auth PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(rc_auth PUBLIC absl::status absl::statusor absl::strings rc_registry
  PRIVATE OpenSSL::Crypto)

add_library(rc_service service.cc)
target_link_libraries(rc_service PUBLIC rc_proto rc_registry rc_auth rc_convert rc_server_log
  rc_camera rc_image rc_intrinsics rc_extrinsics rc_georeference rc_pointcloud_io rc_road rc_pixel_table
  rc_mapper gRPC::grpc++ PRIVATE rc_json OpenSSL::Crypto)

add_executable(roadcalib-server main.cc)
target_link_libraries(roadcalib-server PRIVATE rc_service rc_command_line
  gRPC::grpc++_reflection OpenSSL::Crypto
  absl::flags absl::flags_parse absl::flags_reflection absl::flags_usage absl::synchronization)

roadcalib_add_test(registry_test SOURCES registry_test.cc LIBS rc_registry)
roadcalib_add_test(auth_test SOURCES auth_test.cc LIBS rc_auth)
roadcalib_add_test(service_test SOURCES service_test.cc LIBS rc_service ${OpenCV_LIBS})
roadcalib_add_test(log_test SOURCES log_test.cc LIBS rc_server_log rc_json)

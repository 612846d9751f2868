# tests/bench/: benchmarks (not run by ctest).
add_library(rc_bench_util bench_util.cc)
target_link_libraries(rc_bench_util PUBLIC rc_bundle rc_types rc_simulator rc_command_line
  PRIVATE rc_convert)
target_include_directories(rc_bench_util PUBLIC ${PROJECT_SOURCE_DIR})

add_executable(accuracy_bench accuracy_bench_main.cc)
target_link_libraries(accuracy_bench PRIVATE rc_bench_util rc_service rc_cli rc_client rc_bundle rc_simulator
  rc_geodesy absl::flags absl::flags_parse absl::flags_usage)

# Where the ray cast's error comes from (extrinsics vs surface), on simulated sites.
add_executable(error_budget error_budget_main.cc)
target_link_libraries(error_budget PRIVATE rc_bench_util rc_convert rc_bundle rc_simulator rc_extrinsics rc_mapper
  rc_road rc_camera rc_pointcloud_io absl::flags absl::flags_parse)

# Locating pixels, in process and over gRPC, against peers (tests/bench/perf.sh).
add_executable(perf_bench perf_bench_main.cc ../integration/server_process.cc)
target_link_libraries(perf_bench PRIVATE rc_bench_util rc_convert rc_bundle rc_cli rc_client rc_simulator
  rc_extrinsics rc_intrinsics rc_mapper rc_pixel_table rc_forest rc_road rc_pointcloud_io absl::flags
  absl::flags_parse)

# Bounded soak: mixed load on loopback, RSS samples, shutdown under load (tests/bench/soak.sh).
add_executable(soak_bench soak_bench_main.cc ../integration/server_process.cc)
target_link_libraries(soak_bench PRIVATE rc_bench_util rc_cli rc_client rc_bundle rc_simulator absl::flags
  absl::flags_parse)
# The pose's floor: the horizontal error the extrinsics alone cost, over many draws of the cones'
# noise, for the project's solver, paper mode's and a maximum-likelihood reference.
add_executable(pose_floor pose_floor_main.cc)
target_link_libraries(pose_floor PRIVATE rc_bench_util rc_convert rc_bundle rc_simulator rc_extrinsics
  rc_camera absl::flags absl::flags_parse)

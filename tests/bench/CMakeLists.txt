# tests/bench/: benchmarks (not run by ctest).
add_executable(accuracy_bench accuracy_main.cc)
target_link_libraries(accuracy_bench PRIVATE rc_service rc_cli rc_client rc_bundle rc_simulator
  rc_geodesy absl::flags absl::flags_parse absl::flags_usage)

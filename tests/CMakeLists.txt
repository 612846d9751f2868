# tests/: end-to-end tests that start the real server binary, and the Python client test.
roadcalib_add_test(e2e_test SOURCES integration/e2e_test.cc integration/server_process.cc
  LIBS rc_cli rc_client rc_bundle rc_simulator rc_geodesy rc_georeference rc_registry TIMEOUT 600)
add_dependencies(e2e_test roadcalib-server roadcalib roadcalib-sim)
roadcalib_add_test(security_test SOURCES integration/security_test.cc integration/server_process.cc
  LIBS rc_cli rc_client rc_simulator TIMEOUT 300)
add_dependencies(security_test roadcalib-server roadcalib)
roadcalib_add_test(crash_test SOURCES integration/crash_test.cc integration/server_process.cc
  LIBS rc_client rc_registry TIMEOUT 300)
add_dependencies(crash_test roadcalib-server)
roadcalib_add_test(server_flags_test SOURCES integration/server_flags_test.cc
  integration/server_process.cc TIMEOUT 120)
target_include_directories(server_flags_test PRIVATE ${PROJECT_SOURCE_DIR})
add_dependencies(server_flags_test roadcalib-server)

find_program(DEBIAN_PYTHON3 python3 PATHS /usr/bin NO_DEFAULT_PATH)
add_test(NAME python_client_test
  COMMAND ${DEBIAN_PYTHON3} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/integration/test_python_client.py
  WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties(python_client_test PROPERTIES TIMEOUT 600
  ENVIRONMENT "PYTHONPATH=${CMAKE_BINARY_DIR}/python;ROADCALIB_BINARY_DIR=${CMAKE_BINARY_DIR};ROADCALIB_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
add_test(NAME deploy_manifests_test COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/deploy/check_manifests.sh ${CMAKE_BINARY_DIR} WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
add_subdirectory(bench)

# Bounded randomised fuzzing of the file readers and the registry decoder.
roadcalib_add_test(readers_fuzz_test SOURCES fuzz/readers_fuzz_test.cc
  LIBS rc_bundle rc_calib_io rc_pointcloud_io rc_simulator rc_registry TIMEOUT 600)

# proto/: the API (roadcalib.v1) compiled to C++ (rc_proto) and Python stubs (build/python).
set(RC_PROTOS
  ${CMAKE_CURRENT_SOURCE_DIR}/roadcalib/v1/calibration.proto
  ${CMAKE_CURRENT_SOURCE_DIR}/roadcalib/v1/storage.proto)
set(RC_GRPC_PROTOS calibration health)
set(RC_PROTO_OUT ${CMAKE_BINARY_DIR}/generated)
file(MAKE_DIRECTORY ${RC_PROTO_OUT})
find_program(GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)
find_program(GRPC_PYTHON_PLUGIN grpc_python_plugin PATHS /usr/bin REQUIRED)

set(RC_PROTO_SRCS)
set(RC_PROTO_HDRS)
foreach(proto ${RC_PROTOS} ${CMAKE_CURRENT_SOURCE_DIR}/grpc/health/v1/health.proto)
  get_filename_component(name ${proto} NAME_WE)
  get_filename_component(dir ${proto} DIRECTORY)
  file(RELATIVE_PATH rel_dir ${CMAKE_CURRENT_SOURCE_DIR} ${dir})
  set(base ${RC_PROTO_OUT}/${rel_dir}/${name})
  list(APPEND RC_PROTO_SRCS ${base}.pb.cc)
  list(APPEND RC_PROTO_HDRS ${base}.pb.h)
  set(outputs ${base}.pb.cc ${base}.pb.h)
  set(grpc_args)
  if(name IN_LIST RC_GRPC_PROTOS)
    list(APPEND RC_PROTO_SRCS ${base}.grpc.pb.cc)
    list(APPEND outputs ${base}.grpc.pb.cc ${base}.grpc.pb.h)
    set(grpc_args --grpc_out=${RC_PROTO_OUT} --plugin=protoc-gen-grpc=${GRPC_CPP_PLUGIN})
  endif()
  add_custom_command(
    OUTPUT ${outputs}
    COMMAND protobuf::protoc --proto_path=${CMAKE_CURRENT_SOURCE_DIR} --cpp_out=${RC_PROTO_OUT}
            ${grpc_args} ${proto}
    DEPENDS ${proto} protobuf::protoc
    COMMENT "protoc ${name}.proto (C++)")
endforeach()

add_library(rc_proto ${RC_PROTO_SRCS})
target_include_directories(rc_proto SYSTEM PUBLIC ${RC_PROTO_OUT})
target_link_libraries(rc_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
target_include_directories(rc_proto PUBLIC ${PROJECT_SOURCE_DIR})
target_compile_options(rc_proto PRIVATE -w)

# Python package: the hand-written wrapper from client/python plus stubs generated here.
set(RC_PY_OUT ${CMAKE_BINARY_DIR}/python)
set(RC_PY_STAMP ${RC_PY_OUT}/.stamp)
file(GLOB RC_PY_SOURCES ${PROJECT_SOURCE_DIR}/client/python/roadcalib/*.py)
add_custom_command(
  OUTPUT ${RC_PY_STAMP}
  COMMAND ${CMAKE_COMMAND} -E make_directory ${RC_PY_OUT}/roadcalib/v1
  COMMAND ${CMAKE_COMMAND} -E copy ${RC_PY_SOURCES} ${RC_PY_OUT}/roadcalib/
  COMMAND ${CMAKE_COMMAND} -E touch ${RC_PY_OUT}/roadcalib/v1/__init__.py
  COMMAND protobuf::protoc --proto_path=${CMAKE_CURRENT_SOURCE_DIR} --python_out=${RC_PY_OUT}
          --grpc_out=${RC_PY_OUT} --plugin=protoc-gen-grpc=${GRPC_PYTHON_PLUGIN} ${RC_PROTOS}
  COMMAND ${CMAKE_COMMAND} -E touch ${RC_PY_STAMP}
  DEPENDS ${RC_PROTOS} ${RC_PY_SOURCES}
  COMMENT "protoc (Python stubs) -> ${RC_PY_OUT}")
add_custom_target(rc_python ALL DEPENDS ${RC_PY_STAMP})

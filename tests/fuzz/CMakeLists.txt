# libFuzzer targets for what reaches the server from outside: NIfTI and NRRD headers (and small
# volumes), FSL gradient tables, the client messages, scene merge patches, and the WebSocket
# server's whole message handling. Configured only with -DTENSORCAST_FUZZ=ON and Clang; run by
# tests/fuzz/run.sh (which deploy/test.sh calls). docs/fuzzing.md: how to run them, the results.
set(fuzz_compile -fsanitize=fuzzer-no-link,address,undefined -fno-omit-frame-pointer
                 -fno-sanitize-recover=all)
set(fuzz_link -fsanitize=fuzzer,address,undefined)

# The subset of tensorcast_core the volume targets reach, instrumented for coverage and the
# sanitizers.
set(server "${PROJECT_SOURCE_DIR}/server")
add_library(tensorcast_fuzz_core STATIC
    ${server}/volume/dti_fit.cpp
    ${server}/core/log.cpp
    ${server}/volume/nifti_io.cpp
    ${server}/volume/nrrd_io.cpp
    ${server}/volume/volume.cpp
    ${server}/volume/volume_file.cpp
    ${server}/volume/volume_loader.cpp)
target_include_directories(tensorcast_fuzz_core PUBLIC "${PROJECT_SOURCE_DIR}/server")
target_compile_options(tensorcast_fuzz_core PUBLIC ${fuzz_compile})
target_link_libraries(tensorcast_fuzz_core
    PUBLIC tensorcast_warnings glm::glm Threads::Threads
    PRIVATE tensorcast_nifti tensorcast_teem)

foreach(target fuzz_nifti_header fuzz_nrrd_header fuzz_gradients)
    add_executable(${target} ${target}.cpp)
    target_link_libraries(${target} PRIVATE tensorcast_fuzz_core ZLIB::ZLIB)
    target_link_options(${target} PRIVATE ${fuzz_link})
endforeach()

# The protocol library (messages, scene documents, frames), instrumented.
set(proto "${PROJECT_SOURCE_DIR}/protocol")
add_library(tensorcast_fuzz_protocol STATIC
    ${proto}/src/frame.cpp
    ${proto}/src/messages.cpp
    ${proto}/src/server_messages.cpp
    ${proto}/src/scene.cpp)
target_include_directories(tensorcast_fuzz_protocol PUBLIC "${proto}/include")
target_compile_options(tensorcast_fuzz_protocol PUBLIC ${fuzz_compile})
target_link_libraries(tensorcast_fuzz_protocol
    PUBLIC tensorcast_warnings nlohmann_json::nlohmann_json glm::glm)

foreach(target fuzz_messages fuzz_scene_patch)
    add_executable(${target} ${target}.cpp)
    target_link_libraries(${target} PRIVATE tensorcast_fuzz_protocol)
    target_link_options(${target} PRIVATE ${fuzz_link})
endforeach()

# fuzz_server_session: the WebSocket server (tensorcast_net), the render service with the CPU
# reference backend, the rest of tensorcast_core it needs (no GL, no shaders), the transport and
# the client's WebSocket client, all instrumented. The same sources and libraries as
# server/CMakeLists.txt's tensorcast_core, tensorcast_render and tensorcast_net, built here
# because a fuzz build configures only this folder.
find_package(OpenSSL REQUIRED)
find_package(SQLite3 REQUIRED)
pkg_check_modules(TurboJPEG REQUIRED IMPORTED_TARGET libturbojpeg)
pkg_check_modules(LibDeflate REQUIRED IMPORTED_TARGET libdeflate)
find_package(PNG REQUIRED)
set(net "${server}/net")
set(render "${server}/render")
add_library(tensorcast_fuzz_server STATIC
    ${server}/raycast/camera.cpp
    ${server}/raycast/cpu_raycast.cpp
    ${server}/data/catalog.cpp
    ${server}/data/datasets.cpp
    ${server}/core/work_queue.cpp
    ${server}/codec/encoder.cpp
    ${server}/codec/jpeg_turbo.cpp
    ${server}/raycast/occupancy.cpp
    ${server}/volume/phantom.cpp
    ${server}/codec/png_writer.cpp
    ${net}/auth.cpp
    ${net}/bookmarks.cpp
    ${net}/floor.cpp
    ${net}/frame_cost.cpp
    ${net}/frame_spec.cpp
    ${net}/http_front.cpp
    ${net}/http_session.cpp
    ${net}/metrics.cpp
    ${net}/outbox.cpp
    ${net}/rate_limit.cpp
    ${net}/review.cpp
    ${net}/review_binding.cpp
    ${net}/server.cpp
    ${net}/session.cpp
    ${net}/stream_controller.cpp
    ${net}/ws_transport.cpp
    ${render}/cpu_backend.cpp
    ${render}/render_service.cpp
    ${proto}/src/any_stream.cpp
    "${PROJECT_SOURCE_DIR}/client_cli/ws_client.cpp")
target_include_directories(tensorcast_fuzz_server
    PUBLIC "${PROJECT_SOURCE_DIR}/server" "${PROJECT_SOURCE_DIR}/client_cli"
           "${PROJECT_SOURCE_DIR}/tests/protocol")
target_link_libraries(tensorcast_fuzz_server
    PUBLIC tensorcast_fuzz_core tensorcast_fuzz_protocol Boost::headers OpenSSL::SSL
           OpenSSL::Crypto SQLite::SQLite3
    PRIVATE PkgConfig::TurboJPEG PkgConfig::LibDeflate PNG::PNG ZLIB::ZLIB tensorcast_nifti
            tensorcast_teem)

add_executable(fuzz_server_session fuzz_server_session.cpp)
target_link_libraries(fuzz_server_session PRIVATE tensorcast_fuzz_server)
target_link_options(fuzz_server_session PRIVATE ${fuzz_link})

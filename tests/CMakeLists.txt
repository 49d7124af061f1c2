find_package(GTest REQUIRED)
include(GoogleTest)

# tc_register_gtest(TARGET LABELS): ctest runs a GoogleTest binary's test cases, each in its own
# process (TENSORCAST_TEST_PER_CASE, the default), or the whole binary as one test. Starting a
# test process costs about 0.4 s (the ~270 shared libraries OpenImageIO brings, and their static
# initialisers; more under ASan), so deploy/test.sh runs whole binaries: ~40 s instead of ~140 s
# for the tests under the sanitizers. A binary's output still names every case.
set(TC_GTEST_ENVIRONMENT
    "ASAN_OPTIONS=detect_leaks=1:strict_string_checks=1;UBSAN_OPTIONS=print_stacktrace=1")
function(tc_register_gtest name labels)
    if(TENSORCAST_TEST_PER_CASE)
        gtest_discover_tests(${name}
            PROPERTIES LABELS "${labels}" TIMEOUT 120 ENVIRONMENT "${TC_GTEST_ENVIRONMENT}"
            DISCOVERY_TIMEOUT 60)
    else()
        add_test(NAME ${name} COMMAND ${name})
        set_tests_properties(${name} PROPERTIES LABELS "${labels}" TIMEOUT 600
                                                ENVIRONMENT "${TC_GTEST_ENVIRONMENT}")
    endif()
endfunction()

# tc_add_test(NAME LABEL SOURCES... LIBS ...)
function(tc_add_test name label)
    cmake_parse_arguments(T "" "" "SOURCES;LIBS" ${ARGN})
    add_executable(${name} ${T_SOURCES})
    target_link_libraries(${name} PRIVATE ${T_LIBS} GTest::gtest GTest::gmock GTest::gtest_main)
    target_include_directories(${name} PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}")
    target_compile_definitions(${name} PRIVATE
        TENSORCAST_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
        TENSORCAST_SHARED_DATA_DIR="${PROJECT_SOURCE_DIR}/../shared/data")
    tc_register_gtest(${name} ${label})
endfunction()

# The tests that need no GL context: unit, numerics, protocol (loopback, CPU reference backend),
# the schemas. deploy/test.sh builds them only in its ASan + UBSan build and runs them there
# (TENSORCAST_GL_FREE_TESTS=OFF in its optimized build, which has the GL and end-to-end tests).
if(TENSORCAST_GL_FREE_TESTS)
    # Unit tests: no GL context, no network. Built and run under ASan+UBSan too.
    tc_add_test(unit_tests unit
        SOURCES
            unit/camera_test.cpp
            unit/cpu_raycast_test.cpp
            unit/datasets_test.cpp
            unit/dti_fit_test.cpp
            unit/encoder_test.cpp
            unit/frame_test.cpp
            unit/nifti_io_test.cpp
            unit/nrrd_io_test.cpp
            unit/occupancy_test.cpp
            unit/gl_objects_test.cpp
            unit/log_test.cpp
            unit/phantom_test.cpp
            unit/protocol_test.cpp
            unit/shader_source_test.cpp
            unit/tensor_math_test.cpp
            unit/volume_loader_test.cpp
            unit/work_queue_test.cpp
        LIBS tensorcast_core OpenGL::OpenGL)

    # Unit tests of the server's network-side modules (tokens and roles, metrics, rate limits, floor
    # control, the bookmark store on SQLite): no GL context, no network. Built and run under ASan+UBSan too.
    tc_add_test(net_unit_tests unit
        SOURCES
            net/auth_test.cpp
            net/bookmarks_test.cpp
            net/floor_test.cpp
            net/frame_spec_test.cpp
            net/http_front_test.cpp
            net/ladder_test.cpp
            net/metrics_test.cpp
            net/outbox_test.cpp
            net/rate_limit_test.cpp
        LIBS tensorcast_net)

    # The client's SpaceMouse support: report parsing, motion mapping, rate limiting and the
    # SpaceMouse class over a scripted HID source; no device needed. Built and run under ASan+UBSan
    # too.
    tc_add_test(spacemouse_tests unit
        SOURCES unit/spacemouse_test.cpp
        LIBS tensorcast_spacemouse)

    # Unit tests of the client's pure parts (script format and checks, statistics, frame files,
    # drive's controls): no network. Built and run under ASan+UBSan too.
    tc_add_test(client_unit_tests unit
        SOURCES
            unit/client_drive_test.cpp
            unit/client_output_test.cpp
            unit/client_script_test.cpp
            unit/client_session_test.cpp
            unit/client_stats_test.cpp
            # The OpenImageIO module's code linked in (frame_output.cpp then uses it without
            # dlopen): LeakSanitizer's exit check crashes ("Tracer caught signal 11") in a process
            # that dlopened OpenImageIO. The client binary's dlopen path is tested end to end.
            "${PROJECT_SOURCE_DIR}/client_cli/oiio_module.cpp"
        LIBS tensorcast_cli_core PkgConfig::OpenImageIO)

    # deploy/make-dev-cert.sh: writes a development certificate into a temporary folder and checks
    # it with openssl.
    add_test(NAME make_dev_cert
             COMMAND bash "${CMAKE_CURRENT_SOURCE_DIR}/deploy/make_dev_cert_test.sh"
                     "${PROJECT_SOURCE_DIR}/deploy/make-dev-cert.sh")
    set_tests_properties(make_dev_cert PROPERTIES LABELS unit TIMEOUT 60)

    # Tensor numerics at the extremes (CPU float and double; the GPU probe joins later).
    tc_add_test(numerics_tests numerics
        SOURCES numerics/solver_test.cpp
        LIBS tensorcast_core)
    # Protocol tests: the real WebSocket server over loopback with the CPU reference backend.
    tc_add_test(protocol_tests protocol
        SOURCES protocol/server_protocol_test.cpp protocol/stream_protocol_test.cpp
            protocol/session_protocol_test.cpp protocol/tls_protocol_test.cpp
            protocol/hardening_protocol_test.cpp protocol/fairness_protocol_test.cpp
            protocol/robustness_protocol_test.cpp
        LIBS tensorcast_net tensorcast_client)
    # The published JSON Schemas (protocol/*.schema.json) against the C++ validators: scene_check
    # runs documents through scene_from_json and parse_client_message, schema_test.py through the
    # schemas (Debian's python3 with python3-jsonschema; skipped when jsonschema is missing).
    add_executable(scene_check protocol/scene_check.cpp)
    target_link_libraries(scene_check PRIVATE tensorcast_protocol)
    find_program(TC_SCHEMA_PYTHON NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
    if(TC_SCHEMA_PYTHON)
        add_test(NAME schema_agreement
                 COMMAND ${TC_SCHEMA_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/protocol/schema_test.py
                         --scene-check $<TARGET_FILE:scene_check>
                         --protocol-dir ${PROJECT_SOURCE_DIR}/protocol)
        set_tests_properties(schema_agreement PROPERTIES LABELS protocol TIMEOUT 120
                                                         SKIP_RETURN_CODE 77)
    else()
        message(STATUS "schema_agreement: no /usr/bin/python3, the test is not registered")
    endif()
endif()

if(TENSORCAST_BUILD_BENCHMARKS)
    find_package(benchmark REQUIRED)
    add_executable(numerics_bench bench/numerics_bench.cpp)
    target_link_libraries(numerics_bench PRIVATE tensorcast_core benchmark::benchmark)
    add_test(NAME numerics_bench_smoke COMMAND numerics_bench --benchmark_min_time=0.01)
    set_tests_properties(numerics_bench_smoke PROPERTIES LABELS bench TIMEOUT 120)
endif()

if(NOT TENSORCAST_SANITIZE)
    # GL tests on the headless EGL context (llvmpipe in CI).
    tc_add_test(gl_tests gl
        SOURCES gl/gl_render_test.cpp gl/gl_features_test.cpp gl/gl_readback_test.cpp
            gl/gl_tiles_test.cpp
            gl/gl_program_cache_test.cpp
        LIBS tensorcast_gl)

    # The GLSL tensor math on the GPU through the probe: both a GL and a numerics test.
    add_executable(gpu_numerics_tests gl/gpu_numerics_test.cpp)
    target_link_libraries(gpu_numerics_tests PRIVATE tensorcast_gl GTest::gtest GTest::gtest_main)
    target_include_directories(gpu_numerics_tests PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}")
    tc_register_gtest(gpu_numerics_tests "gl;numerics")

    # End to end: the real binaries on a free loopback port.
    tc_add_test(e2e_tests e2e
        SOURCES e2e/e2e_test.cpp e2e/session_e2e_test.cpp e2e/robustness_e2e_test.cpp
        LIBS tensorcast_client tensorcast_core)
    target_compile_definitions(e2e_tests PRIVATE
        TENSORCAST_SERVER_BIN="$<TARGET_FILE:tensorcast-server>"
        TENSORCAST_CLIENT_BIN="$<TARGET_FILE:tensorcast>")
    add_dependencies(e2e_tests tensorcast-server tensorcast)

    # The client's subcommands against the real server: script, drive (saving, and a window
    # under Xvfb when it is installed), bench, datasets, TLS and tokens, every --help.
    tc_add_test(client_e2e_tests e2e
        SOURCES e2e/client_test.cpp e2e/client_session_test.cpp
        LIBS tensorcast_client tensorcast_cli_core)
    target_compile_definitions(client_e2e_tests PRIVATE
        TENSORCAST_SERVER_BIN="$<TARGET_FILE:tensorcast-server>"
        TENSORCAST_CLIENT_BIN="$<TARGET_FILE:tensorcast>")
    add_dependencies(client_e2e_tests tensorcast-server tensorcast)
    if(NOT TENSORCAST_TEST_PER_CASE)
        # The longest whole binaries first, so that ctest -j overlaps them with the rest.
        set_tests_properties(client_e2e_tests PROPERTIES COST 40)
        set_tests_properties(e2e_tests PROPERTIES COST 20)
    endif()

    # The Python example client (protocol/examples/tensorcast_client.py) against the real server:
    # wss:// with a dev certificate and a token, then ws:// --open. Skips without websockets.
    add_test(NAME python_example_client
             COMMAND bash "${CMAKE_CURRENT_SOURCE_DIR}/examples/python_client_test.sh"
                     "$<TARGET_FILE:tensorcast-server>"
                     "${PROJECT_SOURCE_DIR}/protocol/examples/tensorcast_client.py"
                     "${PROJECT_SOURCE_DIR}/deploy/make-dev-cert.sh")
    set_tests_properties(python_example_client PROPERTIES LABELS e2e TIMEOUT 120
                         SKIP_RETURN_CODE 77)

    if(TENSORCAST_BUILD_BENCHMARKS)
        find_package(benchmark REQUIRED)
        add_executable(render_bench bench/render_bench.cpp)
        target_link_libraries(render_bench PRIVATE tensorcast_gl benchmark::benchmark)
        target_compile_definitions(render_bench PRIVATE
            TENSORCAST_SHARED_DATA_DIR="${PROJECT_SOURCE_DIR}/../shared/data")
        # A smoke run keeps the benchmark working; real figures come from running it by hand.
        add_test(NAME bench_smoke COMMAND render_bench --benchmark_min_time=0.01
                 --benchmark_filter=BM_Render/512)
        set_tests_properties(bench_smoke PROPERTIES LABELS bench TIMEOUT 120)

        # Speed against accuracy (presets, knob sweep, feature costs, scaling) against the CPU
        # reference; the full run writes tests/bench/results (see docs/performance.md).
        add_executable(quality_bench bench/quality_bench.cpp)
        target_link_libraries(quality_bench PRIVATE tensorcast_gl)
        target_compile_definitions(quality_bench PRIVATE
            TENSORCAST_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
            TENSORCAST_SHARED_DATA_DIR="${PROJECT_SOURCE_DIR}/../shared/data")
        add_test(NAME quality_bench_smoke
                 COMMAND quality_bench --smoke --out "${CMAKE_CURRENT_BINARY_DIR}/quality_bench_smoke")
        set_tests_properties(quality_bench_smoke PROPERTIES LABELS bench TIMEOUT 300)

        # The frame encoders on rendered frames: TurboJPEG against OpenImageIO, encode_image
        # against tjCompress2, the PNG candidates (tests/bench/results/encode.txt).
        find_package(PNG REQUIRED)
        add_executable(encode_bench bench/encode_bench.cpp)
        target_link_libraries(encode_bench PRIVATE tensorcast_gl benchmark::benchmark PNG::PNG
                                                   PkgConfig::TurboJPEG PkgConfig::OpenImageIO)
        target_compile_definitions(encode_bench PRIVATE
            TENSORCAST_SHARED_DATA_DIR="${PROJECT_SOURCE_DIR}/../shared/data")
        add_test(NAME encode_bench_smoke COMMAND encode_bench --benchmark_min_time=0.01
                 --frames=phantom_512x512 --rounds=1)
        set_tests_properties(encode_bench_smoke PROPERTIES LABELS bench TIMEOUT 120)

        # Motion-to-photon latency of protocol v1 over loopback: the real server in-process and
        # an asynchronous client (tests/bench/results/latency.txt). The smoke run (~3 s) checks
        # only that it works and frames arrive.
        add_executable(latency_bench bench/latency_bench.cpp)
        target_link_libraries(latency_bench PRIVATE tensorcast_gl tensorcast_net PkgConfig::TurboJPEG)
        target_compile_definitions(latency_bench PRIVATE
            TENSORCAST_SHARED_DATA_DIR="${PROJECT_SOURCE_DIR}/../shared/data")
        add_test(NAME latency_bench_smoke COMMAND latency_bench --smoke)
        set_tests_properties(latency_bench_smoke PROPERTIES LABELS bench TIMEOUT 120)

        # Review sessions over loopback: one driver and 1, 5, 20, 50 followers, each also with a
        # stalled follower (tests/bench/results/session.txt). The smoke run (N 1 and 5, ~15 s)
        # checks that frames arrive, without errors, and that the stalled one is closed.
        add_executable(session_bench bench/session_bench.cpp)
        target_link_libraries(session_bench PRIVATE tensorcast_gl tensorcast_net)
        add_test(NAME session_bench_smoke COMMAND session_bench --smoke)
        set_tests_properties(session_bench_smoke PROPERTIES LABELS bench TIMEOUT 120)

        # One client must not take the others' share: a probe client's frame time alone and
        # under a heavy tiled (and untiled) frame, a crowd of renders, and 255 unauthenticated
        # connections (tests/bench/results/fairness.txt). The smoke run checks that it works.
        add_executable(fairness_bench bench/fairness_bench.cpp)
        target_link_libraries(fairness_bench PRIVATE tensorcast_gl tensorcast_net tensorcast_client)
        add_test(NAME fairness_bench_smoke COMMAND fairness_bench --smoke)
        set_tests_properties(fairness_bench_smoke PROPERTIES LABELS bench TIMEOUT 300)

        # Soak: many clients streaming, rendering, joining sessions, sending garbage, stalling
        # and vanishing against the real server binary, its RSS, fds and threads sampled
        # (tests/bench/results/soak.txt). The smoke run (25 s) fails only if the server dies,
        # stops answering or does not exit 0 on SIGTERM.
        add_executable(soak_bench bench/soak_bench.cpp)
        target_link_libraries(soak_bench PRIVATE tensorcast_client tensorcast_protocol)
        target_compile_definitions(soak_bench PRIVATE
            TENSORCAST_SERVER_BIN="$<TARGET_FILE:tensorcast-server>")
        add_dependencies(soak_bench tensorcast-server)
        add_test(NAME soak_bench_smoke COMMAND soak_bench --smoke)
        set_tests_properties(soak_bench_smoke PROPERTIES LABELS bench TIMEOUT 300)
    endif()
endif()

# Precompiled headers (-DTENSORCAST_PCH=ON; deploy/test.sh turns them on for its builds).
#
# Two headers of third-party and standard headers, each compiled once per build folder by a
# small host target and reused (REUSE_FROM) by every C++ target of the project:
#   tc_pch_lib   JSON, fmt, GLM and common standard headers: libraries, tools, benchmarks
#   tc_pch_test  the same plus GoogleTest and GoogleMock: every target that links GTest
# GCC uses a precompiled header only where the macros it depends on are defined the same way
# (FMT_SHARED, the GLM_* switches, GTEST_HAS_PTHREAD), which is why there are two (and why a
# target whose flags define other such macros, like SDL2's _REENTRANT, gets its own); CMake passes
# -Winvalid-pch, so with -Werror a header that no longer fits its users fails the build rather
# than silently costing time. Project headers stay out of them (they change too often), and so
# do the GL headers (server/gl/gl.hpp defines GL_GLEXT_PROTOTYPES before including them) and the
# Boost headers (only a few sources include Beast/Asio).
# tc_enable_precompiled_headers() must run after every target has been defined.

set(TC_PCH_LIB_HEADERS
    <algorithm> <array> <chrono> <cmath> <cstdint> <cstdio> <cstdlib> <cstring> <expected>
    <filesystem> <fstream> <functional> <limits> <map> <memory> <mutex> <optional> <span>
    <sstream> <string> <string_view> <thread> <utility> <vector>
    <fmt/format.h> <nlohmann/json.hpp>
    <glm/geometric.hpp> <glm/mat3x3.hpp> <glm/mat4x4.hpp> <glm/matrix.hpp> <glm/vec3.hpp>
    <glm/gtc/quaternion.hpp>)
set(TC_PCH_TEST_HEADERS ${TC_PCH_LIB_HEADERS} <gtest/gtest.h> <gmock/gmock.h>)

# Targets that would only pay for loading a header they do not need.
set(TC_PCH_SKIP tensorcast_shaders)

function(_tc_collect_targets dir out)
    get_property(targets DIRECTORY "${dir}" PROPERTY BUILDSYSTEM_TARGETS)
    get_property(subdirs DIRECTORY "${dir}" PROPERTY SUBDIRECTORIES)
    foreach(sub IN LISTS subdirs)
        _tc_collect_targets("${sub}" more)
        list(APPEND targets ${more})
    endforeach()
    set(${out} ${targets} PARENT_SCOPE)
endfunction()

function(tc_enable_precompiled_headers)
    set(host_source "${PROJECT_SOURCE_DIR}/cmake/pch_host.cpp")
    add_library(tc_pch_lib OBJECT EXCLUDE_FROM_ALL "${host_source}")
    target_link_libraries(tc_pch_lib PRIVATE tensorcast_warnings nlohmann_json::nlohmann_json glm::glm)
    target_precompile_headers(tc_pch_lib PRIVATE ${TC_PCH_LIB_HEADERS})
    if(TENSORCAST_BUILD_TESTS)
        find_package(GTest REQUIRED)  # (tests/ found it too, but imported targets are per folder)
        add_library(tc_pch_test OBJECT EXCLUDE_FROM_ALL "${host_source}")
        target_link_libraries(tc_pch_test PRIVATE tensorcast_warnings nlohmann_json::nlohmann_json
                                                  glm::glm GTest::gtest GTest::gmock)
        target_precompile_headers(tc_pch_test PRIVATE ${TC_PCH_TEST_HEADERS})
    endif()

    _tc_collect_targets("${PROJECT_SOURCE_DIR}" targets)
    foreach(t IN LISTS targets)
        get_target_property(type ${t} TYPE)
        if(NOT type MATCHES "^(EXECUTABLE|STATIC_LIBRARY|SHARED_LIBRARY|OBJECT_LIBRARY)$"
           OR t MATCHES "^tc_pch_" OR t IN_LIST TC_PCH_SKIP)
            continue()
        endif()
        get_target_property(own ${t} PRECOMPILE_HEADERS)
        get_target_property(reuse ${t} PRECOMPILE_HEADERS_REUSE_FROM)
        if(own OR reuse)
            continue()  # a target that chose its own
        endif()
        get_target_property(libs ${t} LINK_LIBRARIES)
        if(libs MATCHES "PkgConfig::SDL2")
            # SDL2's flags define _REENTRANT, which the shared headers' users do not: its own.
            target_precompile_headers(${t} PRIVATE ${TC_PCH_LIB_HEADERS})
        elseif(libs MATCHES "GTest::")
            target_precompile_headers(${t} REUSE_FROM tc_pch_test)
        else()
            target_precompile_headers(${t} REUSE_FROM tc_pch_lib)
        endif()
    endforeach()
endfunction()

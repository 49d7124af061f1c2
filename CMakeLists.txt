cmake_minimum_required(VERSION 3.25)
project(tensorcast VERSION 0.1.0 LANGUAGES CXX)

# C++23 for std::expected (libstdc++ 12 provides it).
set(CMAKE_CXX_STANDARD 23)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

option(TENSORCAST_WERROR "Treat compiler warnings as errors (CI turns this on)" OFF)
option(TENSORCAST_SANITIZE
       "Build with AddressSanitizer + UndefinedBehaviorSanitizer; only the targets that need no GL context"
       OFF)
option(TENSORCAST_BUILD_TESTS "Build the test suite" ON)
option(TENSORCAST_BUILD_BENCHMARKS "Build the benchmarks" ON)
option(TENSORCAST_TEST_PER_CASE
       "ctest runs each GoogleTest case in its own process (off: each test binary as one test, as CI does)"
       ON)
option(TENSORCAST_GL_FREE_TESTS
       "Build the tests that need no GL context (unit, numerics, protocol); CI builds them only under the sanitizers"
       ON)
option(TENSORCAST_PCH "Precompiled headers for the common third-party headers (cmake/precompiled_headers.cmake)"
       OFF)
option(TENSORCAST_FUZZ
       "Build only the libFuzzer targets (tests/fuzz; needs Clang: CXX=clang++-19 CC=clang-19)" OFF)
if(TENSORCAST_FUZZ AND NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "TENSORCAST_FUZZ needs Clang (libFuzzer): configure a fresh build folder "
                        "with CXX=clang++-19 CC=clang-19")
endif()

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
    set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()

add_compile_options(-Wall -Wextra -Wpedantic -Wshadow -Wnon-virtual-dtor)
if(TENSORCAST_WERROR)
    add_compile_options(-Werror)
endif()
if(TENSORCAST_SANITIZE)
    add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all)
    add_link_options(-fsanitize=address,undefined)
endif()

find_package(Threads REQUIRED)
find_package(Boost 1.74 REQUIRED COMPONENTS program_options)
find_package(nlohmann_json 3.10 REQUIRED)
find_package(glm REQUIRED)
# fmt: libstdc++ 12 has no <format>.
find_package(fmt 9 REQUIRED)
# OpenImageIO through pkg-config: Debian's CMake package config also demands the command-line
# tools and the Python Imath bindings, which the project does not use.
find_package(PkgConfig REQUIRED)
pkg_check_modules(OpenImageIO REQUIRED IMPORTED_TARGET OpenImageIO)
# nifticlib: found directly (Debian's CMake package file for it also demands the nifti-bin
# command-line tools).
find_path(NIFTI_INCLUDE_DIR nifti2_io.h PATH_SUFFIXES nifti REQUIRED)
find_library(NIFTI2_LIBRARY nifti2 REQUIRED)
find_library(ZNZ_LIBRARY znz REQUIRED)  # nifticlib's (gzip) file layer, read directly
add_library(tensorcast_nifti INTERFACE)
target_include_directories(tensorcast_nifti SYSTEM INTERFACE "${NIFTI_INCLUDE_DIR}")
target_link_libraries(tensorcast_nifti INTERFACE "${NIFTI2_LIBRARY}" "${ZNZ_LIBRARY}")
# Teem (NRRD volumes): found directly too (Debian's TeemConfig.cmake is not usable as is).
# libteem.so records its own png/zlib/bzip2 dependencies; zlib and bzip2 are also used directly
# (nrrd_io.cpp checks compressed data before Teem reads it), libm for Teem's math.
find_path(TEEM_INCLUDE_DIR teem/nrrd.h REQUIRED)
find_library(TEEM_LIBRARY teem REQUIRED)
find_package(ZLIB REQUIRED)
find_package(BZip2 REQUIRED)
add_library(tensorcast_teem INTERFACE)
target_include_directories(tensorcast_teem SYSTEM INTERFACE "${TEEM_INCLUDE_DIR}")
target_link_libraries(tensorcast_teem INTERFACE "${TEEM_LIBRARY}" ZLIB::ZLIB BZip2::BZip2 m)

# GLVND: libOpenGL (core GL entry points) + libEGL; no GLX, no window system.
set(OpenGL_GL_PREFERENCE GLVND)
find_package(OpenGL REQUIRED COMPONENTS OpenGL EGL)

# The GL-free pieces every target may use.
add_library(tensorcast_warnings INTERFACE)
target_link_libraries(tensorcast_warnings INTERFACE fmt::fmt)
target_compile_definitions(tensorcast_warnings INTERFACE GLM_FORCE_XYZW_ONLY GLM_ENABLE_EXPERIMENTAL
                                                         TENSORCAST_VERSION="${PROJECT_VERSION}")

if(TENSORCAST_FUZZ)
    # Only the fuzz targets (their own subset of tensorcast_core, instrumented for libFuzzer).
    add_subdirectory(tests/fuzz)
    return()
endif()

add_subdirectory(shaders)
add_subdirectory(protocol)
add_subdirectory(server)
add_subdirectory(client_cli)

if(TENSORCAST_BUILD_TESTS)
    enable_testing()
    add_subdirectory(tests)
endif()

if(TENSORCAST_PCH)
    include(cmake/precompiled_headers.cmake)
    tc_enable_precompiled_headers()
endif()

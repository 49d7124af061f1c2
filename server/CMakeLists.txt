# tensorcast_core: everything without GL or networking (tests link it under the sanitizers).
add_library(tensorcast_core STATIC
    core/camera.cpp
    core/cpu_raycast.cpp
    core/datasets.cpp
    core/dti_fit.cpp
    core/encoder.cpp
    core/log.cpp
    core/nifti_io.cpp
    core/nrrd_io.cpp
    core/occupancy.cpp
    core/phantom.cpp
    core/shader_source.cpp
    core/volume.cpp
    core/volume_file.cpp
    core/volume_loader.cpp)
target_include_directories(tensorcast_core PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_core
    PUBLIC tensorcast_protocol tensorcast_shaders glm::glm Threads::Threads
    PRIVATE PkgConfig::OpenImageIO tensorcast_nifti tensorcast_teem)

# tensorcast_net: the WebSocket server and the render thread (backend-agnostic, no GL), with
# tokens and roles (auth), Prometheus metrics and rate limits.
# OpenSSL: SHA-256, CRYPTO_memcmp and RAND_bytes for the tokens (Crypto); TLS for the front (SSL).
find_package(OpenSSL REQUIRED)
add_library(tensorcast_net STATIC
    net/auth.cpp
    net/metrics.cpp
    net/rate_limit.cpp
    net/render_service.cpp
    net/server.cpp)
target_link_libraries(tensorcast_net
    PUBLIC tensorcast_core Boost::headers OpenSSL::SSL OpenSSL::Crypto)

if(NOT TENSORCAST_SANITIZE)
    # tensorcast_gl: headless EGL, GL objects, programs, the GPU ray caster.
    add_library(tensorcast_gl STATIC
        gl/egl_platform.cpp
        gl/gl.cpp
        gl/gl_backend.cpp
        gl/probe.cpp
        gl/program.cpp
        gl/renderer.cpp)
    target_link_libraries(tensorcast_gl PUBLIC tensorcast_net OpenGL::OpenGL OpenGL::EGL)

    add_executable(tensorcast-server main.cpp)
    target_link_libraries(tensorcast-server PRIVATE tensorcast_gl Boost::program_options)
endif()

# The frame encoders: TurboJPEG, libdeflate and zlib (GLOBAL: the encoder benchmark calls them
# directly too).
pkg_check_modules(TurboJPEG REQUIRED IMPORTED_TARGET GLOBAL libturbojpeg)
pkg_check_modules(LibDeflate REQUIRED IMPORTED_TARGET GLOBAL libdeflate)

# The GL-free server, by what it is (docs/architecture.md, "Layout"):
#   codec/    the frame encoders and decoders, images and image files
#   volume/   volumes, the NIfTI and NRRD readers, the tensor fit, the phantom
#   raycast/  what the CPU and GPU paths share: camera, tensor math and solvers, occupancy grids,
#             the shader sources, and the CPU reference renderer
#   data/     the dataset catalogue and the threaded store
#   core/     the log and the work queue
# tensorcast_codecs: the frame encoders and decoders (TurboJPEG, the PNG writer over libdeflate,
# libpng to decode), the one part of the server that the client needs: no OpenImageIO.
# tensorcast_core: the rest of it, without GL or networking (tests link it under the sanitizers).
find_package(PNG REQUIRED)
add_library(tensorcast_codecs STATIC codec/encoder.cpp codec/jpeg_turbo.cpp codec/png_writer.cpp)
target_include_directories(tensorcast_codecs PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_codecs
    PUBLIC tensorcast_protocol Threads::Threads
    PRIVATE PkgConfig::TurboJPEG PkgConfig::LibDeflate ZLIB::ZLIB PNG::PNG)

add_library(tensorcast_core STATIC
    codec/image_files.cpp
    core/log.cpp
    core/work_queue.cpp
    data/catalog.cpp
    data/datasets.cpp
    raycast/camera.cpp
    raycast/cpu_raycast.cpp
    raycast/occupancy.cpp
    raycast/shader_source.cpp
    volume/dti_fit.cpp
    volume/nifti_io.cpp
    volume/nrrd_io.cpp
    volume/phantom.cpp
    volume/volume.cpp
    volume/volume_file.cpp
    volume/volume_loader.cpp)
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
    # GCC 12's -O2 vectorises only loops that need no runtime checks or epilogue; the PNG row
    # filters and the opacity scan need its cost model (measured on a 1024x768 frame: the
    # average filter's pass from about 3 ms down to the cost of a copy).
    set_source_files_properties(codec/png_writer.cpp PROPERTIES COMPILE_OPTIONS
                                -fvect-cost-model=dynamic)
endif()
target_include_directories(tensorcast_core PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_core
    PUBLIC tensorcast_codecs tensorcast_protocol tensorcast_shaders glm::glm Threads::Threads
    PRIVATE PkgConfig::OpenImageIO ZLIB::ZLIB tensorcast_nifti tensorcast_teem)

# tensorcast_render: the render thread and the encoder pool (render/render_service.hpp), the
# backend interface they drive (render/backend.hpp) and the CPU reference backend. No GL and no
# networking: gl/ implements a backend on top of it, net/ queues frames into it.
add_library(tensorcast_render STATIC render/cpu_backend.cpp render/render_service.cpp)
target_link_libraries(tensorcast_render PUBLIC tensorcast_core)

# tensorcast_net: the WebSocket server over a render service and a dataset store, with tokens
# and roles (auth), Prometheus metrics and rate limits.
# OpenSSL: SHA-256, CRYPTO_memcmp and RAND_bytes for the tokens (Crypto); TLS for the front (SSL).
find_package(OpenSSL REQUIRED)
# SQLite (C API): the review sessions' bookmark store. PUBLIC: its tests use the C API directly.
find_package(SQLite3 REQUIRED)
add_library(tensorcast_net STATIC
    net/auth.cpp
    net/bookmarks.cpp
    net/floor.cpp
    net/frame_cost.cpp
    net/frame_spec.cpp
    net/http_front.cpp
    net/http_session.cpp
    net/metrics.cpp
    net/outbox.cpp
    net/rate_limit.cpp
    net/review.cpp
    net/review_binding.cpp
    net/server.cpp
    net/session.cpp
    net/stream_controller.cpp
    net/ws_transport.cpp)
target_link_libraries(tensorcast_net
    PUBLIC tensorcast_render tensorcast_transport Boost::headers OpenSSL::SSL OpenSSL::Crypto
           SQLite::SQLite3)

if(NOT TENSORCAST_SANITIZE)
    # tensorcast_gl: headless EGL, GL objects, programs, the GPU ray caster.
    add_library(tensorcast_gl STATIC
        gl/egl_platform.cpp
        gl/gl.cpp
        gl/gl_backend.cpp
        gl/probe.cpp
        gl/program.cpp
        gl/renderer.cpp)
    target_link_libraries(tensorcast_gl PUBLIC tensorcast_render OpenGL::OpenGL OpenGL::EGL)

    add_executable(tensorcast-server main.cpp serve.cpp)
    target_link_libraries(tensorcast-server PRIVATE tensorcast_gl tensorcast_net Boost::program_options)
endif()

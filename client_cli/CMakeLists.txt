# OpenSSL: TLS for wss:// (Boost.Asio ssl).
find_package(OpenSSL REQUIRED)

# The WebSocket client library (ws:// and wss://), used by the CLI and by the tests.
add_library(tensorcast_client STATIC ws_client.cpp)
target_include_directories(tensorcast_client PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_client PUBLIC tensorcast_warnings tensorcast_transport
                                               Boost::headers nlohmann_json::nlohmann_json OpenSSL::SSL)

# The CLI's pure parts (script format and checks, statistics, frame files and numbering, drive's
# actions and camera moves): no network, no terminal, no window; unit-tested under the sanitizers.
# Frames are decoded and PNG/JPEG files written by tensorcast_codecs (TurboJPEG, libpng); TIFF
# and OpenEXR go through OpenImageIO in a module loaded only when asked for (oiio_module.hpp),
# so the client does not load OpenImageIO's ~260 shared libraries at every start.
add_library(tensorcast_cli_core STATIC drive_control.cpp frame_output.cpp script.cpp
                                      session_events.cpp stats.cpp)
target_include_directories(tensorcast_cli_core PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_cli_core PUBLIC tensorcast_codecs glm::glm ${CMAKE_DL_LIBS})
add_library(tensorcast_oiio MODULE oiio_module.cpp)
target_link_libraries(tensorcast_oiio PRIVATE tensorcast_warnings PkgConfig::OpenImageIO)
set_target_properties(tensorcast_oiio PROPERTIES CXX_VISIBILITY_PRESET hidden
                                                 LIBRARY_OUTPUT_DIRECTORY
                                                 "${CMAKE_CURRENT_BINARY_DIR}")
target_compile_definitions(tensorcast_cli_core PRIVATE
    TENSORCAST_OIIO_MODULE_BUILD_PATH="$<TARGET_FILE:tensorcast_oiio>")
add_dependencies(tensorcast_cli_core tensorcast_oiio)

# SDL2 (Debian's libsdl2-dev) for drive's window; without it drive saves frames.
pkg_check_modules(SDL2 IMPORTED_TARGET sdl2)

add_executable(tensorcast
    main.cpp
    cli_common.cpp
    cmd_bench.cpp
    cmd_datasets.cpp
    cmd_drive.cpp
    cmd_join.cpp
    cmd_render.cpp
    cmd_script.cpp
    frame_window.cpp
    scene_flags.cpp
    stream_view.cpp
    terminal.cpp)
target_link_libraries(tensorcast PRIVATE tensorcast_client tensorcast_cli_core Boost::program_options)
# Only the libraries the client calls are loaded at start (Debian's linker keeps every one named).
target_link_options(tensorcast PRIVATE "LINKER:--as-needed")
if(SDL2_FOUND)
    target_link_libraries(tensorcast PRIVATE PkgConfig::SDL2)
    target_compile_definitions(tensorcast PRIVATE TENSORCAST_HAVE_SDL2)
else()
    message(STATUS "SDL2 not found (libsdl2-dev): tensorcast drive will save frames, not show them")
endif()

# 3Dconnexion SpaceMouse support for the drive command: the report parser and motion mapping
# (spacemouse.cpp, no libusb) and the libusb device layer (spacemouse_usb.cpp).
pkg_check_modules(LibUSB REQUIRED IMPORTED_TARGET libusb-1.0)
add_library(tensorcast_spacemouse STATIC spacemouse.cpp spacemouse_usb.cpp)
target_include_directories(tensorcast_spacemouse PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_spacemouse PUBLIC tensorcast_warnings tensorcast_protocol
                                                   PkgConfig::LibUSB)

# drive --spacemouse.
target_link_libraries(tensorcast PRIVATE tensorcast_spacemouse)
if(TENSORCAST_SANITIZE)
    # Not built by default under the sanitizers: only the e2e tests run it, and they need GL.
    set_target_properties(tensorcast PROPERTIES EXCLUDE_FROM_ALL ON)
endif()

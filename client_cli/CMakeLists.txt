add_library(tensorcast_client STATIC ws_client.cpp)
target_include_directories(tensorcast_client PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_client PUBLIC tensorcast_warnings Boost::headers nlohmann_json::nlohmann_json)

add_executable(tensorcast main.cpp)
target_link_libraries(tensorcast PRIVATE tensorcast_client tensorcast_core Boost::program_options)

# 3Dconnexion SpaceMouse support for the drive command: the report parser and motion mapping
# (spacemouse.cpp, no libusb) and the libusb device layer (spacemouse_usb.cpp).
pkg_check_modules(LibUSB REQUIRED IMPORTED_TARGET libusb-1.0)
add_library(tensorcast_spacemouse STATIC spacemouse.cpp spacemouse_usb.cpp)
target_include_directories(tensorcast_spacemouse PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(tensorcast_spacemouse PUBLIC tensorcast_warnings tensorcast_protocol
                                                   PkgConfig::LibUSB)

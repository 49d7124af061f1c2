add_library(tensorcast_protocol STATIC src/scene.cpp src/messages.cpp src/server_messages.cpp
                                       src/frame.cpp)
target_include_directories(tensorcast_protocol PUBLIC include)
target_link_libraries(tensorcast_protocol PUBLIC tensorcast_warnings nlohmann_json::nlohmann_json glm::glm)

# The byte stream under a WebSocket, plain TCP or TLS chosen at run time (Boost.Asio, Beast,
# OpenSSL), for the server and the client: tensorcast/transport/any_stream.hpp says why.
find_package(OpenSSL REQUIRED)
add_library(tensorcast_transport STATIC src/any_stream.cpp)
target_include_directories(tensorcast_transport PUBLIC include)
target_link_libraries(tensorcast_transport PUBLIC tensorcast_warnings Boost::headers OpenSSL::SSL)

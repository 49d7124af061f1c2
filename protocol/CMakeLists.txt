add_library(tensorcast_protocol STATIC src/scene.cpp src/messages.cpp src/frame.cpp)
target_include_directories(tensorcast_protocol PUBLIC include)
target_link_libraries(tensorcast_protocol PUBLIC tensorcast_warnings nlohmann_json::nlohmann_json glm::glm)

# Every GLSL file of the product, embedded into the binaries at build time. Add new files here.
set(TENSORCAST_SHADER_FILES
    fullscreen.vert
    raycast.frag
    tensor.glsl
    transfer.glsl
    camera.glsl
    probe_eigen.comp
    occupancy.comp)

set(_sources "")
foreach(_f IN LISTS TENSORCAST_SHADER_FILES)
    list(APPEND _sources "${CMAKE_CURRENT_SOURCE_DIR}/${_f}")
endforeach()
set(_out "${CMAKE_CURRENT_BINARY_DIR}/embedded_shaders.cpp")
add_custom_command(
    OUTPUT "${_out}"
    COMMAND "${CMAKE_COMMAND}" -DOUT=${_out} -DDIR=${CMAKE_CURRENT_SOURCE_DIR}
            "-DFILES=${TENSORCAST_SHADER_FILES}" -P "${PROJECT_SOURCE_DIR}/cmake/embed_shaders.cmake"
    DEPENDS ${_sources} "${PROJECT_SOURCE_DIR}/cmake/embed_shaders.cmake"
    COMMENT "Embedding GLSL shaders"
    VERBATIM)
add_library(tensorcast_shaders STATIC "${_out}")
target_include_directories(tensorcast_shaders PUBLIC "${PROJECT_SOURCE_DIR}/server")
target_link_libraries(tensorcast_shaders PUBLIC tensorcast_warnings)

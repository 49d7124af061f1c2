// Host of a precompiled header (cmake/precompiled_headers.cmake): compiled only so that the
// header is; nothing links it.

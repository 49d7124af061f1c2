# libFuzzer targets for the untrusted-input parsers: NIfTI and NRRD headers (and small volumes),
# FSL gradient tables. Configured only with -DTENSORCAST_FUZZ=ON and Clang; run by
# tests/fuzz/run.sh (which deploy/test.sh calls).
set(fuzz_compile -fsanitize=fuzzer-no-link,address,undefined -fno-omit-frame-pointer
                 -fno-sanitize-recover=all)
set(fuzz_link -fsanitize=fuzzer,address,undefined)

# The subset of tensorcast_core the targets reach, instrumented for coverage and the sanitizers.
set(core "${PROJECT_SOURCE_DIR}/server/core")
add_library(tensorcast_fuzz_core STATIC
    ${core}/dti_fit.cpp
    ${core}/log.cpp
    ${core}/nifti_io.cpp
    ${core}/nrrd_io.cpp
    ${core}/volume.cpp
    ${core}/volume_file.cpp
    ${core}/volume_loader.cpp)
target_include_directories(tensorcast_fuzz_core PUBLIC "${PROJECT_SOURCE_DIR}/server")
target_compile_options(tensorcast_fuzz_core PUBLIC ${fuzz_compile})
target_link_libraries(tensorcast_fuzz_core
    PUBLIC tensorcast_warnings glm::glm Threads::Threads
    PRIVATE tensorcast_nifti tensorcast_teem)

foreach(target fuzz_nifti_header fuzz_nrrd_header fuzz_gradients)
    add_executable(${target} ${target}.cpp)
    target_link_libraries(${target} PRIVATE tensorcast_fuzz_core ZLIB::ZLIB)
    target_link_options(${target} PRIVATE ${fuzz_link})
endforeach()

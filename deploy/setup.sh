#!/usr/bin/env bash
# Installs exactly the Debian 12 packages tensorcast needs to build, run and test.
# Idempotent: when everything is present it only checks (well under a second).
# Usage: bash deploy/setup.sh [--runtime-only]
set -euo pipefail

build_packages=(
    cmake ninja-build g++ pkg-config
    libboost-dev libboost-program-options-dev   # Beast/Asio (header-only), program_options
    nlohmann-json3-dev libfmt-dev libglm-dev    # JSON, formatting (libstdc++ 12 lacks <format>), math
    libopenimageio-dev                          # image files, decoding, the OIIO encoder backend
    libturbojpeg0-dev                           # JPEG frames (TurboJPEG API of libjpeg-turbo)
    libdeflate-dev                              # PNG frames: deflate (one thread), CRC-32, Adler-32
    libnifti2-dev                               # NIfTI-1/2 volumes (nifticlib)
    libteem-dev                                 # NRRD volumes (Teem's nrrd library)
    zlib1g-dev libbz2-dev                       # NRRD gzip/bzip2 checks; zlib: parallel PNG deflate
    libegl-dev libopengl-dev libgl-dev          # EGL + GLVND libOpenGL + glcorearb.h
    libssl-dev                                  # OpenSSL: token digests (SHA-256), RAND_bytes, TLS
    libsqlite3-dev                              # SQLite: the review sessions' bookmark store
    libusb-1.0-0-dev                            # the client's SpaceMouse support (3Dconnexion, libusb)
    libsdl2-dev                                 # the client's window (tensorcast drive)
)
runtime_packages=(
    libegl1 libopengl0                          # GLVND dispatch
    libegl-mesa0 libgl1-mesa-dri                # Mesa: llvmpipe when no GPU is present
    libnifti2-2                                 # nifticlib runtime
    libteem2                                    # Teem runtime (NRRD)
    libssl3                                     # OpenSSL runtime (tokens, TLS)
    libsqlite3-0                                # SQLite runtime (bookmarks)
    libusb-1.0-0                                # libusb runtime (the client's SpaceMouse)
    openssl                                     # deploy/make-dev-cert.sh: development certificates
    libturbojpeg0 libdeflate0                   # frame encoders (JPEG, PNG)
    libsdl2-2.0-0                               # SDL2 runtime: tensorcast drive's window
)
test_packages=(
    libgtest-dev libgmock-dev libbenchmark-dev clang-format
    libpng-dev                                  # the encoder benchmark: libpng candidates, round trips
    python3-websockets python3-jsonschema       # the Python example client and the schema tests
    mrtrix3                                     # reference tensor fit for the real-scan test
    mricron-data                                # the Colin27 T1 (ch2.nii.gz) the MRI tests load
    gnuplot-nox                                 # tests/bench/plot_pareto.gp: the quality benchmark's plot
    xvfb xauth xdotool                          # tensorcast drive's window under Xvfb, keys sent to it
    # libFuzzer (tests/fuzz); clang 19 because clang 14 cannot compile libstdc++ 12's <expected>
    clang-19 libclang-rt-19-dev
    llvm-19                                     # llvm-symbolizer: the fuzz run's leak suppressions
)

wanted=("${runtime_packages[@]}")
if [[ "${1:-}" != "--runtime-only" ]]; then
    wanted+=("${build_packages[@]}" "${test_packages[@]}")
fi

missing=()
for p in "${wanted[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
        missing+=("$p")
    fi
done

if [[ ${#missing[@]} -eq 0 ]]; then
    echo "setup: all ${#wanted[@]} packages present"
    exit 0
fi

if [[ $(id -u) -ne 0 ]]; then
    SUDO=sudo
else
    SUDO=
fi
echo "setup: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
echo "setup: done"

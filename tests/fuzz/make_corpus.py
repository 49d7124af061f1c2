#!/usr/bin/env python3
"""Writes the seed corpora under tests/fuzz/corpus/ (checked in; rerun only to change them).

Every seed is a valid input the readers accept: minimal NIfTI-1 and NIfTI-2 files, small NRRD
files (raw, ascii, gzip, a detached header naming itself), and FSL bval/bvec pairs.
"""
import gzip
import math
import os
import struct

HERE = os.path.dirname(os.path.abspath(__file__))


def put(target, name, data):
    d = os.path.join(HERE, "corpus", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def nifti1(dims, datatype, bitpix, data, intent=0, slope=0.0, descrip=b"", sform=1, qform=1):
    h = bytearray(348)
    struct.pack_into("<i", h, 0, 348)
    h[38] = ord("r")
    d = [len(dims)] + list(dims) + [1] * (7 - len(dims))
    struct.pack_into("<8h", h, 40, *d)
    struct.pack_into("<hhh", h, 68, intent, datatype, bitpix)
    struct.pack_into("<8f", h, 76, 1.0, 2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0)
    struct.pack_into("<fff", h, 108, 352.0, slope, 0.0)
    h[123] = 2  # mm
    h[148:148 + len(descrip)] = descrip
    struct.pack_into("<hh", h, 252, qform, sform)
    struct.pack_into("<6f", h, 256, 0.0, 0.0, 0.0, -10.0, 5.0, 3.0)
    struct.pack_into("<12f", h, 280, 2, 0, 0, -10, 0, 2, 0, 5, 0, 0, 2, 3)
    h[344:348] = b"n+1\0"
    return bytes(h) + b"\0\0\0\0" + data


def nifti2(dims, datatype, bitpix, data, intent=0):
    h = bytearray(540)
    struct.pack_into("<i", h, 0, 540)
    h[4:12] = b"n+2\0\r\n\x1a\n"
    struct.pack_into("<hh", h, 12, datatype, bitpix)
    d = [len(dims)] + list(dims) + [1] * (7 - len(dims))
    struct.pack_into("<8q", h, 16, *d)
    struct.pack_into("<8d", h, 104, -1.0, 1.5, 1.5, 3.0, 1.0, 1.0, 1.0, 1.0)
    struct.pack_into("<q", h, 168, 544)
    struct.pack_into("<ii", h, 344, 1, 0)  # qform only
    struct.pack_into("<6d", h, 352, 0.0, 0.0, 1.0, 1.0, 2.0, 3.0)  # 180 deg about z
    struct.pack_into("<iii", h, 496, 0, 2, intent)
    return bytes(h) + b"\0\0\0\0" + data


def floats(*v):
    return struct.pack("<%df" % len(v), *v)


# NIfTI
put("fuzz_nifti_header", "min_float32.nii", nifti1([1, 1, 1], 16, 32, floats(1.5)))
put("fuzz_nifti_header", "min_nifti2.nii", nifti2([1, 1, 1], 16, 32, floats(1.5)))
put("fuzz_nifti_header", "tensor6_int16.nii",
    nifti1([2, 1, 1, 6], 4, 16, struct.pack("<12h", *range(12)), slope=0.5,
           descrip=b"MRtrix version: 3.0.4"))
put("fuzz_nifti_header", "symmatrix_uint8.nii",
    nifti1([1, 1, 1, 1, 6], 2, 8, bytes(range(6)), intent=1005, sform=0))
put("fuzz_nifti_header", "nifti2_float64_2d.nii",
    nifti2([2, 2], 64, 64, struct.pack("<4d", 0.0, 1.0, math.pi, -2.0)))

# NRRD
put("fuzz_nrrd_header", "min_raw.nrrd",
    "NRRD0004\ntype: float\ndimension: 3\nsizes: 1 1 1\nencoding: raw\nendian: little\n\n"
    .encode() + floats(1.5))
tensor7 = floats(1, 1e-3, 0, 0, 1e-3, 0, 1e-3) * 2
head7 = ("NRRD0005\ntype: float\ndimension: 4\nspace: right-anterior-superior\n"
         "sizes: 7 2 1 1\nspace directions: none (2,0,0) (0,2,0) (0,0,2)\n"
         "kinds: 3D-masked-symmetric-matrix space space space\nendian: little\n"
         "encoding: {}\nspace origin: (0,0,0)\n"
         "measurement frame: (1,0,0) (0,1,0) (0,0,1)\n\n")
put("fuzz_nrrd_header", "tensor7_raw.nrrd", head7.format("raw").encode() + tensor7)
put("fuzz_nrrd_header", "tensor7_gzip.nrrd",
    head7.format("gzip").encode() + gzip.compress(tensor7, mtime=0))
put("fuzz_nrrd_header", "tensor6_ascii.nrrd",
    "NRRD0004\ntype: double\ndimension: 4\nspace: left-posterior-superior\nsizes: 6 1 1 1\n"
    "space directions: none (1,0,0) (0,1,0) (0,0,1)\nkinds: list domain domain domain\n"
    "encoding: ascii\ncontent: tensors\n\n1 0 0 1 0 1\n")
put("fuzz_nrrd_header", "detached_self.nrrd",
    "NRRD0004\ntype: short\ndimension: 2\nsizes: 2 2\nencoding: raw\nendian: big\n"
    "data file: input.nrrd\nbyte skip: -1\n\n".encode() + struct.pack(">4h", 1, 2, 3, 4))

# FSL gradients: bval text, blank line (or a 0 byte), bvec text.
dirs = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.7071068, 0.7071068, 0), (0.7071068, 0, 0.7071068),
        (0, 0.7071068, 0.7071068)]
def fsl(bvals, vecs, sep):
    rows = [" ".join("%g" % v[a] for v in vecs) for a in range(3)]
    return " ".join("%g" % b for b in bvals) + "\n" + sep + "\n".join(rows) + "\n"
put("fuzz_gradients", "b0_6dirs.txt", fsl([0] + [1000] * 6, [(0, 0, 0)] + dirs, "\n"))
put("fuzz_gradients", "two_shells_nul.txt",
    fsl([5, 0] + [1000] * 6 + [2000] * 6,
        [(0, 0, 0)] * 2 + dirs + [(-x, y, -z) for x, y, z in dirs], "\0"))

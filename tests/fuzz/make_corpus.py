#!/usr/bin/env python3
"""Writes the seed corpora under tests/fuzz/corpus/ and the dictionaries built from the protocol's
JSON Schemas (tests/fuzz/fuzz_{messages,scene_patch,server_session}.dict); all checked in, rerun
only to change them (python3 tests/fuzz/make_corpus.py).

Volume seeds are valid inputs the readers accept: minimal NIfTI-1 and NIfTI-2 files, small NRRD
files (raw, ascii, gzip, a detached header naming itself), and FSL bval/bvec pairs. Protocol seeds
are the protocol tests' messages: tests/protocol/schema_test.py's corpus (accepted and refused
cases of every client message type, patches), the raw JSON strings of tests/protocol/*.cpp,
PROTOCOL.md's examples, client_cli/examples/phantom.jsonl and the flows of
protocol/examples/tensorcast_client.py and tests/protocol/session_protocol_test.cpp.
"""
import gzip
import importlib.util
import json
import math
import os
import re
import struct
import sys
import types

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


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


# ---- protocol ------------------------------------------------------------------------------


def compact(doc):
    return json.dumps(doc, separators=(",", ":"), ensure_ascii=False)


def clear(target):
    """Protocol corpora are regenerated whole (their file names come from their sources)."""
    d = os.path.join(HERE, "corpus", target)
    if os.path.isdir(d):
        for name in os.listdir(d):
            os.remove(os.path.join(d, name))


def schema_test():
    """tests/protocol/schema_test.py as a module, for its corpus (jsonschema is not needed)."""
    if "jsonschema" not in sys.modules:
        try:
            import jsonschema  # noqa: F401
        except ImportError:
            stub = types.ModuleType("jsonschema")
            stub.Draft202012Validator = object
            sys.modules["jsonschema"] = stub
    path = os.path.join(ROOT, "tests", "protocol", "schema_test.py")
    spec = importlib.util.spec_from_file_location("schema_test", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def cpp_messages(only=None):
    """The R"(...)" JSON messages of tests/protocol/*.cpp (or of the file `only`), by file and in
    file order, without repeats: {file name: [message text, ...]}."""
    out, seen = {}, set()
    d = os.path.join(ROOT, "tests", "protocol")
    for name in sorted(os.listdir(d)):
        if not name.endswith(".cpp") or (only and name != only):
            continue
        with open(os.path.join(d, name)) as f:
            for raw in re.findall(r'R"\((\{.*?\})\)"', f.read()):
                try:
                    j = json.loads(raw)
                except ValueError:
                    continue
                if isinstance(j, dict) and "type" in j and raw not in seen:
                    seen.add(raw)
                    out.setdefault(name, []).append(raw)
    return out


def protocol_examples():
    """PROTOCOL.md's ```json examples that are whole messages."""
    with open(os.path.join(ROOT, "protocol", "PROTOCOL.md")) as f:
        text = f.read()
    out = []
    for block in re.findall(r"```json\n(.*?)```", text, re.S):
        try:
            j = json.loads(block)
        except ValueError:
            continue
        if isinstance(j, dict) and "type" in j:
            out.append(j)
    return out


def phantom_script():
    """client_cli/examples/phantom.jsonl's steps as the messages the client sends for them."""
    msgs, seq = [], 0
    with open(os.path.join(ROOT, "client_cli", "examples", "phantom.jsonl")) as f:
        for line in f:
            if not line.strip() or line.startswith("#"):
                continue
            step = json.loads(line)
            kind = step.pop("step")
            if kind == "load":
                msgs.append({"type": "load", "dataset": step["dataset"]})
            elif kind == "update":
                seq += 1
                msgs.append({"type": "update", "seq": seq, "scene": step["scene"]})
            elif kind == "render":
                msgs.append({"type": "render", "level": step.get("level", "full")})
            elif kind == "stream":
                m = {"type": "stream", "enabled": step["enabled"]}
                if "lossless" in step:
                    m["lossless"] = step["lossless"]
                msgs.append(m)
    return msgs


def schema_words(schemas=("messages.schema.json", "scene.schema.json"), consts=True):
    """Property names, and enum (and, with `consts`, const) strings, of the schemas."""
    names, values = set(), set()

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "properties" and isinstance(v, dict):
                    names.update(v.keys())
                elif k == "enum" and isinstance(v, list):
                    values.update(x for x in v if isinstance(x, str))
                elif consts and k == "const" and isinstance(v, str):
                    values.add(v)
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    for schema in schemas:
        with open(os.path.join(ROOT, "protocol", schema)) as f:
            walk(json.load(f))
    return sorted(names), sorted(values)


def dict_entry(token):
    return '"' + "".join(c if 32 <= ord(c) < 127 and c not in '"\\' else "\\x%02x" % ord(c)
                         for c in token) + '"'


JSON_TOKENS = ["{", "}", "[", "]", ":", ",", "null", "true", "false", '""', "0", "1", "-1",
               "0.5", "1e-45", "1e-50", "-0", "4096", "4097", "1e6", "1e308", "1e309",
               "9223372036854775807", "9223372036854775808", "18446744073709551615",
               "18446744073709551616", '"\\u0000"', '"\\ud800"']


def write_dict(target, header, names, values, extra=()):
    lines = ["# " + header, "# Generated by make_corpus.py from protocol/*.schema.json."]
    seen = set()
    for tok in ['"%s":' % n for n in names] + ['"%s"' % v for v in values] + JSON_TOKENS + \
            list(extra):
        if tok not in seen:
            seen.add(tok)
            lines.append(dict_entry(tok))
    with open(os.path.join(HERE, target + ".dict"), "w") as f:
        f.write("\n".join(lines) + "\n")


st = schema_test()
all_names, all_values = schema_words()
scene_n, scene_v = schema_words(("scene.schema.json",), consts=False)
write_dict("fuzz_messages", "Client and server message members, types and enum values.",
           all_names, all_values)
write_dict("fuzz_scene_patch", "Scene document members and enum values.", scene_n, scene_v)
write_dict("fuzz_server_session", "Messages, plus the harness's line prefixes and directives.",
           all_names, all_values,
           ["\nB ", "\nGET ", "@SID", "#hello=viewer\n", "#hello=presenter\n", "#hello=none\n",
            "#hello=bad\n", "#noread\n", "/healthz", "/metrics", "/v1", '"small"', '"phantom"',
            '"fuzz-admin-token-0123456789"', '"fuzz-presenter-token-012345"',
            '"fuzz-viewer-token-0123456789"'])

# fuzz_messages: per client message type, its first accepted and first refused case of
# schema_test.py's corpus; the first raw messages of each C++ protocol test; server messages.
clear("fuzz_messages")
kept = {}
for doc, (expect, _field) in st.CLIENT:
    kind = doc.get("type") if isinstance(doc, dict) else None
    key = (kind if isinstance(kind, str) else "-", expect == "ok")
    if key in kept:
        continue
    kept[key] = doc
    put("fuzz_messages", "schema_%s_%s.json" % (key[0], "ok" if key[1] else "bad"),
        compact(doc))
for name, raws in cpp_messages().items():
    stem = name.replace("_protocol_test.cpp", "")
    for i, raw in enumerate(raws[:8]):
        kind = json.loads(raw)["type"]
        kind = kind if isinstance(kind, str) and re.fullmatch(r"\w{1,40}", kind) else "other"
        put("fuzz_messages", "cpp_%s_%02d_%s.json" % (stem, i, kind), raw)
for j in protocol_examples():
    if j["type"] in ("welcome", "progress", "error"):
        put("fuzz_messages", "server_%s.json" % j["type"], compact(j))
put("fuzz_messages", "server_loaded.json", compact(
    {"type": "loaded", "dataset": "phantom", "title": "Synthetic brain phantom",
     "bounds": {"min": [-80, -96, -72], "max": [80, 96, 72]}, "dims": [80, 96, 72],
     "spacing_mm": [2, 2, 2],
     "default_camera": {"eye": [0, -400, 0], "target": [0, 0, 0], "up": [0, 0, 1],
                        "fov_deg": 35},
     "warnings": [], "non_finite_voxels": 0, "midsagittal_x_mm": 0,
     "memory": {"cpu_bytes": 1, "gpu_bytes": 2}, "mri": {"dims": [80, 96, 72]}, "seq": 1}))

# fuzz_scene_patch: schema_test.py's patches, each on a base of a few edits (see the target's
# header: byte 0 = number of edits | canonical << 3, then the edits, then the patch).
clear("fuzz_scene_patch")
for i, (doc, _expect) in enumerate(st.PATCH):
    n = i % 4
    head = bytes([n | ((i % 2) << 3)] + [(i * 5 + 3 * k) % 16 for k in range(n)])
    put("fuzz_scene_patch", "patch_%02d.bin" % i, head + compact(doc).encode())
put("fuzz_scene_patch", "full_scene.bin", bytes([0]) + compact(st.FULL).encode())
put("fuzz_scene_patch", "filters_clip.bin",
    bytes([2, 4, 10]) + compact({"dti": {"filters": [{"direction": [0, 1, 0]}]},
                                 "clip_planes": None}).encode())

# fuzz_server_session: message flows, one message per line (see the target's header).
clear("fuzz_server_session")


def flow(name, lines):
    put("fuzz_server_session", name + ".jsonl",
        "\n".join(x if isinstance(x, str) else compact(x) for x in lines) + "\n")


VIEW = {"viewport": {"width": 16, "height": 16}}
flow("render_stream", [
    {"type": "load", "dataset": "small", "seq": 1},
    {"type": "update", "seq": 2, "scene": VIEW},
    {"type": "render", "seq": 3, "encoding": "png"},
    {"type": "render", "seq": 4, "encoding": "jpeg", "quality": 80},
    {"type": "render", "level": "interactive"},
    {"type": "stream", "enabled": True, "lossless": True},
    {"type": "ack", "frame": 1},
    {"type": "update", "seq": 5, "scene": {"camera": {"eye": [0, -300, 40], "target": [0, 0, 0],
                                                     "up": [0, 0, 1]}}},
    {"type": "ack", "frame": 2},
    {"type": "stream", "enabled": False}])
# server_protocol_test.cpp's error sequence, before and after hello (with the harness's admin
# token, which its server requires: fuzz_server_session.cpp).
ADMIN_TOKEN = "fuzz-admin-token-0123456789"


def with_token(raw):
    j = json.loads(raw)
    if j.get("type") == "hello" and j.get("protocol") == 1 and "token" not in j:
        j["token"] = ADMIN_TOKEN
        return compact(j)
    return raw


flow("errors", ["#hello=none"] + [with_token(r) for r in cpp_messages(
    "server_protocol_test.cpp")["server_protocol_test.cpp"][:12]])
# robustness_protocol_test.cpp's malformed messages, after hello.
for name, raws in cpp_messages("robustness_protocol_test.cpp").items():
    flow("robustness", raws[:24])
flow("phantom_script", phantom_script())
flow("python_client", [
    {"type": "load", "dataset": "small", "seq": 1, "progress": True},
    {"type": "update", "seq": 2, "scene": {"viewport": {"width": 24, "height": 16},
                                           "quality": {"preset": "interactive"}}},
    {"type": "render", "seq": 3, "level": "lossless"},
    {"type": "stream", "enabled": True, "lossless": False},
    {"type": "ack", "frame": 2},
    {"type": "update", "seq": 4, "scene": {"camera": {"eye": [100, -250, 40]}}},
    {"type": "stream", "enabled": False}])
SESSION = [
    {"type": "load", "dataset": "small"},
    {"type": "update", "seq": 1, "scene": VIEW},
    {"type": "session_create", "dataset": "small", "seq": 2, "name": "fuzz", "tier": "full"},
    "B " + compact({"type": "session_join", "id": "@SID", "tier": "low", "seq": 9})]
flow("session_floor", ["#hello=presenter"] + SESSION + [
    "B " + compact({"type": "floor", "action": "request", "seq": 1}),
    {"type": "floor", "action": "grant", "participant": 2},
    "B " + compact({"type": "update", "seq": 1, "scene": {"dti": {"weight": 0.4}}}),
    "B " + compact({"type": "pointer", "screen": [0.25, 0.75], "label": "here"}),
    {"type": "floor", "action": "take"},
    {"type": "annotate", "world": [1.5, -2, 30], "label": "genu", "seq": 4},
    {"type": "annotation_remove", "id": 1},
    "B " + compact({"type": "view", "follow": False, "seq": 2}),
    "B " + compact({"type": "update", "seq": 5, "scene": {"background": [0, 0, 0, 1]}}),
    "B " + compact({"type": "render", "level": "full", "seq": 7}),
    "B " + compact({"type": "view", "follow": True, "tier": "small"}),
    "B " + compact({"type": "session_leave", "seq": 11}),
    {"type": "session_leave"}])
flow("session_bookmarks", ["#hello=presenter"] + SESSION + [
    {"type": "update", "seq": 3, "scene": {"camera": {"eye": [0, -300, 0], "target": [0, 0, 0],
                                                     "up": [0, 0, 1]}}},
    {"type": "bookmark_save", "name": "corpus callosum", "seq": 4},
    "B " + compact({"type": "bookmark_list", "seq": 5}),
    {"type": "bookmark_list", "session": "@SID", "dataset": "small"},
    {"type": "bookmark_restore", "id": 1, "seq": 8},
    "B " + compact({"type": "bookmark_restore", "id": 1}),
    {"type": "session_leave"},
    {"type": "session_create", "from_bookmark": 1, "seq": 9}])
flow("viewer_refused", ["#hello=viewer",
                        {"type": "session_create", "dataset": "small", "seq": 1},
                        {"type": "session_join", "id": "nosuchsess1"},
                        {"type": "floor", "action": "request"},
                        {"type": "bookmark_save", "name": "x"},
                        {"type": "session_join", "id": "x", "tier": "huge"},
                        {"type": "load", "dataset": "phantom", "seq": 3},
                        {"type": "render", "seq": 4}])
flow("http", ["GET /healthz", "GET /metrics", "GET /v1", {"type": "load", "dataset": "small"}])
flow("bad_token", ["#hello=bad", {"type": "load", "dataset": "small"}])
flow("noread", ["#noread", {"type": "load", "dataset": "small"},
                {"type": "update", "seq": 1, "scene": VIEW},
                {"type": "render"}, {"type": "render"}, {"type": "render"}, {"type": "render"},
                {"type": "stream", "enabled": True}])
flow("hello_again", [{"type": "hello", "protocol": 1, "accept": ["jpeg"]},
                     {"type": "hello", "protocol": 2},
                     {"type": "load", "dataset": "small"},
                     {"type": "render", "encoding": "png"}])

#!/usr/bin/python3
"""The published JSON Schemas (protocol/*.schema.json) agree with the C++ validators.

Runs every ```json example of PROTOCOL.md and a corpus of valid and invalid documents through
the schemas (jsonschema, draft 2020-12) and through scene_check (scene_from_json,
apply_scene_patch, parse_client_message) and fails on any disagreement. Each corpus case says
what both sides must do:

  OK             both accept
  BAD(f)         both reject; the C++ names field f
  SERVER_ONLY(f) the schema accepts, the C++ rejects naming f: a rule the schema's
                 descriptions list as checked by the server only
  LENIENT        the schema rejects, the C++ accepts (documented below and in the report)

Server messages: those the protocol library encodes (scene_check server, every type of
TC_SERVER_MESSAGES) and hand-written samples (SERVER_OK) must pass the schema, SERVER_BAD must
not; every encoded message and every sample must come back unchanged through the client's
decoder and the encoder (scene_check decode), and the schema's server_message list must equal
TC_SERVER_MESSAGES. The schema's client_message list must equal
TC_CLIENT_MESSAGES, and every client message needs accepted and refused cases in the corpus.

Exit status 77 (ctest: skipped) when jsonschema cannot be imported.
"""

import argparse
import copy
import json
import pathlib
import re
import subprocess
import sys

try:
    import jsonschema
    from jsonschema import Draft202012Validator
except ImportError:
    print("SKIP: the jsonschema module is not importable by " + sys.executable +
          " (Debian: apt-get install python3-jsonschema)")
    sys.exit(77)

OK = ("ok", None)


def BAD(field):
    return ("bad", field)


def SERVER_ONLY(field):
    return ("server_only", field)


LENIENT = ("lenient", None)

U64 = 2**64 - 1

# ---- scene documents (scene_from_json) -----------------------------------------------------

FULL = {
    "viewport": {"width": 640, "height": 480},
    "camera": {"eye": [0, -300, 0], "target": [0, 0, 0], "up": [0, 0, 1], "fov_deg": 40},
    "background": [0.1, 0.2, 0.3, 1],
    "dti": {"enabled": True, "measure": "md",
            "transfer": {"opacity": [[0.0005, 0], [0.001, 0.5]], "brightness": [[0, 1], [1, 2]]},
            "weight": 0.5, "filters": [{"direction": [1, 0, 0]}] * 8, "context": 0.1, "fa_clip": 0.2},
    "mri": {"enabled": True, "kind": "value_gradient",
            "transfer": {"opacity": [[0.3, 0], [0.8, 0.08]]},
            "transfer2d": {"x": [0, 1], "y": [0, 0.5, 1], "opacity": [[0, 1], [0.5, 0.5], [1, 0]]},
            "weight": 1,
            "shading": {"enabled": True, "headlight": False, "light_dir": [0, 1, 1],
                        "ambient": 0.3, "diffuse": 0.7, "specular": 0.2, "shininess": 32}},
    "compositing": "importance", "importance_strength": 0.8,
    "lens": {"enabled": True, "centre": [0.4, 0.6], "radius": 0.3, "edge": 0.05, "model": "contour",
             "dti_weight": 1, "mri_weight": 0.5,
             "dti_transfer": {"opacity": [[0.2, 0], [0.6, 1]]},
             "mri_transfer": {"opacity": [[0, 0], [1, 1]], "brightness": [[0, 1]]},
             "mri_transfer2d": {"x": [0, 1], "y": [0, 1], "opacity": [[0, 0], [1, 1]]},
             "contour_exponent": 4},
    "clip_planes": [{"normal": [0, 0, 1], "offset_mm": 10}] * 6,
    "quality": {"preset": "refined", "samples_per_voxel": 3, "resolution_scale": 0.5,
                "solver": "hasan", "precision": "fp32", "termination": 0.98, "jitter": False,
                "empty_space_skipping": True},
}


def with_(path, value, base=None):
    """A copy of `base` (default {}) with the member at dotted `path` set (lists by index)."""
    doc = copy.deepcopy(base) if base is not None else {}
    keys = path.split(".")
    node = doc
    for k in keys[:-1]:
        if isinstance(node, list):
            node = node[int(k)]
        else:
            node = node.setdefault(k, {})
    if isinstance(node, list):
        node[int(keys[-1])] = value
    else:
        node[keys[-1]] = value
    return doc


def points(n, y=0.5):
    return [[i, y] for i in range(n)]


def axis(n):
    return list(range(n))


def tf2d(nx, ny):
    return {"x": axis(nx), "y": axis(ny), "opacity": [[0.5] * nx for _ in range(ny)]}


def ranged(path, lo, hi, lo_open=False, field=None, integer=False):
    """Both ends of a range: just inside is OK, just outside is BAD."""
    field = field or path
    eps = 1 if integer else max(abs(hi - lo) * 1e-6, 1e-9)
    inside_lo = lo + eps if lo_open else lo
    out = [(with_(path, inside_lo), OK), (with_(path, hi), OK),
           (with_(path, lo if lo_open else lo - eps), BAD(field)),
           (with_(path, hi + eps), BAD(field))]
    return out


SCENE = [
    ({}, OK),
    (FULL, OK),
    # every member of a complete document at once, camera null
    (with_("camera", None, FULL), OK),
    ({"mri": {"transfer2d": None}, "lens": {"dti_transfer": None, "mri_transfer": None,
                                            "mri_transfer2d": None}}, OK),
    ({"dti": {"transfer": {"brightness": None}}}, OK),
    ({"dti": {"transfer": {}}}, OK),
    ({"mri": {"enabled": False, "kind": "value_fa"}}, OK),
    ({"mri": {"enabled": True, "kind": "value_fa", "transfer2d": tf2d(2, 2)}}, OK),
    ({"dti": {"transfer": {"opacity": points(64)}}}, OK),
    ({"dti": {"transfer": {"opacity": points(1)}}}, OK),
    ({"mri": {"transfer2d": tf2d(32, 32)}}, OK),
    ({"dti": {"filters": []}, "clip_planes": []}, OK),
    ({"dti": {"filters": [{}]}, "clip_planes": [{}]}, OK),
    ({"camera": {"eye": [1e6, -1e6, 0], "target": [0, 0, 0], "up": [0, 0, 1]}}, OK),
    ({"dti": {"transfer": {"opacity": [[-1000, 0], [1000, 1]],
                           "brightness": [[-1000, 0], [1000, 2]]}}}, OK),
    ({"lens": {"radius": 4, "edge": 4}}, OK),
    ({"lens": {"edge": 0}}, OK),
]
SCENE += ranged("viewport.width", 1, 4096, integer=True)
SCENE += ranged("viewport.height", 1, 4096, integer=True)
SCENE += [(with_("camera", {"eye": [0, 0, 300], "target": [0, 0, 0], "up": [0, 1, 0],
                            "fov_deg": v}), e) for v, e in
          [(1, OK), (170, OK), (0.99, BAD("camera.fov_deg")), (170.01, BAD("camera.fov_deg"))]]
SCENE += ranged("dti.weight", 0, 1) + ranged("dti.context", 0, 1) + ranged("dti.fa_clip", 0, 1)
SCENE += ranged("mri.weight", 0, 1) + ranged("importance_strength", 0, 1)
for member, lo, hi, lo_open in [("cutoff_deg", 0, 90, True), ("sharpness", 0, 1, True)]:
    for case, expect in ranged(member, lo, hi, lo_open):
        SCENE.append(({"dti": {"filters": [case]}},
                      expect if expect == OK else BAD("dti.filters[0]." + member)))
for case, expect in ranged("offset_mm", -1e4, 1e4):
    SCENE.append(({"clip_planes": [{}, case]},
                  expect if expect == OK else BAD("clip_planes[1].offset_mm")))
for m in ["ambient", "diffuse", "specular"]:
    SCENE += ranged("mri.shading." + m, 0, 2)
SCENE += ranged("mri.shading.shininess", 1, 256)
SCENE += [(with_("lens.radius", 0.02), OK), (with_("lens.radius", 0), BAD("lens.radius")),
          (with_("lens.radius", 4.000001), BAD("lens.radius")),
          (with_("lens.edge", -0.001), BAD("lens.edge"))]
SCENE += ranged("lens.dti_weight", 0, 1) + ranged("lens.mri_weight", 0, 1)
SCENE += ranged("lens.contour_exponent", 0.25, 16)
SCENE += ranged("quality.samples_per_voxel", 0.25, 16)
SCENE += ranged("quality.resolution_scale", 0.125, 1)
SCENE += ranged("quality.termination", 0.5, 1)
SCENE += [
    ({"lens": {"centre": [-1, 2]}}, OK),
    ({"lens": {"centre": [-1.01, 0]}}, BAD("lens.centre[0]")),
    ({"lens": {"centre": [0, 2.01]}}, BAD("lens.centre[1]")),
    ({"lens": {"centre": [0.5]}}, BAD("lens.centre")),
    ({"background": [0, 0, 0, 0]}, OK),
    ({"background": [1, 1, 1, 1]}, OK),
    ({"background": [0, 0, -0.01, 1]}, BAD("background[2]")),
    ({"background": [0, 0, 0, 1.01]}, BAD("background[3]")),
    ({"background": [0, 0, 0]}, BAD("background")),
    # wrong types
    ({"viewport": {"width": "512"}}, BAD("viewport.width")),
    ({"viewport": {"width": 512.5}}, BAD("viewport.width")),
    ({"viewport": []}, BAD("viewport")),
    ({"dti": {"enabled": "yes"}}, BAD("dti.enabled")),
    ({"dti": {"weight": True}}, BAD("dti.weight")),
    ({"dti": {"filters": "none"}}, BAD("dti.filters")),
    ({"dti": None}, BAD("dti")),
    ({"quality": {"jitter": None}}, BAD("quality.jitter")),
    ({"mri": {"shading": {"light_dir": [0, 0, "1"]}}}, BAD("mri.shading.light_dir[2]")),
    ({"camera": "default"}, BAD("camera")),
    # unknown members at every level
    ({"viewpoint": {}}, BAD("viewpoint")),
    ({"viewport": {"depth": 1}}, BAD("viewport.depth")),
    ({"camera": {"eye": [0, 0, 1], "target": [0, 0, 0], "up": [0, 1, 0], "roll": 0}},
     BAD("camera.roll")),
    ({"dti": {"colour": "rgb"}}, BAD("dti.colour")),
    ({"dti": {"transfer": {"gamma": 1}}}, BAD("dti.transfer.gamma")),
    ({"dti": {"filters": [{}, {}, {"cutoff": 30}]}}, BAD("dti.filters[2].cutoff")),
    ({"mri": {"gain": 1}}, BAD("mri.gain")),
    ({"mri": {"shading": {"gloss": 1}}}, BAD("mri.shading.gloss")),
    ({"mri": {"transfer2d": dict(tf2d(2, 2), z=[0, 1])}}, BAD("mri.transfer2d.z")),
    ({"lens": {"size": 1}}, BAD("lens.size")),
    ({"lens": {"dti_transfer": {"opacity": [[0, 1]], "x": 1}}}, BAD("lens.dti_transfer.x")),
    ({"clip_planes": [{"d": 0}]}, BAD("clip_planes[0].d")),
    ({"quality": {"speed": 1}}, BAD("quality.speed")),
    # bad enumerations (lowercase only)
    ({"dti": {"measure": "FA"}}, BAD("dti.measure")),
    ({"dti": {"filters": [{"kind": "quintic"}]}}, BAD("dti.filters[0].kind")),
    ({"mri": {"kind": "value_md"}}, BAD("mri.kind")),
    ({"compositing": "two_pass"}, BAD("compositing")),
    ({"lens": {"model": "glass"}}, BAD("lens.model")),
    ({"quality": {"preset": "ultra"}}, BAD("quality.preset")),
    ({"quality": {"solver": "jacobi"}}, BAD("quality.solver")),
    ({"quality": {"precision": "fp64"}}, BAD("quality.precision")),
    # sizes of arrays
    ({"dti": {"filters": [{}] * 9}}, BAD("dti.filters")),
    ({"clip_planes": [{}] * 7}, BAD("clip_planes")),
    ({"dti": {"transfer": {"opacity": []}}}, BAD("dti.transfer.opacity")),
    ({"dti": {"transfer": {"opacity": points(65)}}}, BAD("dti.transfer.opacity")),
    ({"dti": {"transfer": {"opacity": [[0, 0, 0]]}}}, BAD("dti.transfer.opacity[0]")),
    ({"mri": {"transfer2d": dict(tf2d(2, 2), x=[0])}}, BAD("mri.transfer2d.x")),
    ({"mri": {"transfer2d": tf2d(33, 2)}}, BAD("mri.transfer2d.x")),
    ({"camera": {"eye": [0, 0], "target": [0, 0, 0], "up": [0, 1, 0]}}, BAD("camera.eye")),
    # curve values
    ({"dti": {"transfer": {"opacity": [[1000.5, 0]]}}}, BAD("dti.transfer.opacity[0][0]")),
    ({"dti": {"transfer": {"opacity": [[0, 1.01]]}}}, BAD("dti.transfer.opacity[0][1]")),
    ({"dti": {"transfer": {"opacity": [[0, -0.01]]}}}, BAD("dti.transfer.opacity[0][1]")),
    ({"dti": {"transfer": {"brightness": [[0, 2.01]]}}}, BAD("dti.transfer.brightness[0][1]")),
    ({"mri": {"transfer2d": dict(tf2d(2, 2), opacity=[[0, 1.5], [0, 0]])}},
     BAD("mri.transfer2d.opacity[0][1]")),
    ({"mri": {"transfer2d": dict(tf2d(2, 2), y=[0, 1001])}}, BAD("mri.transfer2d.y[1]")),
    # required members
    ({"camera": {"eye": [0, 0, 300], "target": [0, 0, 0]}}, BAD("camera.up")),
    ({"mri": {"transfer2d": {"x": [0, 1], "y": [0, 1]}}}, BAD("mri.transfer2d.opacity")),
    ({"lens": {"mri_transfer": {"brightness": [[0, 1]]}}}, BAD("lens.mri_transfer.opacity")),
    ({"mri": {"enabled": True, "kind": "value_gradient"}}, BAD("mri.transfer2d")),
    ({"mri": {"enabled": True, "kind": "value_fa", "transfer2d": None}}, BAD("mri.transfer2d")),
    # the exact zero vector
    ({"dti": {"filters": [{"direction": [0, 0, 0]}]}}, BAD("dti.filters[0].direction")),
    ({"clip_planes": [{"normal": [0, 0, 0]}]}, BAD("clip_planes[0].normal")),
    ({"camera": {"eye": [0, 0, 300], "target": [0, 0, 0], "up": [0, 0, 0]}}, BAD("camera.up")),
    ({"camera": {"eye": [0, 0, 1e6 + 1], "target": [0, 0, 0], "up": [0, 1, 0]}},
     BAD("camera.eye[2]")),
    ([], BAD("scene")),
    # cross-field rules: the schema accepts, the server rejects
    ({"dti": {"transfer": {"opacity": [[0.5, 0], [0.5, 1]]}}},
     SERVER_ONLY("dti.transfer.opacity[1][0]")),
    ({"dti": {"transfer": {"brightness": [[0.5, 0], [0.2, 1]]}}},
     SERVER_ONLY("dti.transfer.brightness[1][0]")),
    ({"mri": {"transfer2d": dict(tf2d(2, 2), x=[1, 0])}}, SERVER_ONLY("mri.transfer2d.x[1]")),
    ({"mri": {"transfer2d": dict(tf2d(2, 2), opacity=[[0, 0]] * 3)}},
     SERVER_ONLY("mri.transfer2d.opacity")),
    ({"mri": {"transfer2d": dict(tf2d(2, 2), opacity=[[0, 0, 0], [0, 0, 0]])}},
     SERVER_ONLY("mri.transfer2d.opacity[0]")),
    ({"lens": {"edge": 0.3}}, SERVER_ONLY("lens.edge")),
    ({"lens": {"radius": 0.01}}, SERVER_ONLY("lens.edge")),
    ({"camera": {"eye": [1, 2, 3], "target": [1, 2, 3], "up": [0, 0, 1]}},
     SERVER_ONLY("camera.target")),
    ({"camera": {"eye": [0, 0, 300], "target": [0, 0, 0], "up": [0, 0, 1]}},
     SERVER_ONLY("camera.up")),
    ({"camera": {"eye": [0, 0, 300], "target": [0, 0, 0], "up": [0, 1e-7, 0]}},
     SERVER_ONLY("camera.up")),
    ({"dti": {"filters": [{"direction": [1e-7, 0, 0]}]}},
     SERVER_ONLY("dti.filters[0].direction")),
    ({"mri": {"shading": {"light_dir": [0, 0, 1e-8]}}}, SERVER_ONLY("mri.shading.light_dir")),
    # integers spelled as floats: JSON Schema cannot tell 512.0 from 512
    ({"viewport": {"width": 512.0}}, SERVER_ONLY("viewport.width")),
]

# ---- patches (apply_scene_patch on the default scene) --------------------------------------

QUALITY_RESET = {"quality": {"preset": "refined", "samples_per_voxel": None,
                             "resolution_scale": None, "solver": None, "precision": None,
                             "termination": None, "jitter": None, "empty_space_skipping": None}}
PATCH = [
    ({}, OK),
    (FULL, OK),
    (QUALITY_RESET, OK),
    ({"camera": None, "dti": None, "mri": None, "lens": None, "clip_planes": None}, OK),
    ({"viewport": {"width": None}, "background": None}, OK),
    ({"dti": {"transfer": {"opacity": None, "brightness": None}}}, OK),
    ({"lens": {"dti_transfer": None, "radius": None}}, OK),
    ({"camera": {"eye": [0, 0, 300], "target": [0, 0, 0], "up": [0, 1, 0], "fov_deg": None}},
     OK),
    ({"viewport": {"width": 0}}, BAD("viewport.width")),
    ({"viewport": {"height": None, "depth": None, "x": 1}}, BAD("viewport.x")),
    ({"dti": {"filters": [None]}}, BAD("dti.filters[0]")),
    ({"dti": {"filters": [{"direction": None}]}}, BAD("dti.filters[0].direction")),
    ({"clip_planes": [{"normal": [0, 0, 1], "offset_mm": None}]},
     BAD("clip_planes[0].offset_mm")),
    ({"camera": {"eye": None, "target": [0, 0, 0], "up": [0, 1, 0]}}, BAD("camera.eye")),
    ({"dti": {"transfer": {"opacity": [[0, None]]}}}, BAD("dti.transfer.opacity[0][1]")),
    ({"quality": {"preset": "fast"}}, BAD("quality.preset")),
    ([], BAD("scene")),
    # depends on the merged state: the schema accepts, the server rejects
    ({"camera": {"eye": [0, 0, 300]}}, SERVER_ONLY("camera.target")),
    ({"mri": {"enabled": True, "kind": "value_fa"}}, SERVER_ONLY("mri.transfer2d")),
    ({"mri": {"transfer2d": {"x": [0, 1]}}}, SERVER_ONLY("mri.transfer2d.y")),
    ({"lens": {"dti_transfer": {"brightness": [[0, 1]]}}},
     SERVER_ONLY("lens.dti_transfer.opacity")),
    ({"lens": {"radius": 0.01}}, SERVER_ONLY("lens.edge")),
    # a null for an unknown member removes nothing: the merge drops it before validation
    ({"viewpoint": None}, LENIENT),
    ({"dti": {"colour": None}}, LENIENT),
]

# ---- client messages (parse_client_message) ------------------------------------------------


def m(type_, **members):
    return dict(type=type_, **members)


CLIENT = [
    (m("hello", protocol=1), OK),
    (m("hello", protocol=1, client="script", token="secret", accept=["png", "jpeg"]), OK),
    (m("hello", protocol=1, token=None, accept=["jpeg"]), OK),
    (m("hello", protocol=1, accept=["png"] * 8), OK),
    (m("load", dataset="phantom"), OK),
    (m("load", dataset="phantom", seq=0, progress=True), OK),
    (m("load", dataset="x", seq=U64), OK),
    (m("update", seq=1, scene={}), OK),
    (m("update", seq=U64, scene=QUALITY_RESET), OK),
    (m("update", seq=2, scene={"camera": None, "viewport": {"width": 4096}}), OK),
    (m("render"), OK),
    (m("render", seq=0, level="interactive", encoding="jpeg", quality=1), OK),
    (m("render", level="lossless", encoding="png", quality=100), OK),
    (m("stream", enabled=False), OK),
    (m("stream", enabled=True, lossless=True, seq=9), OK),
    (m("ack", frame=1), OK),
    (m("ack", frame=U64), OK),
    ({}, BAD("type")),
    ({"type": 5}, BAD("type")),
    (m("bye"), BAD("type")),
    ([], BAD("-")),
    (m("hello"), BAD("protocol")),
    (m("hello", protocol="1"), BAD("protocol")),
    (m("hello", protocol=2), BAD("protocol")),
    (m("hello", protocol=1, client=5), BAD("client")),
    (m("hello", protocol=1, token=5), BAD("token")),
    (m("hello", protocol=1, accept=[]), BAD("accept")),
    (m("hello", protocol=1, accept="png"), BAD("accept")),
    (m("hello", protocol=1, accept=["gif"]), BAD("accept")),
    (m("hello", protocol=1, accept=["png"] * 9), BAD("accept")),
    (m("hello", protocol=1, name="x"), BAD("name")),
    (m("load"), BAD("dataset")),
    (m("load", dataset=""), BAD("dataset")),
    (m("load", dataset=5), BAD("dataset")),
    (m("load", dataset="x", seq=-1), BAD("seq")),
    (m("load", dataset="x", seq=U64 + 1), BAD("seq")),
    (m("load", dataset="x", seq="1"), BAD("seq")),
    (m("load", dataset="x", progress="yes"), BAD("progress")),
    (m("load", dataset="x", path="/etc/passwd"), BAD("path")),
    (m("update", scene={}), BAD("seq")),
    (m("update", seq=0, scene={}), BAD("seq")),
    (m("update", seq=1), BAD("scene")),
    (m("update", seq=1, scene=[]), BAD("scene")),
    (m("update", seq=1, scene={"viewport": {"width": 0}}), BAD("scene.viewport.width")),
    (m("update", seq=1, scene={"dti": {"filters": [{}] * 9}}), BAD("scene.dti.filters")),
    (m("update", seq=1, scene={}, patch={}), BAD("patch")),
    (m("render", level="best"), BAD("level")),
    (m("render", encoding="gif"), BAD("encoding")),
    (m("render", quality=0), BAD("quality")),
    (m("render", quality=101), BAD("quality")),
    (m("render", quality=50.5), BAD("quality")),
    (m("render", seq=-2), BAD("seq")),
    (m("render", format="png"), BAD("format")),
    (m("stream"), BAD("enabled")),
    (m("stream", enabled="true"), BAD("enabled")),
    (m("stream", enabled=True, lossless=1), BAD("lossless")),
    (m("stream", enabled=True, rate=10), BAD("rate")),
    (m("ack"), BAD("frame")),
    (m("ack", frame=0), BAD("frame")),
    (m("ack", frame=-1), BAD("frame")),
    (m("ack", frame="1"), BAD("frame")),
    (m("ack", frame=1, seq=1), BAD("seq")),
    # the server's state decides: the schema accepts
    (m("update", seq=1, scene={"camera": {"eye": [0, 0, 300]}}),
     SERVER_ONLY("scene.camera.target")),
    (m("update", seq=1, scene={"lens": {"edge": 1}}), SERVER_ONLY("scene.lens.edge")),
    # integers spelled as floats
    (m("hello", protocol=1.0), SERVER_ONLY("protocol")),
    (m("render", quality=50.0), SERVER_ONLY("quality")),
    (m("ack", frame=3.0), SERVER_ONLY("frame")),
    # "jpg" is an undocumented alias of "jpeg" in the C++ (encoding_from_string)
    (m("hello", protocol=1, accept=["jpg"]), LENIENT),
    (m("render", encoding="jpg"), LENIENT),
    # a null token counts as absent in the C++; null unknown members do not
    (m("hello", protocol=1, token=None), OK),
]

# ---- review sessions (client messages) ------------------------------------------------------
# Each message: a minimal and a full valid one, then every refusal of its decoder in
# protocol/src/messages.cpp. String limits are in UTF-8 bytes there and in characters in the
# schema: "é" (2 bytes) makes the SERVER_ONLY cases.

I64 = 2**63 - 1
SID = "k3p9xq7mwa"
E = "\u00e9"

SESSION_CLIENT = [
    # session_create: dataset or from_bookmark (or both: the server checks they agree)
    (m("session_create", dataset="phantom"), OK),
    (m("session_create", from_bookmark=1), OK),
    (m("session_create", seq=0, dataset="phantom", name="Tumour board", from_bookmark=I64,
       tier="small"), OK),
    (m("session_create", seq=U64, dataset="d" * 256, name="n" * 200, tier="low"), OK),
    (m("session_create", dataset="phantom", name="", tier="full"), OK),
    (m("session_create", dataset="phantom", name=E * 100), OK),
    (m("session_create"), BAD("dataset")),
    (m("session_create", name="x", tier="full", seq=1), BAD("dataset")),
    (m("session_create", dataset=""), BAD("dataset")),
    (m("session_create", dataset="d" * 257), BAD("dataset")),
    (m("session_create", dataset=5), BAD("dataset")),
    (m("session_create", dataset=None), BAD("dataset")),
    (m("session_create", dataset=None, from_bookmark=1), BAD("dataset")),
    (m("session_create", dataset="phantom", name=5), BAD("name")),
    (m("session_create", dataset="phantom", name=None), BAD("name")),
    (m("session_create", dataset="phantom", name="n" * 201), BAD("name")),
    (m("session_create", from_bookmark=0), BAD("from_bookmark")),
    (m("session_create", dataset="phantom", from_bookmark=0), BAD("from_bookmark")),
    (m("session_create", from_bookmark=-1), BAD("from_bookmark")),
    (m("session_create", from_bookmark="1"), BAD("from_bookmark")),
    (m("session_create", from_bookmark=1.5), BAD("from_bookmark")),
    (m("session_create", from_bookmark=None), BAD("from_bookmark")),
    (m("session_create", from_bookmark=I64 + 1), BAD("from_bookmark")),
    (m("session_create", dataset="phantom", tier="medium"), BAD("tier")),
    (m("session_create", dataset="phantom", tier="FULL"), BAD("tier")),
    (m("session_create", dataset="phantom", tier=0), BAD("tier")),
    (m("session_create", dataset="phantom", seq=-1), BAD("seq")),
    (m("session_create", dataset="phantom", seq="1"), BAD("seq")),
    (m("session_create", dataset="phantom", id=SID), BAD("id")),
    (m("session_create", dataset="phantom", scene={}), BAD("scene")),
    (m("session_create", dataset="phantom", name=E * 101), SERVER_ONLY("name")),
    (m("session_create", dataset=E * 129), SERVER_ONLY("dataset")),
    (m("session_create", from_bookmark=3.0), SERVER_ONLY("from_bookmark")),
    (m("session_create", dataset="phantom", seq=1.0), SERVER_ONLY("seq")),
    # session_join
    (m("session_join", id=SID), OK),
    (m("session_join", id="s" * 64, tier="small", seq=U64), OK),
    (m("session_join", id="x", tier="low", seq=0), OK),
    (m("session_join"), BAD("id")),
    (m("session_join", tier="full", seq=2), BAD("id")),
    (m("session_join", id=""), BAD("id")),
    (m("session_join", id="s" * 65), BAD("id")),
    (m("session_join", id=5), BAD("id")),
    (m("session_join", id=None), BAD("id")),
    (m("session_join", id=SID, tier="tiny"), BAD("tier")),
    (m("session_join", id=SID, tier=None), BAD("tier")),
    (m("session_join", id=SID, seq=-1), BAD("seq")),
    (m("session_join", id=SID, dataset="phantom"), BAD("dataset")),
    (m("session_join", session=SID), BAD("session")),
    (m("session_join", id=E * 33), SERVER_ONLY("id")),
    # session_leave
    (m("session_leave"), OK),
    (m("session_leave", seq=4), OK),
    (m("session_leave", seq=-1), BAD("seq")),
    (m("session_leave", seq=1.5), BAD("seq")),
    (m("session_leave", seq=None), BAD("seq")),
    (m("session_leave", id=SID), BAD("id")),
    (m("session_leave", seq=2.0), SERVER_ONLY("seq")),
    # floor: participant with grant and deny only
    (m("floor", action="request"), OK),
    (m("floor", action="cancel"), OK),
    (m("floor", action="release", seq=3), OK),
    (m("floor", action="take"), OK),
    (m("floor", action="grant", participant=2, seq=11), OK),
    (m("floor", action="deny", participant=I64, seq=0), OK),
    (m("floor"), BAD("action")),
    (m("floor", participant=2), BAD("action")),
    (m("floor", action="steal"), BAD("action")),
    (m("floor", action="Request"), BAD("action")),
    (m("floor", action=1), BAD("action")),
    (m("floor", action=None), BAD("action")),
    (m("floor", action="grant"), BAD("participant")),
    (m("floor", action="deny"), BAD("participant")),
    (m("floor", action="request", participant=2), BAD("participant")),
    (m("floor", action="cancel", participant=2), BAD("participant")),
    (m("floor", action="release", participant=2), BAD("participant")),
    (m("floor", action="take", participant=1), BAD("participant")),
    (m("floor", action="grant", participant=0), BAD("participant")),
    (m("floor", action="grant", participant=-2), BAD("participant")),
    (m("floor", action="grant", participant="2"), BAD("participant")),
    (m("floor", action="grant", participant=None), BAD("participant")),
    (m("floor", action="grant", participant=2.5), BAD("participant")),
    (m("floor", action="deny", participant=I64 + 1), BAD("participant")),
    (m("floor", action="grant", participant=2, seq=-1), BAD("seq")),
    (m("floor", action="grant", to=2), BAD("to")),
    (m("floor", action="grant", participant=2.0), SERVER_ONLY("participant")),
    # view: every member optional
    (m("view"), OK),
    (m("view", follow=False, tier="small", lossless=True, seq=3), OK),
    (m("view", follow=True), OK),
    (m("view", tier="low", lossless=False), OK),
    (m("view", follow="no"), BAD("follow")),
    (m("view", follow=0), BAD("follow")),
    (m("view", follow=None), BAD("follow")),
    (m("view", tier="huge"), BAD("tier")),
    (m("view", tier=["full"]), BAD("tier")),
    (m("view", lossless="true"), BAD("lossless")),
    (m("view", lossless=1), BAD("lossless")),
    (m("view", seq=-1), BAD("seq")),
    (m("view", camera={}), BAD("camera")),
    (m("view", enabled=True), BAD("enabled")),
    # pointer: screen or world, not both; neither hides it; no seq
    (m("pointer"), OK),
    (m("pointer", screen=[0.5, 0.5]), OK),
    (m("pointer", screen=[0, 1], label="p" * 200), OK),
    (m("pointer", screen=[1, 0.0]), OK),
    (m("pointer", world=[-1e5, 1e5, 0], label="optic chiasm"), OK),
    (m("pointer", world=[1.5, -20, 33.25]), OK),
    (m("pointer", label="only a label"), OK),
    (m("pointer", label=""), OK),
    (m("pointer", screen=[-0.01, 0.5]), BAD("screen")),
    (m("pointer", screen=[0.5, 1.01]), BAD("screen")),
    (m("pointer", screen=[0.5]), BAD("screen")),
    (m("pointer", screen=[]), BAD("screen")),
    (m("pointer", screen=[0.5, 0.5, 0.5]), BAD("screen")),
    (m("pointer", screen=["0.5", 0.5]), BAD("screen")),
    (m("pointer", screen=[True, 0]), BAD("screen")),
    (m("pointer", screen=[None, 0]), BAD("screen")),
    (m("pointer", screen={"x": 0.5, "y": 0.5}), BAD("screen")),
    (m("pointer", screen=None), BAD("screen")),
    (m("pointer", world=[0, 0]), BAD("world")),
    (m("pointer", world=[0, 0, 0, 0]), BAD("world")),
    (m("pointer", world=[0, 0, 1e5 + 1]), BAD("world")),
    (m("pointer", world=[-100000.5, 0, 0]), BAD("world")),
    (m("pointer", world=[0, "1", 0]), BAD("world")),
    (m("pointer", world=None), BAD("world")),
    (m("pointer", screen=[0.5, 0.5], world=[0, 0, 0]), BAD("world")),
    (m("pointer", label=5), BAD("label")),
    (m("pointer", label=None), BAD("label")),
    (m("pointer", label="p" * 201), BAD("label")),
    (m("pointer", seq=1), BAD("seq")),
    (m("pointer", screen=[0.5, 0.5], colour="red"), BAD("colour")),
    (m("pointer", label=E * 101), SERVER_ONLY("label")),
    # annotate: screen or world (exactly one), label 1 to 200 bytes
    (m("annotate", screen=[0.25, 0.75], label="x"), OK),
    (m("annotate", world=[10, -20, 30], label="a" * 200, seq=5), OK),
    (m("annotate", screen=[0, 0], label=E * 100, seq=0), OK),
    (m("annotate", label="x"), BAD("world")),
    (m("annotate", label="x", seq=2), BAD("world")),
    (m("annotate", screen=[0.5, 0.5]), BAD("label")),
    (m("annotate", screen=[0.5, 0.5], label=""), BAD("label")),
    (m("annotate", screen=[0.5, 0.5], label="a" * 201), BAD("label")),
    (m("annotate", screen=[0.5, 0.5], label=None), BAD("label")),
    (m("annotate", screen=[0.5, 0.5], label=["x"]), BAD("label")),
    (m("annotate", screen=[2, 0.5], label="x"), BAD("screen")),
    (m("annotate", screen=[0.5], label="x"), BAD("screen")),
    (m("annotate", world=[0, 0, -1e6], label="x"), BAD("world")),
    (m("annotate", world=[0, 0], label="x"), BAD("world")),
    (m("annotate", screen=[0.5, 0.5], world=[0, 0, 0], label="x"), BAD("world")),
    (m("annotate", screen=[0.5, 0.5], label="x", seq=-1), BAD("seq")),
    (m("annotate", screen=[0.5, 0.5], label="x", id=1), BAD("id")),
    (m("annotate", screen=[0.5, 0.5], label="x", text="y"), BAD("text")),
    (m("annotate", screen=[0.5, 0.5], label=E * 101), SERVER_ONLY("label")),
    # annotation_remove
    (m("annotation_remove", id=1), OK),
    (m("annotation_remove", id=I64, seq=8), OK),
    (m("annotation_remove"), BAD("id")),
    (m("annotation_remove", seq=8), BAD("id")),
    (m("annotation_remove", id=0), BAD("id")),
    (m("annotation_remove", id=-1), BAD("id")),
    (m("annotation_remove", id="1"), BAD("id")),
    (m("annotation_remove", id=None), BAD("id")),
    (m("annotation_remove", id=I64 + 1), BAD("id")),
    (m("annotation_remove", id=1, seq="x"), BAD("seq")),
    (m("annotation_remove", id=1, label="x"), BAD("label")),
    (m("annotation_remove", id=1.0), SERVER_ONLY("id")),
    # bookmark_save: name 1 to 200 bytes
    (m("bookmark_save", name="x"), OK),
    (m("bookmark_save", name="b" * 200, seq=12), OK),
    (m("bookmark_save", name=E * 100), OK),
    (m("bookmark_save"), BAD("name")),
    (m("bookmark_save", seq=1), BAD("name")),
    (m("bookmark_save", name=""), BAD("name")),
    (m("bookmark_save", name="b" * 201), BAD("name")),
    (m("bookmark_save", name=7), BAD("name")),
    (m("bookmark_save", name=None), BAD("name")),
    (m("bookmark_save", name="x", seq=-3), BAD("seq")),
    (m("bookmark_save", name="x", scene={}), BAD("scene")),
    (m("bookmark_save", name=E * 101), SERVER_ONLY("name")),
    # bookmark_list: both filters optional
    (m("bookmark_list"), OK),
    (m("bookmark_list", session=SID, dataset="phantom", seq=1), OK),
    (m("bookmark_list", session="s" * 64, dataset="d" * 256), OK),
    (m("bookmark_list", session=""), BAD("session")),
    (m("bookmark_list", session="s" * 65), BAD("session")),
    (m("bookmark_list", session=5), BAD("session")),
    (m("bookmark_list", session=None), BAD("session")),
    (m("bookmark_list", dataset=""), BAD("dataset")),
    (m("bookmark_list", dataset="d" * 257), BAD("dataset")),
    (m("bookmark_list", dataset=["phantom"]), BAD("dataset")),
    (m("bookmark_list", seq=-1), BAD("seq")),
    (m("bookmark_list", limit=10), BAD("limit")),
    (m("bookmark_list", session=E * 33), SERVER_ONLY("session")),
    (m("bookmark_list", dataset=E * 129), SERVER_ONLY("dataset")),
    # bookmark_restore
    (m("bookmark_restore", id=1), OK),
    (m("bookmark_restore", id=I64, seq=U64), OK),
    (m("bookmark_restore"), BAD("id")),
    (m("bookmark_restore", seq=4), BAD("id")),
    (m("bookmark_restore", id=0), BAD("id")),
    (m("bookmark_restore", id=-5), BAD("id")),
    (m("bookmark_restore", id="1"), BAD("id")),
    (m("bookmark_restore", id=None), BAD("id")),
    (m("bookmark_restore", id=1.5), BAD("id")),
    (m("bookmark_restore", id=I64 + 1), BAD("id")),
    (m("bookmark_restore", id=1, seq=-1), BAD("seq")),
    (m("bookmark_restore", id=1, name="x"), BAD("name")),
    (m("bookmark_restore", id=2.0), SERVER_ONLY("id")),
    # server message types are not client messages
    (m("session", id=SID), BAD("type")),
    (m("scene", patch={}), BAD("type")),
    (m("bookmarks", items=[]), BAD("type")),
]
CLIENT += SESSION_CLIENT

# Review-session server messages written by hand (scene_check server prints the encoders' own;
# these add the edge cases: a U64 state seq, 200 bookmarks, a patch with a null).


def participant(id_, **over):
    p = {"id": id_, "user": "dr-lee", "role": "presenter", "client": "viewer/1.0",
         "present": True, "following": True, "tier": "full", "lossless": False, "driver": False}
    p.update(over)
    return p


BOOKMARK = {"id": 17, "session": SID, "dataset": "phantom", "name": "corpus callosum",
            "created_by": "dr-lee", "created_at_ms": 1767225600000}
SERVER_OK = [
    {"type": "session", "id": SID, "name": "dr-lee's review of phantom", "dataset": "phantom",
     "created_by": "dr-lee", "you": 1, "rejoined": False,
     "participants": [participant(1, driver=True)], "floor": {"holder": 1, "requests": []},
     "scene": {}, "state_seq": 0, "annotations": [],
     "limits": {"max_participants": 64, "rejoin_grace_s": 30.0, "max_detached": 4}},
    {"type": "session", "id": SID, "name": "Tumour board", "dataset": "phantom",
     "created_by": "dr-lee", "you": 3, "rejoined": True,
     "participants": [participant(1, driver=True),
                      participant(2, user="b", role="viewer", client="", present=False),
                      participant(3, role="admin", following=False, tier="small",
                                  lossless=True)],
     "floor": {"holder": None, "requests": [3, 2]}, "scene": FULL, "state_seq": U64,
     "annotations": [{"screen": [0.25, 0.75], "id": 1, "by": 2, "user": "b", "label": "here"},
                     {"world": [10.5, -20, 30], "id": 4, "by": 1, "user": "dr-lee",
                      "label": "a" * 200}],
     "limits": {"max_participants": 64, "rejoin_grace_s": 0.5, "max_detached": 0},
     "from_bookmark": 17, "seq": 5},
    {"type": "participant", "session": SID, "event": "joined", "participant": participant(2)},
    *({"type": "participant", "session": SID, "event": e,
       "participant": participant(2, present=e != "away")}
      for e in ["left", "away", "back", "changed"]),
    {"type": "floor_state", "session": SID, "event": "granted", "by": 1, "to": 1,
     "floor": {"holder": 1, "requests": []}},
    {"type": "floor_state", "session": SID, "event": "requested", "by": 2, "subject": 2,
     "floor": {"holder": 1, "requests": [2]}},
    {"type": "floor_state", "session": SID, "event": "released", "by": 1, "from": 1,
     "floor": {"holder": None, "requests": []}},
    {"type": "floor_state", "session": SID, "event": "handed_over", "by": 1, "from": 1, "to": 2,
     "floor": {"holder": 2, "requests": []}},
    *({"type": "floor_state", "session": SID, "event": e, "by": 3,
       "floor": {"holder": 3, "requests": [2]}} for e in ["cancelled", "taken", "denied"]),
    {"type": "scene", "session": SID, "by": 1, "state_seq": 7,
     "patch": {"camera": {"eye": [0, 0, 300]}}},
    # the patch is sent on as the driver wrote it (a null for an unknown member included)
    {"type": "scene", "session": SID, "by": 1, "state_seq": 8, "patch": {"viewpoint": None}},
    {"type": "scene", "session": SID, "by": 2, "state_seq": 8, "restored": 17, "scene": FULL},
    {"type": "scene", "session": SID, "by": 2, "state_seq": 0, "restored": 17, "scene": {},
     "seq": 9},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": True,
     "screen": [0.5, 0.5]},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": True,
     "world": [1, 2, 3], "label": "optic chiasm"},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": False},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": False, "label": "x"},
    {"type": "annotation", "session": SID, "screen": [0, 1], "id": 1, "by": 2, "user": "b",
     "label": "here"},
    {"type": "annotation", "session": SID, "world": [0, 0, 0], "id": 2, "by": 2, "user": "b",
     "label": "there", "seq": 4},
    {"type": "annotation_removed", "session": SID, "id": 1, "by": 1},
    {"type": "annotation_removed", "session": SID, "id": 1, "by": 1, "seq": 0},
    {"type": "bookmark", "session": SID, "bookmark": BOOKMARK},
    {"type": "bookmark", "session": SID, "bookmark": BOOKMARK, "seq": 12},
    {"type": "bookmarks", "items": []},
    {"type": "bookmarks", "items": [BOOKMARK] * 200, "seq": 3},
    {"type": "session_left", "session": SID},
    {"type": "session_left", "session": SID, "seq": 2},
]

# Server messages the schema must reject (the C++ side has no validator for them).
SERVER_BAD = [
    {"type": "error", "code": "unauthorized", "message": "x", "fatal": False},
    {"type": "error", "code": "bad_field", "message": "x", "fatal": True},
    {"type": "error", "code": "no_such_code", "message": "x", "fatal": False},
    {"type": "shutdown", "reason": "x"},
    {"type": "progress", "dataset": "x", "stage": "think", "fraction": 0.5},
    {"type": "progress", "dataset": "x", "stage": "fit", "fraction": 1.5},
    # review sessions
    dict(SERVER_OK[0], scene=None),
    {k: v for k, v in SERVER_OK[0].items() if k != "limits"},
    dict(SERVER_OK[0], you=0),
    dict(SERVER_OK[0], floor={"holder": "1", "requests": []}),
    dict(SERVER_OK[0], floor={"holder": 1}),
    dict(SERVER_OK[0], participants=[participant(1, role="guest")]),
    dict(SERVER_OK[0], participants=[participant(1, tier="medium")]),
    dict(SERVER_OK[0], participants=[{k: v for k, v in participant(1).items() if k != "driver"}]),
    dict(SERVER_OK[0], annotations=[{"id": 1, "by": 2, "user": "b", "label": "no place"}]),
    dict(SERVER_OK[0], scene={"viewport": {"width": 0}}),
    {"type": "participant", "session": SID, "event": "kicked", "participant": participant(2)},
    {"type": "participant", "session": SID, "event": "joined"},
    {"type": "floor_state", "session": SID, "event": "stolen", "by": 1,
     "floor": {"holder": 1, "requests": []}},
    {"type": "floor_state", "session": SID, "event": "granted", "by": 1, "to": 1},
    {"type": "scene", "session": SID, "by": 1, "state_seq": 7},
    {"type": "scene", "session": SID, "by": 1, "state_seq": 7, "patch": {}, "restored": 17,
     "scene": {}},
    {"type": "scene", "session": SID, "by": 1, "state_seq": 7, "patch": {}, "seq": 1},
    {"type": "scene", "session": SID, "by": 1, "state_seq": 7, "restored": 17},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": True},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": False,
     "screen": [0.5, 0.5]},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": True,
     "screen": [0.5, 0.5], "world": [0, 0, 0]},
    {"type": "pointer", "session": SID, "from": 2, "user": "b", "visible": True,
     "screen": [0.5, 0.5], "label": ""},
    {"type": "annotation", "session": SID, "id": 1, "by": 2, "user": "b", "label": "x"},
    {"type": "annotation", "session": SID, "screen": [0, 1], "id": 1, "by": 2, "user": "b",
     "label": ""},
    {"type": "annotation_removed", "session": SID, "id": 0, "by": 1},
    {"type": "bookmark", "session": SID, "bookmark": dict(BOOKMARK, id=0)},
    {"type": "bookmark", "session": SID,
     "bookmark": {k: v for k, v in BOOKMARK.items() if k != "created_at_ms"}},
    {"type": "bookmarks", "items": [BOOKMARK] * 201},
    {"type": "bookmarks"},
    {"type": "session_left"},
    {"type": "session_left", "session": SID, "reason": "x"},
]


class Failures:
    def __init__(self):
        self.items = []

    def add(self, text):
        self.items.append(text)
        print("FAIL: " + text)


def run_check(exe, mode, docs):
    lines = "".join(json.dumps(d) + "\n" for d in docs)
    out = subprocess.run([exe, mode], input=lines, capture_output=True, text=True, check=True)
    results = out.stdout.splitlines()
    assert len(results) == len(docs), (mode, len(results), len(docs))
    return results


def schema_errors(validator, doc):
    return [e.message for e in validator.iter_errors(doc)]


def agree(fails, name, validator, exe, mode, corpus):
    """Runs the corpus through the schema and scene_check; returns the counts per pattern."""
    results = run_check(exe, mode, [d for d, _ in corpus])
    counts = {}
    for (doc, (pattern, field)), cpp in zip(corpus, results):
        counts[pattern] = counts.get(pattern, 0) + 1
        errs = schema_errors(validator, doc)
        schema_ok = not errs
        cpp_ok = cpp == "ok"
        cpp_field = cpp.split()[1] if not cpp_ok else None
        want_schema, want_cpp = {"ok": (True, True), "bad": (False, False),
                                 "server_only": (True, False), "lenient": (False, True)}[pattern]
        text = json.dumps(doc)
        if schema_ok != want_schema:
            fails.add(f"{name}: schema {'accepts' if schema_ok else 'rejects'} ({pattern}) "
                      f"{text} {errs[:2]}")
        if cpp_ok != want_cpp:
            fails.add(f"{name}: scene_check says '{cpp}' ({pattern}) {text}")
        elif field is not None and not cpp_ok and cpp_field != field:
            fails.add(f"{name}: scene_check names {cpp_field}, expected {field}: {text}")
    return counts


def json_examples(markdown):
    """The ```json blocks of PROTOCOL.md; "[...]" (an elided array) becomes [0, 0, 0]."""
    blocks = re.findall(r"```json\n(.*?)```", markdown, re.S)
    return [json.loads(b.replace("[...]", "[0, 0, 0]")) for b in blocks]


def has_null(v):
    if v is None:
        return True
    if isinstance(v, dict):
        return any(has_null(x) for x in v.values())
    if isinstance(v, list):
        return any(has_null(x) for x in v)
    return False


def header_error_codes(header):
    body = header[header.index("#define TC_PROTOCOL_ERRORS(X)"):]
    body = body[:body.index("\n\n")]
    items = re.findall(r"X\((\w+),\s*(true|false),", body)
    return [c for c, _ in items], [c for c, f in items if f == "true"]


def header_client_types(header):
    body = header[header.index("#define TC_CLIENT_MESSAGES(X)"):]
    body = body[:body.index("\n\n")]
    return re.findall(r"X\((\w+),\s*\w+\)", body)


def header_server_types(header):
    body = header[header.index("#define TC_SERVER_MESSAGES(X)"):]
    body = body[:body.index("\n\n")]
    return re.findall(r"X\((\w+),\s*\w+\)", body)


def def_types(schema, union):
    """The "type" consts of the messages listed in $defs[union], in order."""
    defs = schema["$defs"]
    return [defs[r["$ref"].split("/")[-1]]["properties"]["type"]["const"]
            for r in defs[union]["oneOf"]]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene-check", required=True)
    ap.add_argument("--protocol-dir", required=True, type=pathlib.Path)
    args = ap.parse_args()
    pdir = args.protocol_dir
    fails = Failures()

    # (a) both schemas are valid draft 2020-12 schemas
    scene_schema = json.loads((pdir / "scene.schema.json").read_text())
    msg_schema = json.loads((pdir / "messages.schema.json").read_text())
    for s in (scene_schema, msg_schema):
        Draft202012Validator.check_schema(s)
        if s.get("$schema") != "https://json-schema.org/draft/2020-12/schema":
            fails.add(f"{s.get('$id')}: $schema is not draft 2020-12")
    store = {scene_schema["$id"]: scene_schema, msg_schema["$id"]: msg_schema}

    def validator(schema_id, pointer):
        wrapper = {"$schema": "https://json-schema.org/draft/2020-12/schema",
                   "$ref": schema_id + pointer}
        resolver = jsonschema.RefResolver("urn:tensorcast:schema-test", wrapper, store=store)
        return Draft202012Validator(wrapper, resolver=resolver)

    scene_v = validator(scene_schema["$id"], "")
    patch_v = validator(scene_schema["$id"], "#/$defs/patch")
    msg_v = validator(msg_schema["$id"], "")
    client_v = validator(msg_schema["$id"], "#/$defs/client_message")
    server_v = validator(msg_schema["$id"], "#/$defs/server_message")

    # (b) every json example of PROTOCOL.md
    examples = json_examples((pdir / "PROTOCOL.md").read_text())
    client_types = set(def_types(msg_schema, "client_message"))
    server_types = set(def_types(msg_schema, "server_message"))
    n_scene = n_msg = 0
    for ex in examples:
        text = json.dumps(ex)[:80]
        if "type" in ex:
            n_msg += 1
            for e in schema_errors(msg_v, ex)[:2]:
                fails.add(f"PROTOCOL.md example {text}: {e}")
            # a type both sides use (pointer) is a client example when it is a valid one
            if ex["type"] in client_types and (ex["type"] not in server_types or
                                               not schema_errors(client_v, ex)):
                [r] = run_check(args.scene_check, "client", [ex])
                if r != "ok":
                    fails.add(f"PROTOCOL.md example {text}: scene_check says {r}")
        else:
            n_scene += 1
            # Examples with nulls are patches; the others are documents (and patches too).
            targets = [("patch", patch_v)] + ([] if has_null(ex) else [("scene", scene_v)])
            for mode, v in targets:
                for e in schema_errors(v, ex)[:2]:
                    fails.add(f"PROTOCOL.md {mode} example {text}: {e}")
                [r] = run_check(args.scene_check, mode, [ex])
                if r != "ok":
                    fails.add(f"PROTOCOL.md {mode} example {text}: scene_check says {r}")
    if n_scene < 4 or n_msg < 5:
        fails.add(f"PROTOCOL.md: found only {n_scene} scene and {n_msg} message examples")

    # (c) scene documents and patches, (d) client messages
    counts = {
        "scene": agree(fails, "scene", scene_v, args.scene_check, "scene", SCENE),
        "patch": agree(fails, "patch", patch_v, args.scene_check, "patch", PATCH),
        "client": agree(fails, "client", client_v, args.scene_check, "client", CLIENT),
    }

    # every message the schema accepts is one of exactly one direction (the root's oneOf)
    for doc, (pattern, _) in CLIENT:
        if pattern in ("ok", "server_only") and schema_errors(msg_v, doc):
            fails.add(f"client: the root schema rejects {json.dumps(doc)[:80]} "
                      f"{schema_errors(msg_v, doc)[:2]}")

    # every client message of the header is in the schema and in the corpus, accepted and
    # refused
    header = (pdir / "include/tensorcast/protocol/messages.hpp").read_text()
    header_server_messages = (pdir / "include/tensorcast/protocol/server_messages.hpp").read_text()
    header_types = header_client_types(header)
    if def_types(msg_schema, "client_message") != header_types:
        fails.add(f"client_message {def_types(msg_schema, 'client_message')} != header "
                  f"TC_CLIENT_MESSAGES {header_types}")
    for type_ in header_types:
        seen = {pattern for doc, (pattern, _) in CLIENT
                if isinstance(doc, dict) and doc.get("type") == type_}
        if not {"ok", "bad"} <= seen:
            fails.add(f"client corpus: {type_} has cases {sorted(seen)}, needs ok and bad")

    # server messages as the C++ encoders write them
    server_docs = [json.loads(line) for line in subprocess.run(
        [args.scene_check, "server"], capture_output=True, text=True,
        check=True).stdout.splitlines()]
    for doc in server_docs:
        for e in schema_errors(server_v, doc)[:2]:
            fails.add(f"server message {json.dumps(doc)[:80]}: {e}")
    # review-session server messages in the shapes the server writes them
    for doc in SERVER_OK:
        for e in schema_errors(server_v, doc)[:2]:
            fails.add(f"server message {json.dumps(doc)[:80]}: {e}")
        for e in schema_errors(msg_v, doc)[:1]:
            fails.add(f"server message {json.dumps(doc)[:80]} (root schema): {e}")
    missing = server_types - {d["type"] for d in server_docs}
    if missing:
        fails.add(f"server messages the encoders never wrote: {sorted(missing)}")
    header_server = header_server_types(header_server_messages)
    if set(header_server) != server_types:
        fails.add(f"schema server_message types {sorted(server_types)} != "
                  f"TC_SERVER_MESSAGES {sorted(header_server)}")
    # the client's decoder and the encoder give every message back unchanged
    round_trips = server_docs + SERVER_OK
    for doc, out in zip(round_trips, run_check(args.scene_check, "decode", round_trips)):
        if out.startswith("error ") or json.loads(out) != doc:
            fails.add(f"decode then encode of {json.dumps(doc)[:120]} gave {out[:200]}")
    for doc in SERVER_BAD:
        if not schema_errors(server_v, doc):
            fails.add(f"server message schema accepts {json.dumps(doc)[:200]}")

    # (e) the error codes equal the C++ list, and fatal is true exactly for the fatal ones
    codes, fatal = header_error_codes(header)
    err = msg_schema["$defs"]["error"]
    if err["properties"]["code"]["enum"] != codes:
        fails.add(f"error code enum {err['properties']['code']['enum']} != header {codes}")
    if err["if"]["properties"]["code"]["enum"] != fatal:
        fails.add(f"fatal codes {err['if']['properties']['code']['enum']} != header {fatal}")
    emitted = {d["code"] for d in server_docs if d["type"] == "error"}
    if emitted != set(codes):
        fails.add(f"scene_check server emitted codes {sorted(emitted)}, header {codes}")

    total = sum(sum(c.values()) for c in counts.values())
    print(f"PROTOCOL.md examples: {n_scene} scene, {n_msg} messages")
    for k, c in counts.items():
        print(f"{k}: {sum(c.values())} cases {dict(sorted(c.items()))}")
    print(f"corpus: {total} cases; server messages: {len(server_docs)} encoded, "
          f"{len(SERVER_OK)} session samples, {len(SERVER_BAD)} rejected")
    if fails.items:
        print(f"{len(fails.items)} disagreement(s)")
        return 1
    print("schemas and C++ agree")
    return 0


if __name__ == "__main__":
    sys.exit(main())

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

# Server messages the schema must reject (the C++ side has no validator for them).
SERVER_BAD = [
    {"type": "error", "code": "unauthorized", "message": "x", "fatal": False},
    {"type": "error", "code": "bad_field", "message": "x", "fatal": True},
    {"type": "error", "code": "no_such_code", "message": "x", "fatal": False},
    {"type": "shutdown", "reason": "x"},
    {"type": "progress", "dataset": "x", "stage": "think", "fraction": 0.5},
    {"type": "progress", "dataset": "x", "stage": "fit", "fraction": 1.5},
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
    client_types = {"hello", "load", "update", "render", "stream", "ack"}
    n_scene = n_msg = 0
    for ex in examples:
        text = json.dumps(ex)[:80]
        if "type" in ex:
            n_msg += 1
            for e in schema_errors(msg_v, ex)[:2]:
                fails.add(f"PROTOCOL.md example {text}: {e}")
            if ex["type"] in client_types:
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

    # server messages as the C++ encoders write them
    server_docs = [json.loads(line) for line in subprocess.run(
        [args.scene_check, "server"], capture_output=True, text=True,
        check=True).stdout.splitlines()]
    for doc in server_docs:
        for e in schema_errors(server_v, doc)[:2]:
            fails.add(f"server message {json.dumps(doc)[:80]}: {e}")
    for doc in SERVER_BAD:
        if not schema_errors(server_v, doc):
            fails.add(f"server message schema accepts {json.dumps(doc)}")

    # (e) the error codes equal the C++ list, and fatal is true exactly for the fatal ones
    header = (pdir / "include/tensorcast/protocol/messages.hpp").read_text()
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
          f"{len(SERVER_BAD)} rejected")
    if fails.items:
        print(f"{len(fails.items)} disagreement(s)")
        return 1
    print("schemas and C++ agree")
    return 0


if __name__ == "__main__":
    sys.exit(main())

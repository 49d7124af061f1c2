// libFuzzer target: scene merge patches (protocol::apply_scene_patch) and scene validation
// (scene_from_json, scene_to_json) on a valid scene document chosen by the input.
//
// Input: byte 0 = E | C << 3 (E = input[0] & 7: number of base edits, at most kEdits' size;
// C: canonicalise the base), then E bytes each choosing one of kEdits, then the patch (JSON
// text, the rest). The base document is default_scene_json() with the chosen edits merged in
// order, each kept only if the document still validates; with C set it is then replaced by
// scene_to_json of its scene (the canonical form). A patch that is not JSON, or nests deeper
// than an update's scene can (the server refuses messages over kMaxJsonDepth), is skipped.
//
// Invariants (RFC 7396 merge patches are idempotent: merging the same patch twice gives what
// merging it once gives, since every member it names is replaced by the patch's (merged)
// value or removed, whatever was there):
//   accepted: the result validates again (scene_from_json) to the same scene; applying the
//     same patch to the result is accepted and changes nothing; the scene's canonical JSON
//     (scene_to_json) validates to a scene with the same canonical JSON;
//   refused: the error names a field and has a message, and the document is unchanged.

#include <algorithm>
#include <array>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <string>
#include <string_view>

#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace {

using nlohmann::json;
namespace tp = tc::protocol;

// Valid patches of the default scene, from tests/protocol/schema_test.py's complete document
// and PROTOCOL.md's examples. Some combinations are refused (a lens edge over another edit's
// radius, ...): such an edit is skipped.
constexpr std::array<std::string_view, 16> kEdits = {
    R"({"camera":{"eye":[0,-300,0],"target":[0,0,0],"up":[0,0,1],"fov_deg":40}})",
    R"({"viewport":{"width":640,"height":480}})",
    R"({"background":[0.1,0.2,0.3,1]})",
    R"({"dti":{"measure":"md","transfer":{"opacity":[[0.0005,0],[0.001,0.5]],)"
    R"("brightness":[[0,1],[1,2]]},"weight":0.5}})",
    R"({"dti":{"filters":[{"direction":[1,0,0],"cutoff_deg":30},{"direction":[0,1,0],)"
    R"("hide":true,"mirrored":true,"kind":"degree9","sharpness":0.25}],"context":0.1,)"
    R"("fa_clip":0.2}})",
    R"({"mri":{"enabled":true,"kind":"value_gradient","transfer2d":{"x":[0,1],)"
    R"("y":[0,0.5,1],"opacity":[[0,1],[0.5,0.5],[1,0]]}}})",
    R"({"mri":{"shading":{"enabled":true,"headlight":false,"light_dir":[0,1,1],)"
    R"("ambient":0.3,"diffuse":0.7,"specular":0.2,"shininess":32}}})",
    R"({"compositing":"importance","importance_strength":0.8})",
    R"({"lens":{"enabled":true,"centre":[0.4,0.6],"radius":0.3,"edge":0.05,)"
    R"("model":"contour","dti_weight":1,"mri_weight":0.5,)"
    R"("dti_transfer":{"opacity":[[0.2,0],[0.6,1]]},"contour_exponent":4}})",
    R"({"lens":{"mri_transfer":{"opacity":[[0,0],[1,1]],"brightness":[[0,1]]},)"
    R"("mri_transfer2d":{"x":[0,1],"y":[0,1],"opacity":[[0,0],[1,1]]}}})",
    R"({"clip_planes":[{"normal":[0,0,1],"offset_mm":10},{"normal":[1,1,0],"offset_mm":-5}]})",
    R"({"quality":{"preset":"refined","samples_per_voxel":3,"resolution_scale":0.5,)"
    R"("solver":"hasan","precision":"fp32","termination":0.98,"jitter":false}})",
    R"({"quality":{"preset":"interactive"}})",
    R"({"mri":{"enabled":true,"kind":"value_fa","transfer2d":{"x":[0,0.5,1],"y":[0,1],)"
    R"("opacity":[[0,0.5,1],[1,0.5,0]]}}})",
    R"({"camera":null,"lens":{"dti_transfer":null,"radius":0.1,"edge":0}})",
    R"({"dti":{"enabled":false},"mri":{"enabled":true,"weight":0.7,)"
    R"("transfer":{"opacity":[[0.1,0],[0.9,0.3]]}}})",
};

[[noreturn]] void broken(const char* what, const json& doc, const json& patch,
                         const std::string& detail = {}) {
    std::fprintf(stderr,
                 "fuzz_scene_patch: invariant broken: %s\n  document: %s\n  patch: %s\n  %s\n",
                 what, doc.dump().c_str(), patch.dump().c_str(), detail.c_str());
    std::abort();
}

const std::array<json, kEdits.size()>& edits() {
    static const std::array<json, kEdits.size()> parsed = [] {
        std::array<json, kEdits.size()> a;
        for (std::size_t i = 0; i < kEdits.size(); ++i) {
            a[i] = json::parse(kEdits[i]);
            if (!tp::apply_scene_patch(tp::default_scene_json(), a[i]))
                broken("a base edit is not valid on the default scene", {}, a[i]);
        }
        return a;
    }();
    return parsed;
}

json base_document(const std::uint8_t* choices, std::size_t n, bool canonical) {
    static const json fresh = tp::default_scene_json();
    json doc = fresh;
    for (std::size_t i = 0; i < n; ++i) {
        if (auto r = tp::apply_scene_patch(doc, edits()[choices[i] % kEdits.size()]))
            doc = std::move(r->doc);
    }
    if (canonical) {
        auto s = tp::scene_from_json(doc);
        if (!s)
            broken("the base document does not validate", doc, {}, s.error().field);
        doc = tp::scene_to_json(*s);
    }
    return doc;
}

void check(const json& doc, const json& patch) {
    const json before = doc;
    auto r = tp::apply_scene_patch(doc, patch);
    if (!r) {
        // (An unknown member is named as it is spelled: the member "" gives the field "".)
        if ((r.error().field.empty() && r.error().message != "unknown field") ||
            r.error().message.empty())
            broken("a refusal names no field", doc, patch, r.error().message);
        if (doc != before)
            broken("a refused patch changed the document", before, patch);
        return;
    }
    const json canonical = tp::scene_to_json(r->scene);

    auto again = tp::scene_from_json(r->doc);
    if (!again)
        broken("the patched document does not validate again", r->doc, patch,
               again.error().field + ": " + again.error().message);
    if (tp::scene_to_json(*again) != canonical)
        broken("the patched document validates to another scene", r->doc, patch);

    auto twice = tp::apply_scene_patch(r->doc, patch);
    if (!twice)
        broken("re-applying an accepted patch is refused", r->doc, patch,
               twice.error().field + ": " + twice.error().message);
    if (twice->doc != r->doc)
        broken("re-applying an accepted patch changes the document", r->doc, patch,
               twice->doc.dump());

    auto from_canonical = tp::scene_from_json(canonical);
    if (!from_canonical)
        broken("scene_to_json of an accepted scene does not validate", r->doc, patch,
               canonical.dump() + "\n  " + from_canonical.error().field + ": " +
                   from_canonical.error().message);
    if (tp::scene_to_json(*from_canonical) != canonical)
        broken("scene_to_json is not a fixed point", r->doc, patch, canonical.dump());
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
    if (size < 1)
        return 0;
    const std::size_t n = std::min<std::size_t>(data[0] & 7u, size - 1);
    const bool canonical = (data[0] & 8u) != 0;
    const std::string_view text(reinterpret_cast<const char*>(data + 1 + n), size - 1 - n);
    // The scene of an update message is one level below the message.
    if (tp::json_nesting_depth(text) > tp::kMaxJsonDepth - 1)
        return 0;
    const json patch = json::parse(text, nullptr, /*allow_exceptions=*/false);
    if (patch.is_discarded())
        return 0;
    try {
        check(base_document(data + 1, n, canonical), patch);
    } catch (const std::exception& e) {
        broken("an exception escaped", {}, patch, e.what());
    }
    return 0;
}

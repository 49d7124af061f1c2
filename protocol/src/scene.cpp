#include "tensorcast/protocol/scene.hpp"
#include "tensorcast/protocol/messages.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <charconv>
#include <cmath>
#include <span>
#include <utility>

#include <glm/geometric.hpp>

// Returns the error of an expected<..., FieldError> expression from the enclosing function.
#define TC_TRY(expr)                                        \
    do {                                                    \
        if (auto tc_try_result_ = (expr); !tc_try_result_)  \
            return std::unexpected(tc_try_result_.error()); \
    } while (false)

namespace tc::protocol {
namespace {

using nlohmann::json;
using Result = std::expected<void, FieldError>;

std::unexpected<FieldError> fail(std::string field, std::string message) {
    return std::unexpected(FieldError{std::move(field), std::move(message)});
}

std::string join(const std::string& parent, const char* name) {
    return parent.empty() ? std::string(name) : parent + "." + name;
}

std::string item(const std::string& path, std::size_t i) {
    return fmt::format("{}[{}]", path, i);
}

/// Rejects members of `obj` not in `allowed`.
Result only_fields(const json& obj, const std::string& path,
                   std::initializer_list<const char*> allowed) {
    for (const auto& [key, value] : obj.items()) {
        bool known = false;
        for (const char* name : allowed) {
            known = known || key == name;
        }
        if (!known) {
            // The empty name as `""`: an empty field would name nothing (finding 5).
            const std::string name =
                key.empty() ? std::string("\"\"") : truncate_utf8(key, kMaxEchoedNameBytes);
            return fail(path.empty() ? name : path + "." + name, "unknown field");
        }
    }
    return {};
}

/// A closed interval, or half-open (lo, hi] when `lo_open`.
struct Range {
    double lo;
    double hi;
    bool lo_open = false;
};

std::expected<float, FieldError> number(const json& v, const std::string& path, Range r) {
    if (!v.is_number()) {
        return fail(path, "must be a number");
    }
    const double d = v.get<double>();
    // The range is checked on the float that is kept too: a positive value below the smallest
    // float becomes 0, which an open range (0, hi] excludes.
    const float f = std::isfinite(d) && std::abs(d) <= 3.0e38 ? static_cast<float>(d) : 0.0f;
    if (!std::isfinite(d) || d < r.lo || d > r.hi || (r.lo_open && d <= r.lo) ||
        (r.lo_open && static_cast<double>(f) <= r.lo)) {
        return fail(path, fmt::format("must be a finite number in {}{}, {}]", r.lo_open ? "(" : "[",
                                      r.lo, r.hi));
    }
    return f;
}

std::expected<float, FieldError> number(const json& v, const std::string& path, double lo,
                                        double hi) {
    return number(v, path, Range{lo, hi});
}

std::expected<int, FieldError> integer(const json& v, const std::string& path, int lo, int hi) {
    if (!v.is_number_integer() && !v.is_number_unsigned()) {
        return fail(path, "must be an integer");
    }
    // Compare as double: a huge unsigned value must not wrap into range.
    const double d = v.get<double>();
    if (d < lo || d > hi) {
        return fail(path, fmt::format("must be an integer in [{}, {}]", lo, hi));
    }
    return v.get<int>();
}

std::expected<glm::vec3, FieldError> vec3(const json& v, const std::string& path) {
    if (!v.is_array() || v.size() != 3) {
        return fail(path, "must be an array of 3 numbers");
    }
    glm::vec3 out;
    for (int i = 0; i < 3; ++i) {
        auto c = number(v[static_cast<size_t>(i)], fmt::format("{}[{}]", path, i), -1e6, 1e6);
        if (!c) {
            return std::unexpected(c.error());
        }
        out[i] = *c;
    }
    return out;
}

/// A non-zero vector, normalised (left as given when it is unit length already, so that a
/// serialised scene reads back exactly).
std::expected<glm::vec3, FieldError> direction(const json& v, const std::string& path) {
    auto d = vec3(v, path);
    if (!d) {
        return d;
    }
    const float len = glm::length(*d);
    if (!(len > 1e-6f)) {
        return fail(path, "must not be the zero vector");
    }
    if (std::abs(len - 1.0f) > 1e-6f) {
        *d /= len;
    }
    return d;
}

// ---- enum names ----------------------------------------------------------------------------

template <class E>
struct Named {
    E value;
    std::string_view name;
};

constexpr Named<Measure> kMeasures[] = {{Measure::fa, "fa"}, {Measure::ra, "ra"},
                                        {Measure::cl, "cl"}, {Measure::cp, "cp"},
                                        {Measure::cs, "cs"}, {Measure::md, "md"}};
constexpr Named<SmoothStepKind> kSmoothSteps[] = {{SmoothStepKind::cubic, "cubic"},
                                                  {SmoothStepKind::degree9, "degree9"}};
constexpr Named<MriTransferKind> kMriKinds[] = {
    {MriTransferKind::value, "value"},
    {MriTransferKind::value_fa, "value_fa"},
    {MriTransferKind::value_gradient, "value_gradient"}};
constexpr Named<Compositing> kCompositings[] = {{Compositing::single_pass, "single_pass"},
                                                {Compositing::importance, "importance"}};
constexpr Named<LensModel> kLensModels[] = {{LensModel::weights, "weights"},
                                            {LensModel::contour, "contour"}};
constexpr Named<Solver> kSolvers[] = {
    {Solver::robust, "robust"}, {Solver::hasan, "hasan"}, {Solver::fast, "fast"}};
constexpr Named<Precision> kPrecisions[] = {{Precision::fp32, "fp32"}, {Precision::fp16, "fp16"}};
constexpr Named<Preset> kPresets[] = {{Preset::interactive, "interactive"},
                                      {Preset::balanced, "balanced"},
                                      {Preset::refined, "refined"},
                                      {Preset::reference, "reference"}};

template <class E>
std::string_view name_of(std::span<const Named<E>> names, E value) {
    for (const auto& n : names) {
        if (n.value == value) {
            return n.name;
        }
    }
    return names.front().name;
}

template <class E>
std::optional<E> value_of(std::span<const Named<E>> names, std::string_view name) {
    for (const auto& n : names) {
        if (n.name == name) {
            return n.value;
        }
    }
    return std::nullopt;
}

template <class E>
std::expected<E, FieldError> enum_value(const json& v, const std::string& path,
                                        std::span<const Named<E>> names) {
    std::optional<E> e;
    if (v.is_string()) {
        e = value_of(names, v.get_ref<const std::string&>());
    }
    if (!e) {
        std::string list;
        for (const auto& n : names) {
            list += list.empty() ? "" : ", ";
            list += fmt::format("\"{}\"", n.name);
        }
        return fail(path, "must be one of " + list);
    }
    return *e;
}

// ---- reading members of an object ----------------------------------------------------------

/// An object being read: finds members and names their paths.
struct Fields {
    const json& obj;
    std::string path;

    const json* find(const char* key) const {
        auto it = obj.find(key);
        return it == obj.end() ? nullptr : &*it;
    }
    /// As `find`, but a null member counts as absent.
    const json* find_non_null(const char* key) const {
        const json* v = find(key);
        return v && !v->is_null() ? v : nullptr;
    }
    std::string at(const char* key) const { return join(path, key); }
};

/// Checks that `v` is an object with only `allowed` members.
std::expected<Fields, FieldError> object(const json& v, std::string path,
                                         std::initializer_list<const char*> allowed) {
    if (!v.is_object()) {
        return fail(path, "must be an object");
    }
    TC_TRY(only_fields(v, path, allowed));
    return Fields{v, std::move(path)};
}

Result opt_number(const Fields& f, const char* key, Range r, float& out) {
    if (const json* v = f.find(key)) {
        auto n = number(*v, f.at(key), r);
        if (!n)
            return std::unexpected(n.error());
        out = *n;
    }
    return {};
}

Result opt_bool(const Fields& f, const char* key, bool& out) {
    if (const json* v = f.find(key)) {
        if (!v->is_boolean())
            return fail(f.at(key), "must be true or false");
        out = v->get<bool>();
    }
    return {};
}

template <class E>
Result opt_enum(const Fields& f, const char* key, std::span<const Named<E>> names, E& out) {
    if (const json* v = f.find(key)) {
        auto e = enum_value(*v, f.at(key), names);
        if (!e)
            return std::unexpected(e.error());
        out = *e;
    }
    return {};
}

Result opt_direction(const Fields& f, const char* key, glm::vec3& out) {
    if (const json* v = f.find(key)) {
        auto d = direction(*v, f.at(key));
        if (!d)
            return std::unexpected(d.error());
        out = *d;
    }
    return {};
}

// ---- the parts of a scene ------------------------------------------------------------------

constexpr Range kUnit{0.0, 1.0};
constexpr double kMaxTfX = 1e3;

std::expected<Camera, FieldError> camera_from_json(const json& v, const std::string& path) {
    if (!v.is_object()) {
        return fail(path, "must be an object or null");
    }
    if (auto ok = only_fields(v, path, {"eye", "target", "up", "fov_deg"}); !ok) {
        return std::unexpected(ok.error());
    }
    for (const char* required : {"eye", "target", "up"}) {
        if (!v.contains(required)) {
            return fail(join(path, required), "is required in a camera");
        }
    }
    Camera cam;
    auto eye = vec3(v["eye"], join(path, "eye"));
    if (!eye)
        return std::unexpected(eye.error());
    auto target = vec3(v["target"], join(path, "target"));
    if (!target)
        return std::unexpected(target.error());
    auto up = vec3(v["up"], join(path, "up"));
    if (!up)
        return std::unexpected(up.error());
    cam.eye = *eye;
    cam.target = *target;
    cam.up = *up;
    if (v.contains("fov_deg")) {
        auto fov = number(v["fov_deg"], join(path, "fov_deg"), 1.0, 170.0);
        if (!fov)
            return std::unexpected(fov.error());
        cam.fov_deg = *fov;
    }
    const glm::vec3 forward = cam.target - cam.eye;
    if (glm::length(forward) < 1e-3f) {
        return fail(join(path, "target"), "must differ from camera.eye");
    }
    const float up_len = glm::length(cam.up);
    if (up_len < 1e-6f) {
        return fail(join(path, "up"), "must not be the zero vector");
    }
    const float sin_angle = glm::length(glm::cross(glm::normalize(forward), cam.up / up_len));
    if (sin_angle < 1e-3f) {
        return fail(join(path, "up"), "must not be parallel to the view direction");
    }
    return cam;
}

/// [[x, y], ...]: 1 to kMaxTfPoints points, x strictly increasing in [-1e3, 1e3], y in `y_range`.
std::expected<Curve, FieldError> curve_from_json(const json& v, const std::string& path,
                                                 Range y_range) {
    if (!v.is_array() || v.empty() || v.size() > kMaxTfPoints) {
        return fail(path, fmt::format("must be an array of 1 to {} points [x, y]", kMaxTfPoints));
    }
    Curve c;
    for (std::size_t i = 0; i < v.size(); ++i) {
        const std::string p = item(path, i);
        if (!v[i].is_array() || v[i].size() != 2) {
            return fail(p, "must be a point [x, y] of 2 numbers");
        }
        auto x = number(v[i][0], item(p, 0), -kMaxTfX, kMaxTfX);
        if (!x)
            return std::unexpected(x.error());
        auto y = number(v[i][1], item(p, 1), y_range);
        if (!y)
            return std::unexpected(y.error());
        if (i > 0 && !(*x > c.points.back().x)) {
            return fail(item(p, 0),
                        "must be greater than the previous point's x (x must be "
                        "strictly increasing)");
        }
        c.points.emplace_back(*x, *y);
    }
    return c;
}

/// {"opacity": curve, "brightness": curve or null}; members absent keep `base`'s, except that
/// `opacity_required` makes opacity mandatory.
std::expected<Tf1d, FieldError> tf1d_from_json(const json& v, const std::string& path, Tf1d base,
                                               bool opacity_required) {
    auto f = object(v, path, {"opacity", "brightness"});
    if (!f)
        return std::unexpected(f.error());
    if (const json* o = f->find("opacity")) {
        auto c = curve_from_json(*o, f->at("opacity"), kUnit);
        if (!c)
            return std::unexpected(c.error());
        base.opacity = std::move(*c);
    } else if (opacity_required) {
        return fail(f->at("opacity"), "is required in a transfer function");
    }
    if (const json* b = f->find("brightness")) {
        if (b->is_null()) {
            base.brightness.reset();
        } else {
            auto c = curve_from_json(*b, f->at("brightness"), Range{0.0, 2.0});
            if (!c)
                return std::unexpected(c.error());
            base.brightness = std::move(*c);
        }
    }
    return base;
}

std::expected<std::vector<float>, FieldError> axis_from_json(const json& v,
                                                             const std::string& path) {
    if (!v.is_array() || v.size() < 2 || v.size() > kMaxTf2dPoints) {
        return fail(path, fmt::format("must be an array of 2 to {} numbers", kMaxTf2dPoints));
    }
    std::vector<float> out;
    for (std::size_t i = 0; i < v.size(); ++i) {
        auto x = number(v[i], item(path, i), -kMaxTfX, kMaxTfX);
        if (!x)
            return std::unexpected(x.error());
        if (i > 0 && !(*x > out.back())) {
            return fail(item(path, i),
                        "must be greater than the previous value (the values "
                        "must be strictly increasing)");
        }
        out.push_back(*x);
    }
    return out;
}

/// {"x": [...], "y": [...], "opacity": [[row for y[0]], ...]}, all three required.
std::expected<Tf2d, FieldError> tf2d_from_json(const json& v, const std::string& path) {
    auto f = object(v, path, {"x", "y", "opacity"});
    if (!f)
        return std::unexpected(f.error());
    for (const char* required : {"x", "y", "opacity"}) {
        if (!f->find(required)) {
            return fail(f->at(required), "is required in a 2-D transfer function");
        }
    }
    Tf2d tf;
    auto x = axis_from_json(*f->find("x"), f->at("x"));
    if (!x)
        return std::unexpected(x.error());
    auto y = axis_from_json(*f->find("y"), f->at("y"));
    if (!y)
        return std::unexpected(y.error());
    tf.x = std::move(*x);
    tf.y = std::move(*y);
    const json& rows = *f->find("opacity");
    const std::string rows_path = f->at("opacity");
    if (!rows.is_array() || rows.size() != tf.y.size()) {
        return fail(rows_path,
                    fmt::format("must be an array of {} rows (one per y value)", tf.y.size()));
    }
    for (std::size_t r = 0; r < rows.size(); ++r) {
        const std::string row_path = item(rows_path, r);
        if (!rows[r].is_array() || rows[r].size() != tf.x.size()) {
            return fail(row_path, fmt::format("must be an array of {} numbers (one per x value)",
                                              tf.x.size()));
        }
        for (std::size_t c = 0; c < rows[r].size(); ++c) {
            auto a = number(rows[r][c], item(row_path, c), kUnit);
            if (!a)
                return std::unexpected(a.error());
            tf.opacity.push_back(*a);
        }
    }
    return tf;
}

std::expected<DirectionFilter, FieldError> filter_from_json(const json& v,
                                                            const std::string& path) {
    auto f = object(v, path, {"direction", "cutoff_deg", "sharpness", "kind", "hide", "mirrored"});
    if (!f)
        return std::unexpected(f.error());
    DirectionFilter d;
    TC_TRY(opt_direction(*f, "direction", d.direction));
    TC_TRY(opt_number(*f, "cutoff_deg", Range{0.0, 90.0, true}, d.cutoff_deg));
    TC_TRY(opt_number(*f, "sharpness", Range{0.0, 1.0, true}, d.sharpness));
    TC_TRY(opt_enum<SmoothStepKind>(*f, "kind", kSmoothSteps, d.kind));
    TC_TRY(opt_bool(*f, "hide", d.hide));
    TC_TRY(opt_bool(*f, "mirrored", d.mirrored));
    return d;
}

Result dti_from_json(const json& v, DtiLayer& dti) {
    auto f = object(v, "dti",
                    {"enabled", "measure", "transfer", "weight", "filters", "context", "fa_clip"});
    if (!f)
        return std::unexpected(f.error());
    TC_TRY(opt_bool(*f, "enabled", dti.enabled));
    TC_TRY(opt_enum<Measure>(*f, "measure", kMeasures, dti.measure));
    if (const json* t = f->find("transfer")) {
        auto tf = tf1d_from_json(*t, f->at("transfer"), dti.transfer, false);
        if (!tf)
            return std::unexpected(tf.error());
        dti.transfer = std::move(*tf);
    }
    TC_TRY(opt_number(*f, "weight", kUnit, dti.weight));
    if (const json* list = f->find("filters")) {
        const std::string path = f->at("filters");
        if (!list->is_array() || list->size() > kMaxFilters) {
            return fail(path, fmt::format("must be an array of at most {} filters", kMaxFilters));
        }
        dti.filters.clear();
        for (std::size_t i = 0; i < list->size(); ++i) {
            auto filter = filter_from_json((*list)[i], item(path, i));
            if (!filter)
                return std::unexpected(filter.error());
            dti.filters.push_back(*filter);
        }
    }
    TC_TRY(opt_number(*f, "context", kUnit, dti.context));
    TC_TRY(opt_number(*f, "fa_clip", kUnit, dti.fa_clip));
    return {};
}

Result shading_from_json(const json& v, const std::string& path, Shading& s) {
    auto f = object(
        v, path,
        {"enabled", "headlight", "light_dir", "ambient", "diffuse", "specular", "shininess"});
    if (!f)
        return std::unexpected(f.error());
    TC_TRY(opt_bool(*f, "enabled", s.enabled));
    TC_TRY(opt_bool(*f, "headlight", s.headlight));
    TC_TRY(opt_direction(*f, "light_dir", s.light_dir));
    TC_TRY(opt_number(*f, "ambient", Range{0.0, 2.0}, s.ambient));
    TC_TRY(opt_number(*f, "diffuse", Range{0.0, 2.0}, s.diffuse));
    TC_TRY(opt_number(*f, "specular", Range{0.0, 2.0}, s.specular));
    TC_TRY(opt_number(*f, "shininess", Range{1.0, 256.0}, s.shininess));
    return {};
}

Result mri_from_json(const json& v, MriLayer& mri) {
    auto f = object(v, "mri", {"enabled", "kind", "transfer", "transfer2d", "weight", "shading"});
    if (!f)
        return std::unexpected(f.error());
    TC_TRY(opt_bool(*f, "enabled", mri.enabled));
    TC_TRY(opt_enum<MriTransferKind>(*f, "kind", kMriKinds, mri.kind));
    if (const json* t = f->find("transfer")) {
        auto tf = tf1d_from_json(*t, f->at("transfer"), mri.transfer, false);
        if (!tf)
            return std::unexpected(tf.error());
        mri.transfer = std::move(*tf);
    }
    if (const json* t = f->find_non_null("transfer2d")) {
        auto tf = tf2d_from_json(*t, f->at("transfer2d"));
        if (!tf)
            return std::unexpected(tf.error());
        mri.transfer2d = std::move(*tf);
    }
    TC_TRY(opt_number(*f, "weight", kUnit, mri.weight));
    if (const json* s = f->find("shading")) {
        TC_TRY(shading_from_json(*s, f->at("shading"), mri.shading));
    }
    if (mri.enabled && mri.kind != MriTransferKind::value && mri.transfer2d.x.empty()) {
        return fail(f->at("transfer2d"),
                    fmt::format("is required for kind {} (an object with x, y and opacity)",
                                name_of<MriTransferKind>(kMriKinds, mri.kind)));
    }
    return {};
}

Result lens_from_json(const json& v, Lens& lens) {
    auto f = object(v, "lens",
                    {"enabled", "centre", "radius", "edge", "model", "dti_weight", "mri_weight",
                     "dti_transfer", "mri_transfer", "mri_transfer2d", "contour_exponent"});
    if (!f)
        return std::unexpected(f.error());
    TC_TRY(opt_bool(*f, "enabled", lens.enabled));
    if (const json* c = f->find("centre")) {
        const std::string path = f->at("centre");
        if (!c->is_array() || c->size() != 2) {
            return fail(path, "must be an array of 2 numbers");
        }
        for (std::size_t i = 0; i < 2; ++i) {
            auto x = number((*c)[i], item(path, i), -1.0, 2.0);
            if (!x)
                return std::unexpected(x.error());
            lens.centre[static_cast<int>(i)] = *x;
        }
    }
    TC_TRY(opt_number(*f, "radius", Range{0.0, 4.0, true}, lens.radius));
    TC_TRY(opt_number(*f, "edge", Range{0.0, 4.0}, lens.edge));
    if (lens.edge > lens.radius) {
        return fail(f->at("edge"),
                    fmt::format("must be in [0, lens.radius] (lens.radius is {})", lens.radius));
    }
    TC_TRY(opt_enum<LensModel>(*f, "model", kLensModels, lens.model));
    TC_TRY(opt_number(*f, "dti_weight", kUnit, lens.dti_weight));
    TC_TRY(opt_number(*f, "mri_weight", kUnit, lens.mri_weight));
    if (const json* t = f->find_non_null("dti_transfer")) {
        auto tf = tf1d_from_json(*t, f->at("dti_transfer"), Tf1d{}, true);
        if (!tf)
            return std::unexpected(tf.error());
        lens.dti_transfer = std::move(*tf);
    }
    if (const json* t = f->find_non_null("mri_transfer")) {
        auto tf = tf1d_from_json(*t, f->at("mri_transfer"), Tf1d{}, true);
        if (!tf)
            return std::unexpected(tf.error());
        lens.mri_transfer = std::move(*tf);
    }
    if (const json* t = f->find_non_null("mri_transfer2d")) {
        auto tf = tf2d_from_json(*t, f->at("mri_transfer2d"));
        if (!tf)
            return std::unexpected(tf.error());
        lens.mri_transfer2d = std::move(*tf);
    }
    TC_TRY(opt_number(*f, "contour_exponent", Range{0.25, 16.0}, lens.contour_exponent));
    return {};
}

Result clip_planes_from_json(const json& v, std::vector<ClipPlane>& planes) {
    const std::string path = "clip_planes";
    if (!v.is_array() || v.size() > kMaxClipPlanes) {
        return fail(path, fmt::format("must be an array of at most {} planes", kMaxClipPlanes));
    }
    planes.clear();
    for (std::size_t i = 0; i < v.size(); ++i) {
        auto f = object(v[i], item(path, i), {"normal", "offset_mm"});
        if (!f)
            return std::unexpected(f.error());
        ClipPlane plane;
        TC_TRY(opt_direction(*f, "normal", plane.normal));
        TC_TRY(opt_number(*f, "offset_mm", Range{-1e4, 1e4}, plane.offset_mm));
        planes.push_back(plane);
    }
    return {};
}

/// The preset's knobs first, then each knob given explicitly.
Result quality_from_json(const json& v, Quality& q) {
    auto f = object(v, "quality",
                    {"preset", "samples_per_voxel", "resolution_scale", "solver", "precision",
                     "termination", "jitter", "empty_space_skipping"});
    if (!f)
        return std::unexpected(f.error());
    Preset preset = q.preset;
    TC_TRY(opt_enum<Preset>(*f, "preset", kPresets, preset));
    q = preset_quality(preset);
    TC_TRY(opt_number(*f, "samples_per_voxel", Range{kMinSamplesPerVoxel, kMaxSamplesPerVoxel},
                      q.samples_per_voxel));
    TC_TRY(opt_number(*f, "resolution_scale", Range{kMinResolutionScale, 1.0}, q.resolution_scale));
    TC_TRY(opt_enum<Solver>(*f, "solver", kSolvers, q.solver));
    TC_TRY(opt_enum<Precision>(*f, "precision", kPrecisions, q.precision));
    TC_TRY(opt_number(*f, "termination", Range{0.5, 1.0}, q.termination));
    TC_TRY(opt_bool(*f, "jitter", q.jitter));
    TC_TRY(opt_bool(*f, "empty_space_skipping", q.empty_space_skipping));
    return {};
}

// ---- writing -------------------------------------------------------------------------------

/// The float as the double of its shortest decimal form, so documents read 0.7, not
/// 0.699999988 (and read back as the same float).
double num(float f) {
    char buf[32];
    const auto end = fmt::format_to_n(buf, sizeof buf, "{}", f).out;
    double d = f;
    std::from_chars(buf, end, d);
    return d;
}

json vec_json(glm::vec3 v) {
    return json::array({num(v.x), num(v.y), num(v.z)});
}

json curve_json(const Curve& c) {
    json out = json::array();
    for (const glm::vec2& p : c.points) {
        out.push_back(json::array({num(p.x), num(p.y)}));
    }
    return out;
}

json tf1d_json(const Tf1d& tf) {
    json out{{"opacity", curve_json(tf.opacity)}};
    if (tf.brightness) {
        out["brightness"] = curve_json(*tf.brightness);
    }
    return out;
}

json tf2d_json(const Tf2d& tf) {
    json x = json::array(), y = json::array(), rows = json::array();
    for (float v : tf.x)
        x.push_back(num(v));
    for (float v : tf.y)
        y.push_back(num(v));
    for (std::size_t r = 0; r < tf.y.size(); ++r) {
        json row = json::array();
        for (std::size_t c = 0; c < tf.x.size() && r * tf.x.size() + c < tf.opacity.size(); ++c) {
            row.push_back(num(tf.opacity[r * tf.x.size() + c]));
        }
        rows.push_back(std::move(row));
    }
    return json{{"x", std::move(x)}, {"y", std::move(y)}, {"opacity", std::move(rows)}};
}

json quality_json(const Quality& q) {
    // Only the knobs that differ from the preset's: a stored document then follows a later
    // change of preset (a merge patch keeps every member it does not name).
    const Quality p = preset_quality(q.preset);
    json out{{"preset", to_string(q.preset)}};
    if (q.samples_per_voxel != p.samples_per_voxel)
        out["samples_per_voxel"] = num(q.samples_per_voxel);
    if (q.resolution_scale != p.resolution_scale)
        out["resolution_scale"] = num(q.resolution_scale);
    if (q.solver != p.solver)
        out["solver"] = to_string(q.solver);
    if (q.precision != p.precision)
        out["precision"] = to_string(q.precision);
    if (q.termination != p.termination)
        out["termination"] = num(q.termination);
    if (q.jitter != p.jitter)
        out["jitter"] = q.jitter;
    if (q.empty_space_skipping != p.empty_space_skipping)
        out["empty_space_skipping"] = q.empty_space_skipping;
    return out;
}

}  // namespace

// ---- transfer functions --------------------------------------------------------------------

double Curve::eval(double x) const {
    if (points.empty()) {
        return 0.0;
    }
    if (x <= points.front().x) {
        return points.front().y;
    }
    for (std::size_t i = 1; i < points.size(); ++i) {
        const glm::vec2 a = points[i - 1];
        const glm::vec2 b = points[i];
        if (x <= b.x) {
            const double dx = static_cast<double>(b.x) - a.x;
            const double t = dx > 0.0 ? (x - a.x) / dx : 1.0;
            return a.y + t * (static_cast<double>(b.y) - a.y);
        }
    }
    return points.back().y;
}

namespace {
/// The cell i and the weight t in it of `u` on the increasing grid `g`, clamped at the edges.
std::pair<std::size_t, double> locate(const std::vector<float>& g, double u) {
    if (g.size() < 2 || !(u > g.front())) {
        return {0, 0.0};
    }
    if (u >= g.back()) {
        return {g.size() - 2, 1.0};
    }
    std::size_t i = 0;
    while (i + 2 < g.size() && u > g[i + 1]) {
        ++i;
    }
    const double d = static_cast<double>(g[i + 1]) - g[i];
    return {i, d > 0.0 ? (u - g[i]) / d : 0.0};
}
}  // namespace

double Tf2d::eval(double u, double v) const {
    if (x.empty() || y.empty() || opacity.size() != x.size() * y.size()) {
        return 0.0;
    }
    const std::size_t nx = x.size();
    auto at = [&](std::size_t ix, std::size_t iy) {
        return static_cast<double>(opacity[iy * nx + ix]);
    };
    const auto [ix, tx] = locate(x, u);
    const auto [iy, ty] = locate(y, v);
    const std::size_t ix1 = std::min(ix + 1, nx - 1);
    const std::size_t iy1 = std::min(iy + 1, y.size() - 1);
    const double r0 = at(ix, iy) + tx * (at(ix1, iy) - at(ix, iy));
    const double r1 = at(ix, iy1) + tx * (at(ix1, iy1) - at(ix, iy1));
    return r0 + ty * (r1 - r0);
}

// ---- names and presets ---------------------------------------------------------------------

std::string_view to_string(Measure m) {
    return name_of<Measure>(kMeasures, m);
}

std::optional<Measure> parse_measure(std::string_view name) {
    return value_of<Measure>(kMeasures, name);
}

std::string_view to_string(Solver s) {
    return name_of<Solver>(kSolvers, s);
}

std::string_view to_string(Precision p) {
    return name_of<Precision>(kPrecisions, p);
}

std::string_view to_string(Preset p) {
    return name_of<Preset>(kPresets, p);
}

std::optional<Preset> parse_preset(std::string_view name) {
    return value_of<Preset>(kPresets, name);
}

Quality preset_quality(Preset p) {
    Quality q;
    q.preset = p;
    q.solver = Solver::robust;
    q.empty_space_skipping = true;
    switch (p) {
        case Preset::interactive:
            q.samples_per_voxel = 1.0f;
            q.resolution_scale = 0.5f;
            q.precision = Precision::fp16;
            q.termination = 0.95f;
            q.jitter = true;
            break;
        case Preset::balanced:
            q.samples_per_voxel = 2.0f;
            q.resolution_scale = 1.0f;
            q.precision = Precision::fp16;
            q.termination = 0.99f;
            q.jitter = true;
            break;
        case Preset::refined:
            q.samples_per_voxel = 4.0f;
            q.resolution_scale = 1.0f;
            q.precision = Precision::fp32;
            q.termination = 0.995f;
            q.jitter = true;
            break;
        case Preset::reference:
            q.samples_per_voxel = 8.0f;
            q.resolution_scale = 1.0f;
            q.precision = Precision::fp32;
            q.termination = 0.999f;
            q.jitter = false;
            break;
    }
    return q;
}

// ---- the document --------------------------------------------------------------------------

json default_scene_json() {
    return scene_to_json(Scene{});
}

json camera_to_json(const Camera& c) {
    return json{{"eye", {c.eye.x, c.eye.y, c.eye.z}},
                {"target", {c.target.x, c.target.y, c.target.z}},
                {"up", {c.up.x, c.up.y, c.up.z}},
                {"fov_deg", c.fov_deg}};
}

SceneNeeds scene_needs(const Scene& s, bool has_mri) {
    SceneNeeds n;
    n.mri = s.mri.enabled && has_mri;
    n.tensors = s.dti.enabled || (n.mri && s.mri.kind == MriTransferKind::value_fa);
    n.gradients =
        n.mri && (s.mri.shading.enabled || s.mri.kind == MriTransferKind::value_gradient ||
                  (s.lens.enabled && s.lens.model == LensModel::contour));
    return n;
}

json scene_to_json(const Scene& s) {
    json background = json::array();
    for (float c : s.background)
        background.push_back(num(c));
    json filters = json::array();
    for (const DirectionFilter& f : s.dti.filters) {
        filters.push_back(json{{"direction", vec_json(f.direction)},
                               {"cutoff_deg", num(f.cutoff_deg)},
                               {"sharpness", num(f.sharpness)},
                               {"kind", name_of<SmoothStepKind>(kSmoothSteps, f.kind)},
                               {"hide", f.hide},
                               {"mirrored", f.mirrored}});
    }
    json dti{{"enabled", s.dti.enabled},
             {"measure", to_string(s.dti.measure)},
             {"transfer", tf1d_json(s.dti.transfer)},
             {"weight", num(s.dti.weight)},
             {"filters", std::move(filters)},
             {"context", num(s.dti.context)},
             {"fa_clip", num(s.dti.fa_clip)}};
    const Shading& sh = s.mri.shading;
    json mri{{"enabled", s.mri.enabled},
             {"kind", name_of<MriTransferKind>(kMriKinds, s.mri.kind)},
             {"transfer", tf1d_json(s.mri.transfer)},
             {"weight", num(s.mri.weight)},
             {"shading",
              {{"enabled", sh.enabled},
               {"headlight", sh.headlight},
               {"light_dir", vec_json(sh.light_dir)},
               {"ambient", num(sh.ambient)},
               {"diffuse", num(sh.diffuse)},
               {"specular", num(sh.specular)},
               {"shininess", num(sh.shininess)}}}};
    if (!s.mri.transfer2d.x.empty()) {
        mri["transfer2d"] = tf2d_json(s.mri.transfer2d);
    }
    const Lens& l = s.lens;
    json lens{{"enabled", l.enabled},
              {"centre", json::array({num(l.centre.x), num(l.centre.y)})},
              {"radius", num(l.radius)},
              {"edge", num(l.edge)},
              {"model", name_of<LensModel>(kLensModels, l.model)},
              {"dti_weight", num(l.dti_weight)},
              {"mri_weight", num(l.mri_weight)},
              {"contour_exponent", num(l.contour_exponent)}};
    if (l.dti_transfer)
        lens["dti_transfer"] = tf1d_json(*l.dti_transfer);
    if (l.mri_transfer)
        lens["mri_transfer"] = tf1d_json(*l.mri_transfer);
    if (l.mri_transfer2d)
        lens["mri_transfer2d"] = tf2d_json(*l.mri_transfer2d);
    json planes = json::array();
    for (const ClipPlane& p : s.clip_planes) {
        planes.push_back(json{{"normal", vec_json(p.normal)}, {"offset_mm", num(p.offset_mm)}});
    }
    json doc{{"viewport", {{"width", s.viewport.width}, {"height", s.viewport.height}}},
             {"background", std::move(background)},
             {"dti", std::move(dti)},
             {"mri", std::move(mri)},
             {"compositing", name_of<Compositing>(kCompositings, s.compositing)},
             {"importance_strength", num(s.importance_strength)},
             {"lens", std::move(lens)},
             {"clip_planes", std::move(planes)},
             {"quality", quality_json(s.quality)}};
    if (s.camera) {
        doc["camera"] = camera_to_json(*s.camera);
    }
    return doc;
}

std::expected<Scene, FieldError> scene_from_json(const json& doc) {
    if (!doc.is_object()) {
        return fail("scene", "must be an object");
    }
    TC_TRY(only_fields(doc, "",
                       {"viewport", "camera", "background", "dti", "mri", "compositing",
                        "importance_strength", "lens", "clip_planes", "quality"}));
    const Fields top{doc, ""};
    Scene s;
    if (const json* v = top.find("viewport")) {
        auto f = object(*v, "viewport", {"width", "height"});
        if (!f)
            return std::unexpected(f.error());
        if (const json* w = f->find("width")) {
            auto n = integer(*w, "viewport.width", 1, kMaxViewportSide);
            if (!n)
                return std::unexpected(n.error());
            s.viewport.width = *n;
        }
        if (const json* h = f->find("height")) {
            auto n = integer(*h, "viewport.height", 1, kMaxViewportSide);
            if (!n)
                return std::unexpected(n.error());
            s.viewport.height = *n;
        }
    }
    if (const json* v = top.find_non_null("camera")) {
        auto cam = camera_from_json(*v, "camera");
        if (!cam)
            return std::unexpected(cam.error());
        s.camera = *cam;
    }
    if (const json* v = top.find("background")) {
        if (!v->is_array() || v->size() != 4) {
            return fail("background", "must be an array of 4 numbers (RGBA in [0, 1])");
        }
        for (std::size_t i = 0; i < 4; ++i) {
            auto c = number((*v)[i], item("background", i), kUnit);
            if (!c)
                return std::unexpected(c.error());
            s.background[i] = *c;
        }
    }
    if (const json* v = top.find("dti")) {
        TC_TRY(dti_from_json(*v, s.dti));
    }
    if (const json* v = top.find("mri")) {
        TC_TRY(mri_from_json(*v, s.mri));
    }
    TC_TRY(opt_enum<Compositing>(top, "compositing", kCompositings, s.compositing));
    TC_TRY(opt_number(top, "importance_strength", kUnit, s.importance_strength));
    if (const json* v = top.find("lens")) {
        TC_TRY(lens_from_json(*v, s.lens));
    }
    if (const json* v = top.find("clip_planes")) {
        TC_TRY(clip_planes_from_json(*v, s.clip_planes));
    }
    if (const json* v = top.find("quality")) {
        TC_TRY(quality_from_json(*v, s.quality));
    }
    return s;
}

std::expected<PatchedScene, FieldError> apply_scene_patch(const json& doc, const json& patch) {
    if (!patch.is_object()) {
        return fail("scene", "must be an object (a JSON merge patch of the scene)");
    }
    json next = doc;
    next.merge_patch(patch);
    auto scene = scene_from_json(next);
    if (!scene) {
        return std::unexpected(scene.error());
    }
    return PatchedScene{std::move(next), *scene};
}

}  // namespace tc::protocol

#undef TC_TRY

#include "script.hpp"

#include <fmt/format.h>

#include <cmath>
#include <set>
#include <sstream>

namespace tc::cli {

using nlohmann::json;

std::string_view to_string(StepKind k) {
    switch (k) {
        case StepKind::load:
            return "load";
        case StepKind::update:
            return "update";
        case StepKind::render:
            return "render";
        case StepKind::stream:
            return "stream";
        case StepKind::wait:
            return "wait";
        case StepKind::expect:
            return "expect";
    }
    return "?";
}

std::string script_format_help() {
    return "Script format (JSON Lines): one step per line, a JSON object whose \"step\" names\n"
           "it; blank lines and lines starting with # are skipped. Every step may have a\n"
           "\"name\" (a render's or wait's frame is kept under it) and \"timeout_s\".\n"
           "  {\"step\":\"load\",\"dataset\":\"phantom\"}\n"
           "  {\"step\":\"update\",\"scene\":{...merge patch...}}        seq: automatic, or "
           "\"seq\"\n"
           "  {\"step\":\"render\",\"level\":\"full\",\"save\":\"a.png\"}    level, encoding, "
           "quality, "
           "save\n"
           "  {\"step\":\"stream\",\"enabled\":true,\"lossless\":true}   frames are acknowledged\n"
           "  {\"step\":\"wait\",\"ms\":200}  or  "
           "{\"step\":\"wait\",\"frame\":{\"level\":\"full\"}}\n"
           "  {\"step\":\"expect\", ...} with any of:\n"
           "     \"frame\": "
           "{\"width\",\"height\",\"encoding\",\"level\",\"lossless\",\"subsampled\",\n"
           "               \"streamed\",\"state_seq\": N or \"latest\"}       (the last frame)\n"
           "     \"image\": "
           "{\"mean\":[lo,hi],\"lit\":[lo,hi],\"mean_rgb\":[[lo,hi],[lo,hi],[lo,hi]]}\n"
           "     \"reference\": {\"file\":\"ref.png\" or \"frame\":\"NAME\",\"max_abs_diff\":N,"
           "\"psnr_min\":dB}\n"
           "     \"error\": \"bad_field\" or {\"code\",\"field\",\"message_contains\"}, null: "
           "none\n"
           "     \"reply\": {...}   members the last reply (loaded or error) must have\n"
           "     \"max_ms\": N      the step before took at most N ms\n"
           "mean is over R, G, B in 0..255; lit is the fraction of pixels with R+G+B > 30.\n";
}

namespace {

std::string type_name(const json& j) {
    return j.type_name();
}

struct Checker {
    const json& obj;
    std::string where;
    std::string error;

    bool fail(std::string msg) {
        if (error.empty())
            error = std::move(msg);
        return false;
    }
    bool only(std::initializer_list<std::string_view> allowed) {
        for (const auto& [k, v] : obj.items()) {
            bool ok = false;
            for (auto a : allowed)
                ok = ok || a == k;
            if (!ok) {
                std::string list;
                for (auto a : allowed)
                    list += (list.empty() ? "" : ", ") + std::string(a);
                return fail(fmt::format("{}: unknown member \"{}\" (allowed: {})", where, k, list));
            }
        }
        return true;
    }
    bool string(const char* key, bool required,
                std::initializer_list<std::string_view> values = {}) {
        if (!obj.contains(key))
            return !required || fail(fmt::format("{}: \"{}\" is required", where, key));
        if (!obj[key].is_string())
            return fail(
                fmt::format("{}.{}: must be a string, not {}", where, key, type_name(obj[key])));
        if (values.size() == 0)
            return true;
        const auto s = obj[key].get<std::string>();
        std::string list;
        for (auto v : values) {
            if (v == s)
                return true;
            list += (list.empty() ? "" : ", ") + std::string(v);
        }
        return fail(fmt::format("{}.{}: \"{}\" is not one of {}", where, key, s, list));
    }
    bool number(const char* key, bool required, double lo, double hi) {
        if (!obj.contains(key))
            return !required || fail(fmt::format("{}: \"{}\" is required", where, key));
        if (!obj[key].is_number())
            return fail(fmt::format("{}.{}: must be a number", where, key));
        const double v = obj[key].get<double>();
        if (!(v >= lo && v <= hi))
            return fail(fmt::format("{}.{}: {} is not in [{}, {}]", where, key, v, lo, hi));
        return true;
    }
    bool integer(const char* key, bool required, double lo, double hi) {
        if (obj.contains(key) && !obj[key].is_number_integer())
            return fail(fmt::format("{}.{}: must be an integer", where, key));
        return number(key, required, lo, hi);
    }
    bool boolean(const char* key) {
        if (obj.contains(key) && !obj[key].is_boolean())
            return fail(fmt::format("{}.{}: must be true or false", where, key));
        return true;
    }
    bool object(const char* key, bool required) {
        if (!obj.contains(key))
            return !required || fail(fmt::format("{}: \"{}\" is required", where, key));
        if (!obj[key].is_object())
            return fail(fmt::format("{}.{}: must be an object", where, key));
        return true;
    }
    bool range(const char* key) {
        if (!obj.contains(key))
            return true;
        const json& r = obj[key];
        if (!r.is_array() || r.size() != 2 || !r[0].is_number() || !r[1].is_number() ||
            r[0].get<double>() > r[1].get<double>()) {
            return fail(fmt::format("{}.{}: must be a range [low, high]", where, key));
        }
        return true;
    }
    bool save(const char* key) {
        if (!string(key, false))
            return false;
        if (obj.contains(key)) {
            if (auto f = format_for_path(obj[key].get<std::string>()); !f)
                return fail(fmt::format("{}.{}: {}", where, key, f.error()));
        }
        return true;
    }
};

bool check_frame_spec(const json& f, const std::string& where, std::string& error) {
    Checker c{f, where, {}};
    bool ok = c.only({"width", "height", "encoding", "level", "lossless", "subsampled", "streamed",
                      "state_seq"}) &&
              c.integer("width", false, 1, 4096) && c.integer("height", false, 1, 4096) &&
              c.string("encoding", false, {"png", "jpeg", "jpg"}) &&
              c.string("level", false, {"interactive", "full", "lossless"}) &&
              c.boolean("lossless") && c.boolean("subsampled") && c.boolean("streamed");
    if (ok && f.contains("state_seq")) {
        const json& s = f["state_seq"];
        if (!(s.is_number_unsigned() || (s.is_number_integer() && s.get<long long>() >= 0) ||
              s == "latest")) {
            ok = c.fail(where + ".state_seq: must be an integer >= 0 or \"latest\"");
        }
    }
    error = c.error;
    return ok;
}

std::expected<Step, std::string> validate(json obj, int line) {
    const std::string where = fmt::format("line {}", line);
    if (!obj.is_object())
        return std::unexpected(fmt::format("{}: a step must be a JSON object", where));
    if (!obj.contains("step") || !obj["step"].is_string()) {
        return std::unexpected(fmt::format(
            "{}: each step needs \"step\": one of load, update, render, stream, wait, expect",
            where));
    }
    const std::string kind = obj["step"];
    Step step;
    step.line = line;
    const std::string w = fmt::format("line {} ({})", line, kind);
    Checker c{obj, w, {}};
    c.string("name", false);
    c.number("timeout_s", false, 0.001, 3600);
    bool ok = c.error.empty();
    if (kind == "load") {
        step.kind = StepKind::load;
        ok = ok && c.only({"step", "name", "timeout_s", "dataset"}) && c.string("dataset", true);
    } else if (kind == "update") {
        step.kind = StepKind::update;
        ok = ok && c.only({"step", "name", "timeout_s", "scene", "seq"}) &&
             c.object("scene", true) && c.integer("seq", false, 0, 9.0e15);
    } else if (kind == "render") {
        step.kind = StepKind::render;
        ok = ok &&
             c.only({"step", "name", "timeout_s", "level", "encoding", "quality", "seq", "save"}) &&
             c.string("level", false, {"interactive", "full", "lossless"}) &&
             c.string("encoding", false, {"png", "jpeg", "jpg"}) &&
             c.integer("quality", false, 1, 100) && c.integer("seq", false, 0, 9.0e15) &&
             c.save("save");
    } else if (kind == "stream") {
        step.kind = StepKind::stream;
        ok = ok && c.only({"step", "name", "timeout_s", "enabled", "lossless"}) &&
             c.boolean("enabled") && c.boolean("lossless");
    } else if (kind == "wait") {
        step.kind = StepKind::wait;
        ok = ok && c.only({"step", "name", "timeout_s", "ms", "frame", "save"}) &&
             c.number("ms", false, 0, 3.6e6) && c.object("frame", false) && c.save("save");
        if (ok && obj.contains("ms") == obj.contains("frame"))
            ok = c.fail(w + ": give either \"ms\" (a pause) or \"frame\" (wait for a frame)");
        if (ok && obj.contains("save") && !obj.contains("frame"))
            ok = c.fail(w + ": \"save\" needs \"frame\"");
        std::string e;
        if (ok && obj.contains("frame") && !check_frame_spec(obj["frame"], w + ".frame", e))
            ok = c.fail(e);
    } else if (kind == "expect") {
        step.kind = StepKind::expect;
        ok = ok && c.only({"step", "name", "timeout_s", "frame", "image", "reference", "error",
                           "reply", "max_ms"});
        if (ok && !(obj.contains("frame") || obj.contains("image") || obj.contains("reference") ||
                    obj.contains("error") || obj.contains("reply") || obj.contains("max_ms"))) {
            ok = c.fail(w +
                        ": expects nothing: give frame, image, reference, error, reply or "
                        "max_ms");
        }
        std::string e;
        if (ok && obj.contains("frame")) {
            ok = c.object("frame", true) && check_frame_spec(obj["frame"], w + ".frame", e);
            if (!ok)
                c.fail(e);
        }
        if (ok && obj.contains("image")) {
            ok = c.object("image", true);
            if (ok) {
                Checker ci{obj["image"], w + ".image", {}};
                ok = ci.only({"mean", "lit", "mean_rgb"}) && ci.range("mean") && ci.range("lit");
                if (ok && obj["image"].contains("mean_rgb")) {
                    const json& m = obj["image"]["mean_rgb"];
                    bool good = m.is_array() && m.size() == 3;
                    for (std::size_t i = 0; good && i < 3; ++i) {
                        good = m[i].is_array() && m[i].size() == 2 && m[i][0].is_number() &&
                               m[i][1].is_number() &&
                               m[i][0].get<double>() <= m[i][1].get<double>();
                    }
                    if (!good)
                        ok = ci.fail(w + ".image.mean_rgb: must be three ranges [[lo, hi] x 3]");
                }
                if (!ok)
                    c.fail(ci.error);
            }
        }
        if (ok && obj.contains("reference")) {
            ok = c.object("reference", true);
            if (ok) {
                Checker cr{obj["reference"], w + ".reference", {}};
                ok = cr.only({"file", "frame", "max_abs_diff", "psnr_min"}) &&
                     cr.string("file", false) && cr.string("frame", false) &&
                     cr.integer("max_abs_diff", false, 0, 255) &&
                     cr.number("psnr_min", false, 0, 1000);
                if (ok && obj["reference"].contains("file") == obj["reference"].contains("frame"))
                    ok = cr.fail(w + ".reference: give either \"file\" or \"frame\" (a name)");
                if (ok && obj["reference"].contains("file")) {
                    if (auto f = format_for_path(obj["reference"]["file"]); !f)
                        ok = cr.fail(w + ".reference.file: " + f.error());
                }
                if (!ok)
                    c.fail(cr.error);
            }
        }
        if (ok && obj.contains("error")) {
            const json& e2 = obj["error"];
            if (e2.is_string()) {
                if (!protocol::error_code_from_string(e2.get<std::string>()))
                    ok = c.fail(fmt::format("{}.error: \"{}\" is not an error code of the protocol",
                                            w, e2.get<std::string>()));
            } else if (e2.is_object()) {
                Checker ce{e2, w + ".error", {}};
                ok = ce.only({"code", "field", "message_contains"}) && ce.string("code", false) &&
                     ce.string("field", false) && ce.string("message_contains", false);
                if (!ok)
                    c.fail(ce.error);
            } else if (!e2.is_null()) {
                ok = c.fail(w + ".error: must be a code, an object or null (no error)");
            }
        }
        if (ok)
            ok = c.object("reply", false) && c.number("max_ms", false, 0, 3.6e6);
    } else {
        return std::unexpected(fmt::format(
            "{}: unknown step \"{}\" (one of load, update, render, stream, wait, expect)", where,
            kind));
    }
    if (!ok)
        return std::unexpected(c.error);
    step.spec = std::move(obj);
    return step;
}

std::string show(const json& j) {
    return j.is_string() ? j.get<std::string>() : j.dump();
}

}  // namespace

std::string Step::summary() const {
    std::string s(to_string(kind));
    switch (kind) {
        case StepKind::load:
            s += " " + spec["dataset"].get<std::string>();
            break;
        case StepKind::update: {
            std::string keys;
            for (const auto& [k, v] : spec["scene"].items())
                keys += (keys.empty() ? "" : ",") + k;
            s += " " + (keys.empty() ? std::string("{}") : keys);
            break;
        }
        case StepKind::render:
            if (spec.contains("level"))
                s += " level " + spec["level"].get<std::string>();
            if (spec.contains("encoding"))
                s += " " + spec["encoding"].get<std::string>();
            break;
        case StepKind::stream:
            s += spec.value("enabled", true) ? " on" : " off";
            if (spec.value("lossless", false))
                s += " (lossless)";
            break;
        case StepKind::wait:
            if (spec.contains("ms"))
                s += fmt::format(" {} ms", spec["ms"].get<double>());
            else
                s += " for a frame " + spec["frame"].dump();
            break;
        case StepKind::expect: {
            std::string keys;
            for (const auto& [k, v] : spec.items()) {
                if (k != "step" && k != "name" && k != "timeout_s")
                    keys += (keys.empty() ? "" : ", ") + k;
            }
            s += " " + keys;
            break;
        }
    }
    if (spec.contains("name"))
        s += fmt::format(" \"{}\"", spec["name"].get<std::string>());
    return s;
}

std::expected<std::vector<Step>, std::string> parse_script(std::string_view text) {
    std::vector<Step> steps;
    std::istringstream in{std::string(text)};
    std::string line;
    int number = 0;
    std::set<std::string> names;
    while (std::getline(in, line)) {
        ++number;
        if (!line.empty() && line.back() == '\r')
            line.pop_back();
        const auto first = line.find_first_not_of(" \t");
        if (first == std::string::npos || line[first] == '#')
            continue;
        auto j = json::parse(line, nullptr, false);
        if (j.is_discarded()) {
            return std::unexpected(fmt::format(
                "line {}: not a JSON object (each step is one JSON object on one line): {}", number,
                line));
        }
        auto step = validate(std::move(j), number);
        if (!step)
            return std::unexpected(step.error());
        step->source = line.substr(first);
        if (step->spec.contains("name")) {
            const std::string name = step->spec["name"];
            if (!names.insert(name).second)
                return std::unexpected(
                    fmt::format("line {}: the name \"{}\" is used twice", number, name));
        }
        if (step->kind == StepKind::expect && step->spec.contains("reference") &&
            step->spec["reference"].contains("frame") &&
            !names.contains(step->spec["reference"]["frame"].get<std::string>())) {
            return std::unexpected(
                fmt::format("line {}: reference.frame \"{}\" names no earlier render or wait step",
                            number, step->spec["reference"]["frame"].get<std::string>()));
        }
        steps.push_back(std::move(*step));
    }
    if (steps.empty())
        return std::unexpected("the script has no steps");
    return steps;
}

// ---- checks ---------------------------------------------------------------------------------

std::vector<Mismatch> check_frame(const json& expect, const protocol::FrameHeader& h,
                                  std::uint64_t latest_seq) {
    std::vector<Mismatch> out;
    auto want = [&](const char* key, const std::string& expected, const std::string& actual) {
        if (expected != actual)
            out.push_back({std::string("frame.") + key, expected, actual});
    };
    if (expect.contains("width"))
        want("width", show(expect["width"]), std::to_string(h.width));
    if (expect.contains("height"))
        want("height", show(expect["height"]), std::to_string(h.height));
    if (expect.contains("encoding")) {
        std::string e = expect["encoding"];
        if (e == "jpg")
            e = "jpeg";
        want("encoding", e, std::string(protocol::to_string(h.encoding)));
    }
    if (expect.contains("level"))
        want("level", expect["level"], std::string(protocol::to_string(h.level)));
    auto flag = [](bool b) { return std::string(b ? "true" : "false"); };
    if (expect.contains("lossless"))
        want("lossless", flag(expect["lossless"].get<bool>()), flag(h.lossless));
    if (expect.contains("subsampled"))
        want("subsampled", flag(expect["subsampled"].get<bool>()), flag(h.subsampled));
    if (expect.contains("streamed"))
        want("streamed", flag(expect["streamed"].get<bool>()), flag(h.streamed));
    if (expect.contains("state_seq")) {
        const json& s = expect["state_seq"];
        const std::uint64_t seq = s == "latest" ? latest_seq : s.get<std::uint64_t>();
        std::string e = std::to_string(seq);
        if (s == "latest")
            e += " (the latest update)";
        if (seq != h.state_seq)
            out.push_back({"frame.state_seq", e, std::to_string(h.state_seq)});
    }
    return out;
}

bool frame_matches(const json& expect, const protocol::FrameHeader& h, std::uint64_t latest_seq) {
    return check_frame(expect, h, latest_seq).empty();
}

namespace {

void check_range(std::vector<Mismatch>& out, const std::string& what, const json& range,
                 double value) {
    const double lo = range[0].get<double>(), hi = range[1].get<double>();
    if (!(value >= lo && value <= hi))
        out.push_back({what, fmt::format("in [{}, {}]", lo, hi), fmt::format("{:.4g}", value)});
}

}  // namespace

std::vector<Mismatch> check_image(const json& expect, const ImageStats& s) {
    std::vector<Mismatch> out;
    if (expect.contains("mean"))
        check_range(out, "image.mean", expect["mean"], s.mean);
    if (expect.contains("lit"))
        check_range(out, "image.lit", expect["lit"], s.lit);
    if (expect.contains("mean_rgb")) {
        static const char* kNames[3] = {"image.mean_rgb[0] (red)", "image.mean_rgb[1] (green)",
                                        "image.mean_rgb[2] (blue)"};
        for (std::size_t c = 0; c < 3; ++c)
            check_range(out, kNames[c], expect["mean_rgb"][c], s.mean_rgb[c]);
    }
    return out;
}

std::vector<Mismatch> check_diff(const json& expect, const ImageDiff& d) {
    std::vector<Mismatch> out;
    const bool any = expect.contains("max_abs_diff") || expect.contains("psnr_min");
    const int max_abs = expect.value("max_abs_diff", any ? 255 : 0);
    if (d.max_abs > max_abs) {
        out.push_back({"reference: max abs difference", fmt::format("<= {}", max_abs),
                       fmt::format("{} (PSNR {:.2f} dB)", d.max_abs, d.psnr)});
    }
    if (expect.contains("psnr_min") && !(d.psnr >= expect["psnr_min"].get<double>())) {
        out.push_back({"reference: PSNR", fmt::format(">= {} dB", expect["psnr_min"].get<double>()),
                       fmt::format("{:.2f} dB (max abs difference {})", d.psnr, d.max_abs)});
    }
    return out;
}

std::vector<Mismatch> check_subset(const json& expected, const json& actual,
                                   const std::string& path) {
    std::vector<Mismatch> out;
    if (expected.is_object()) {
        if (!actual.is_object()) {
            out.push_back({path.empty() ? "reply" : path, expected.dump(), actual.dump()});
            return out;
        }
        for (const auto& [k, v] : expected.items()) {
            const std::string p = path.empty() ? k : path + "." + k;
            if (!actual.contains(k)) {
                out.push_back({p, show(v), "(absent)"});
                continue;
            }
            auto sub = check_subset(v, actual[k], p);
            out.insert(out.end(), sub.begin(), sub.end());
        }
        return out;
    }
    // Numbers compare by value (1 == 1.0).
    const bool equal = (expected.is_number() && actual.is_number())
                           ? expected.get<double>() == actual.get<double>()
                           : expected == actual;
    if (!equal)
        out.push_back({path.empty() ? "reply" : path, show(expected), show(actual)});
    return out;
}

std::vector<Mismatch> check_error(const json& expect, const json& error) {
    std::vector<Mismatch> out;
    if (expect.is_null()) {
        if (!error.is_null())
            out.push_back({"error", "none",
                           show(error.value("code", "")) + ": " + error.value("message", "")});
        return out;
    }
    if (error.is_null()) {
        out.push_back(
            {"error", expect.is_string() ? expect.get<std::string>() : expect.dump(), "no error"});
        return out;
    }
    const json spec = expect.is_string() ? json{{"code", expect}} : expect;
    if (spec.contains("code") && spec["code"] != error.value("code", "")) {
        out.push_back({"error.code", spec["code"],
                       error.value("code", "") + ": " + error.value("message", "")});
    }
    if (spec.contains("field") && spec["field"] != error.value("field", ""))
        out.push_back({"error.field", spec["field"], error.value("field", "(none)")});
    if (spec.contains("message_contains") &&
        error.value("message", "").find(spec["message_contains"].get<std::string>()) ==
            std::string::npos) {
        out.push_back({"error.message",
                       "contains \"" + spec["message_contains"].get<std::string>() + "\"",
                       error.value("message", "")});
    }
    return out;
}

}  // namespace tc::cli

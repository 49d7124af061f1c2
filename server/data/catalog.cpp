#include "data/catalog.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <set>

#include <nlohmann/json.hpp>

namespace tc {

namespace fs = std::filesystem;

DatasetEntry builtin_phantom_entry() {
    DatasetEntry e;
    e.id = "phantom";
    e.title = "Synthetic brain phantom (2 mm DTI, 1 mm T1)";
    e.kind = DatasetEntry::Kind::phantom;
    return e;
}

namespace {

bool valid_id(const std::string& id) {
    return !id.empty() && id.size() <= 64 && std::all_of(id.begin(), id.end(), [](char c) {
        return std::isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '_' || c == '.';
    });
}

bool is_within(const fs::path& root, const fs::path& p) {
    auto r = root.begin(), q = p.begin();
    for (; r != root.end(); ++r, ++q) {
        if (r->empty())
            continue;  // a trailing separator
        if (q == p.end() || *r != *q)
            return false;
    }
    return true;
}

}  // namespace

std::expected<std::string, std::string> resolve_inside(const std::string& root,
                                                       const std::string& relative) {
    const fs::path rel(relative);
    if (relative.empty())
        return std::unexpected(std::string("an empty path"));
    if (rel.is_absolute()) {
        return std::unexpected(fmt::format(
            "\"{}\" is an absolute path; paths are relative to the data root", relative));
    }
    for (const auto& part : rel) {
        if (part == "..") {
            return std::unexpected(fmt::format(
                "\"{}\" contains \"..\"; paths must stay inside the data root", relative));
        }
    }
    std::error_code ec;
    const fs::path croot = fs::canonical(root, ec);
    if (ec)
        return std::unexpected(fmt::format("the data root {} does not exist", root));
    const fs::path full = croot / rel;
    if (!fs::exists(full, ec)) {
        return std::unexpected(
            fmt::format("\"{}\": no such file under the data root {}", relative, croot.string()));
    }
    const fs::path real = fs::canonical(full, ec);
    if (ec || !is_within(croot, real)) {
        return std::unexpected(
            fmt::format("\"{}\" resolves to {}, outside the data root {} (a symlink that escapes)",
                        relative, ec ? std::string("?") : real.string(), croot.string()));
    }
    if (!fs::is_regular_file(real, ec))
        return std::unexpected(fmt::format("\"{}\" is not a regular file", relative));
    return real.string();
}

std::expected<std::vector<DatasetEntry>, std::string> read_catalog(const std::string& path) {
    std::ifstream in(path);
    if (!in) {
        return std::unexpected(fmt::format("catalogue {}: cannot open the file", path));
    }
    const nlohmann::json j = nlohmann::json::parse(in, nullptr, false);
    if (j.is_discarded()) {
        return std::unexpected(fmt::format("catalogue {}: not valid JSON", path));
    }
    if (!j.is_object() || !j.contains("datasets") || !j["datasets"].is_array()) {
        return std::unexpected(
            fmt::format("catalogue {}: expected an object with an array \"datasets\"", path));
    }
    fs::path root = fs::absolute(path).parent_path();
    if (auto it = j.find("data_root"); it != j.end()) {
        if (!it->is_string() || it->get<std::string>().empty()) {
            return std::unexpected(
                fmt::format("catalogue {}: \"data_root\" must be a non-empty string", path));
        }
        const fs::path r(it->get<std::string>());
        root = r.is_absolute() ? r : root / r;
    }
    std::error_code ec;
    if (!fs::is_directory(root, ec)) {
        return std::unexpected(
            fmt::format("catalogue {}: the data root {} is not a folder", path, root.string()));
    }
    std::vector<DatasetEntry> out;
    std::set<std::string> ids{"phantom"};
    for (std::size_t n = 0; n < j["datasets"].size(); ++n) {
        const auto& e = j["datasets"][n];
        auto err = [&](std::string what) {
            return std::unexpected(fmt::format("catalogue {}: datasets[{}]: {}", path, n, what));
        };
        if (!e.is_object())
            return err("must be an object");
        DatasetEntry d;
        if (!e.contains("id") || !e["id"].is_string() || !valid_id(e["id"].get<std::string>())) {
            return err("\"id\" must be 1-64 characters of [A-Za-z0-9._-]");
        }
        d.id = e["id"].get<std::string>();
        auto errd = [&](std::string what) { return err(fmt::format("\"{}\": {}", d.id, what)); };
        if (!ids.insert(d.id).second)
            return err(fmt::format("id \"{}\" is used twice", d.id));
        if (e.contains("title") && !e["title"].is_string())
            return err("\"title\" must be a string");
        d.title = e.contains("title") ? e["title"].get<std::string>() : d.id;
        if (!e.contains("kind") || !e["kind"].is_string()) {
            return err("\"kind\" must be a string (\"files\" or \"phantom\")");
        }
        const std::string kind = e["kind"].get<std::string>();
        static const std::set<std::string> phantom_keys{
            "id", "title", "kind", "dims", "spacing_mm", "mri_factor", "midsagittal_x_mm"};
        static const std::set<std::string> file_keys{"id",  "title", "kind", "tensor",
                                                     "dwi", "mask",  "mri",  "midsagittal_x_mm"};
        if (kind != "phantom" && kind != "files") {
            return err(
                fmt::format("kind \"{}\" is not supported (\"files\" or \"phantom\")", kind));
        }
        const auto& allowed = kind == "phantom" ? phantom_keys : file_keys;
        for (const auto& [key, value] : e.items()) {
            if (!allowed.contains(key))
                return errd(fmt::format("unknown key \"{}\" for kind \"{}\"", key, kind));
        }
        if (auto it = e.find("midsagittal_x_mm"); it != e.end()) {
            if (!it->is_number() || !std::isfinite(it->get<double>()))
                return errd("\"midsagittal_x_mm\" must be a number");
            d.midsagittal_x_mm = it->get<double>();
        }
        if (kind == "phantom") {
            d.kind = DatasetEntry::Kind::phantom;
            if (auto it = e.find("dims"); it != e.end()) {
                if (!it->is_array() || it->size() != 3)
                    return err("\"dims\" must be [x, y, z]");
                for (int a = 0; a < 3; ++a) {
                    const auto& v = (*it)[static_cast<std::size_t>(a)];
                    if (!v.is_number_integer() || v.get<std::int64_t>() < 2 ||
                        v.get<std::int64_t>() > 512) {
                        return err("\"dims\" entries must be integers in [2, 512]");
                    }
                    d.phantom.dims[a] = v.get<int>();
                }
            }
            if (auto it = e.find("spacing_mm"); it != e.end()) {
                if (!it->is_number() || !(it->get<double>() > 0.05) || it->get<double>() > 20.0) {
                    return err("\"spacing_mm\" must be a number in (0.05, 20]");
                }
                d.phantom.spacing_mm = it->get<double>();
            }
            if (auto it = e.find("mri_factor"); it != e.end()) {
                if (!it->is_number_integer() || it->get<std::int64_t>() < 1 ||
                    it->get<std::int64_t>() > 4) {
                    return err("\"mri_factor\" must be an integer in [1, 4]");
                }
                d.phantom.mri_factor = it->get<int>();
            }
            out.push_back(std::move(d));
            continue;
        }
        d.kind = DatasetEntry::Kind::files;
        d.data_root = fs::canonical(root, ec).string();
        auto file = [&](const nlohmann::json& v,
                        const char* what) -> std::expected<std::string, std::string> {
            if (!v.is_string())
                return std::unexpected(fmt::format("{} must be a path (a string)", what));
            auto r = resolve_inside(root.string(), v.get<std::string>());
            if (!r)
                return std::unexpected(fmt::format("{}: {}", what, r.error()));
            return r;
        };
        const bool has_tensor = e.contains("tensor"), has_dwi = e.contains("dwi");
        if (has_tensor == has_dwi) {
            return errd("give exactly one of \"tensor\" (a tensor volume) or \"dwi\" (raw DWI)");
        }
        if (has_tensor) {
            const auto& t = e["tensor"];
            const nlohmann::json spec = t.is_string() ? nlohmann::json{{"file", t}} : t;
            if (!spec.is_object() || !spec.contains("file")) {
                return errd("\"tensor\" must be a path or {\"file\", \"layout\", \"frame\"}");
            }
            for (const auto& [key, value] : spec.items()) {
                if (key != "file" && key != "layout" && key != "frame")
                    return errd(fmt::format("unknown key \"tensor.{}\"", key));
            }
            auto f = file(spec["file"], "\"tensor.file\"");
            if (!f)
                return errd(f.error());
            d.tensors.tensor = *f;
            if (auto it = spec.find("layout"); it != spec.end()) {
                auto l =
                    it->is_string() ? parse_tensor_layout(it->get<std::string>()) : std::nullopt;
                if (!l)
                    return errd("\"tensor.layout\" must be auto, fsl, mrtrix, symmatrix or nrrd");
                d.tensors.layout = *l;
            }
            if (auto it = spec.find("frame"); it != spec.end()) {
                auto fr =
                    it->is_string() ? parse_tensor_frame(it->get<std::string>()) : std::nullopt;
                if (!fr)
                    return errd("\"tensor.frame\" must be auto, world, voxel, fsl or measurement");
                d.tensors.frame = *fr;
            }
        } else {
            const auto& w = e["dwi"];
            if (!w.is_object() || !w.contains("file") || !w.contains("bval") ||
                !w.contains("bvec")) {
                return errd("\"dwi\" must be {\"file\", \"bval\", \"bvec\"[, \"fit\"]}");
            }
            for (const auto& [key, value] : w.items()) {
                if (key != "file" && key != "bval" && key != "bvec" && key != "fit")
                    return errd(fmt::format("unknown key \"dwi.{}\"", key));
            }
            auto f = file(w["file"], "\"dwi.file\"");
            auto bval = file(w["bval"], "\"dwi.bval\"");
            auto bvec = file(w["bvec"], "\"dwi.bvec\"");
            for (const auto* r : {&f, &bval, &bvec}) {
                if (!*r)
                    return errd(r->error());
            }
            d.tensors.dwi = *f;
            d.tensors.bval = *bval;
            d.tensors.bvec = *bvec;
            if (auto it = w.find("fit"); it != w.end()) {
                if (*it == "ols") {
                    d.tensors.fit_method = FitMethod::ols;
                } else if (*it != "wls") {
                    return errd("\"dwi.fit\" must be \"ols\" or \"wls\"");
                }
            }
        }
        if (auto it = e.find("mask"); it != e.end()) {
            auto m = file(*it, "\"mask\"");
            if (!m)
                return errd(m.error());
            d.tensors.mask = *m;
        }
        if (auto it = e.find("mri"); it != e.end()) {
            auto m = file(*it, "\"mri\"");
            if (!m)
                return errd(m.error());
            d.mri = *m;
        }
        out.push_back(std::move(d));
    }
    return out;
}

}  // namespace tc

#include "core/datasets.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <fstream>
#include <limits>
#include <set>

#include <nlohmann/json.hpp>

#include "core/camera.hpp"

namespace tc {

protocol::Loaded Dataset::describe() const {
    protocol::Loaded l;
    l.id = id;
    l.title = title;
    l.bounds_min = glm::vec3(bounds_lo);
    l.bounds_max = glm::vec3(bounds_hi);
    const auto& g = phantom.dti.grid;
    l.dims = {g.dims.x, g.dims.y, g.dims.z};
    l.spacing_mm = glm::vec3(g.spacing());
    l.default_camera = default_camera;
    return l;
}

DatasetEntry builtin_phantom_entry() {
    return {"phantom", "Synthetic brain phantom (2 mm DTI, 1 mm T1)", PhantomParams{}};
}

bool anisotropic_bounds(const TensorVolume& v, double min_fa, glm::dvec3& lo, glm::dvec3& hi) {
    const glm::ivec3 n = v.grid.dims;
    glm::ivec3 first(n), last(-1);
    for (int k = 0; k < n.z; ++k) {
        for (int j = 0; j < n.y; ++j) {
            for (int i = 0; i < n.x; ++i) {
                if (fractional_anisotropy(v.at(v.grid.index(i, j, k))) >= min_fa) {
                    first = glm::min(first, glm::ivec3(i, j, k));
                    last = glm::max(last, glm::ivec3(i, j, k));
                }
            }
        }
    }
    if (last.x < 0)
        return false;
    lo = glm::dvec3(std::numeric_limits<double>::max());
    hi = glm::dvec3(std::numeric_limits<double>::lowest());
    for (int c = 0; c < 8; ++c) {  // corners of the voxel cells, through the grid's affine
        const glm::dvec3 ijk{(c & 1) ? last.x + 0.5 : first.x - 0.5,
                             (c & 2) ? last.y + 0.5 : first.y - 0.5,
                             (c & 4) ? last.z + 0.5 : first.z - 0.5};
        lo = glm::min(lo, v.grid.world(ijk));
        hi = glm::max(hi, v.grid.world(ijk));
    }
    return true;
}

std::shared_ptr<const Dataset> build_dataset(const DatasetEntry& entry) {
    auto d = std::make_shared<Dataset>();
    d->id = entry.id;
    d->title = entry.title;
    d->phantom = make_phantom(entry.phantom);
    d->phantom.dti.grid.world_bounds(d->bounds_lo, d->bounds_hi);
    if (!anisotropic_bounds(d->phantom.dti, kContentFa, d->content_lo, d->content_hi)) {
        d->content_lo = d->bounds_lo;
        d->content_hi = d->bounds_hi;
    }
    d->default_camera = frame_box(d->content_lo, d->content_hi);
    return d;
}

namespace {

bool valid_id(const std::string& id) {
    return !id.empty() && id.size() <= 64 && std::all_of(id.begin(), id.end(), [](char c) {
        return std::isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '_' || c == '.';
    });
}

}  // namespace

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
        if (!ids.insert(d.id).second)
            return err(fmt::format("id \"{}\" is used twice", d.id));
        if (e.contains("title") && !e["title"].is_string())
            return err("\"title\" must be a string");
        d.title = e.contains("title") ? e["title"].get<std::string>() : d.id;
        if (!e.contains("kind") || !e["kind"].is_string()) {
            return err("\"kind\" must be a string (supported: \"phantom\")");
        }
        const std::string kind = e["kind"].get<std::string>();
        if (kind != "phantom") {
            return err(fmt::format("kind \"{}\" is not supported (supported: \"phantom\")", kind));
        }
        if (auto it = e.find("dims"); it != e.end()) {
            if (!it->is_array() || it->size() != 3)
                return err("\"dims\" must be [x, y, z]");
            for (int a = 0; a < 3; ++a) {
                const auto& v = (*it)[static_cast<std::size_t>(a)];
                if (!v.is_number_integer() || v.get<int>() < 2 || v.get<int>() > 512) {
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
            if (!it->is_number_integer() || it->get<int>() < 1 || it->get<int>() > 4) {
                return err("\"mri_factor\" must be an integer in [1, 4]");
            }
            d.phantom.mri_factor = it->get<int>();
        }
        out.push_back(std::move(d));
    }
    return out;
}

DatasetStore::DatasetStore(std::vector<DatasetEntry> extra) {
    auto add = [&](DatasetEntry e) {
        auto slot = std::make_unique<Slot>();
        slot->entry = std::move(e);
        slots_.push_back(std::move(slot));
    };
    add(builtin_phantom_entry());
    for (auto& e : extra)
        add(std::move(e));
}

std::vector<protocol::DatasetInfo> DatasetStore::list() const {
    std::vector<protocol::DatasetInfo> out;
    for (const auto& s : slots_)
        out.push_back({s->entry.id, s->entry.title});
    return out;
}

bool DatasetStore::contains(std::string_view id) const {
    return std::any_of(slots_.begin(), slots_.end(),
                       [&](const auto& s) { return s->entry.id == id; });
}

std::expected<std::shared_ptr<const Dataset>, protocol::ProtocolError> DatasetStore::get(
    std::string_view id) {
    for (auto& s : slots_) {
        if (s->entry.id != id)
            continue;
        std::lock_guard lock(s->mutex);
        if (!s->dataset) {
            try {
                s->dataset = build_dataset(s->entry);
            } catch (const std::exception& e) {
                return std::unexpected(protocol::ProtocolError{
                    protocol::ErrorCode::load_failed,
                    fmt::format("dataset \"{}\" could not be built: {}", id, e.what()),
                    {},
                    "dataset"});
            }
        }
        return s->dataset;
    }
    return std::unexpected(protocol::ProtocolError{
        protocol::ErrorCode::unknown_dataset, fmt::format("no dataset \"{}\"", id), {}, "dataset"});
}

}  // namespace tc

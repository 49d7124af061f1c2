#include "gl/gl_backend.hpp"

#include <fmt/format.h>
#include <map>
#include <optional>

#include "core/log.hpp"
#include "gl/renderer.hpp"

namespace tc::gl {
namespace {

class GlBackend final : public RenderBackend {
  public:
    GlBackend(EglPlatform platform, Renderer renderer, GpuOptions options, ReadbackReport readback)
        : platform_(std::move(platform)),
          renderer_(std::move(renderer)),
          options_(options),
          readback_(std::move(readback)) {}
    const ReadbackReport& readback() const { return readback_; }
    BackendInfo info() const override {
        return {platform_.renderer(), platform_.gl_version(), platform_.description(),
                readback_.summary()};
    }

    std::expected<std::uint64_t, std::string> prepare(const DatasetLease& dataset) override {
        if (auto it = resident_.find(dataset->id); it != resident_.end()) {
            if (it->second.serial == dataset->serial) {
                it->second.lease = dataset;
                return it->second.bytes();
            }
            resident_.erase(it);  // a new load of the same id
        }
        const Dataset& d = *dataset;
        const std::uint64_t need =
            d.dti->grid.voxel_count() * tensor_bytes_per_voxel(options_.tensor_precision) +
            (d.mri ? d.mri->grid.voxel_count() * mri_bytes_per_voxel(options_.mri_format) : 0);
        if (auto room = make_room(need, d.id); !room)
            return std::unexpected(room.error());
        auto gpu = renderer_.upload(d.dti.get(), d.mri.get(), options_.tensor_precision,
                                    options_.mri_format);
        if (!gpu)
            return std::unexpected(gpu.error());
        Entry e;
        e.serial = dataset->serial;
        e.lease = dataset;
        e.gpu = std::move(*gpu);
        Entry& resident = resident_.emplace(d.id, std::move(e)).first->second;
        if (!warmed_up_) {
            // Drivers (llvmpipe among them) compile a program at its first draw: pay that here,
            // not in the first frame a user asked for.
            protocol::Scene tiny;
            tiny.viewport = {1, 1};
            tiny.quality.precision = options_.tensor_precision;  // no second upload
            if (auto w = renderer_.render(resident.gpu, tiny, d.default_camera); !w) {
                return std::unexpected(w.error());
            }
            warmed_up_ = true;
        }
        const GpuTensorVolume& tensors =
            *resident.gpu.tensors[options_.tensor_precision == TensorPrecision::fp32 ? 0 : 1];
        log_info(
            "uploaded dataset \"{}\": {}x{}x{} tensors ({}, stored / {:g}; {} non-finite voxels "
            "zeroed){}; {:.1f} MiB of textures, {:.1f} MiB resident in all",
            d.id, d.dti->grid.dims.x, d.dti->grid.dims.y, d.dti->grid.dims.z,
            to_string(options_.tensor_precision), tensors.scale, tensors.non_finite_voxels,
            resident.gpu.mri
                ? fmt::format(", {}x{}x{} MRI ({})", d.mri->grid.dims.x, d.mri->grid.dims.y,
                              d.mri->grid.dims.z, to_string(options_.mri_format))
                : std::string(),
            resident.bytes() / 1048576.0, resident_bytes() / 1048576.0);
        return resident.bytes();
    }

    void release(const std::string& id) override {
        // Only if no session uses it: a reload of the same id may have been uploaded since the
        // release was posted.
        auto it = resident_.find(id);
        if (it != resident_.end() && it->second.lease.expired()) {
            resident_.erase(it);
            log_info("released the GPU copy of dataset \"{}\"", id);
        }
    }

    std::expected<Image, std::string> render(const DatasetLease& dataset,
                                             const protocol::Scene& scene,
                                             const protocol::Camera& camera,
                                             BackendTimings& timings) override {
        return render_maybe_region(dataset, scene, camera, timings, std::nullopt);
    }
    bool renders_regions() const override { return true; }
    std::expected<Image, std::string> render_region(const DatasetLease& dataset,
                                                    const protocol::Scene& scene,
                                                    const protocol::Camera& camera,
                                                    const PixelRegion& region,
                                                    BackendTimings& timings) override {
        return render_maybe_region(
            dataset, scene, camera, timings,
            std::array<int, 4>{region.x, region.y, region.width, region.height});
    }
    std::expected<Image, std::string> render_maybe_region(
        const DatasetLease& dataset, const protocol::Scene& scene, const protocol::Camera& camera,
        BackendTimings& timings, const std::optional<std::array<int, 4>>& region) {
        if (auto ok = prepare(dataset); !ok)
            return std::unexpected(ok.error());
        Entry& e = resident_.at(dataset->id);
        // Textures this scene makes on first use (the other precision, the fast solver's
        // eigensystems, MRI gradients) count against the budget like the rest.
        if (const std::uint64_t extra = lazy_bytes(e.gpu, *dataset, scene); extra > 0) {
            if (auto room = make_room(extra, dataset->id); !room)
                return std::unexpected(room.error());
        }
        // The sources live as long as the lease; lazy resources are made from them here only.
        e.gpu.dti_source = dataset->dti.get();
        e.gpu.mri_source = dataset->mri.get();
        FrameTimings t;
        const std::uint64_t compiles = renderer_.program_cache_stats().compiles;
        auto img = renderer_.render(e.gpu, scene, camera, &t, region);
        if (const ProgramCacheStats c = renderer_.program_cache_stats(); c.compiles != compiles) {
            log_debug(
                "program cache: {} variants ({:.0f} MiB estimated), {} compiles, {} evictions, {} "
                "passes drawn with a broader variant",
                c.programs, static_cast<double>(c.bytes) / 1048576.0, c.compiles, c.evictions,
                c.fallback_passes);
        }
        timings.render_ms = t.render_ms;
        timings.readback_ms = t.readback_ms;
        timings.deferred = t.deferred;
        return img;
    }

    std::uint64_t resident_bytes() const override {
        std::uint64_t total = 0;
        for (const auto& [id, e] : resident_)
            total += e.bytes();
        return total;
    }

  private:
    static std::uint64_t lazy_bytes(const GpuDataset& g, const Dataset& d,
                                    const protocol::Scene& s) {
        std::uint64_t extra = 0;
        const protocol::SceneNeeds needs = protocol::scene_needs(s, d.mri != nullptr);
        const std::size_t pi = s.quality.precision == TensorPrecision::fp32 ? 0 : 1;
        const auto& slot = s.quality.solver == protocol::Solver::fast ? g.eigen[pi] : g.tensors[pi];
        if (needs.tensors && !slot)
            extra += d.dti->grid.voxel_count() * tensor_bytes_per_voxel(s.quality.precision);
        if (needs.gradients && !(g.mri && g.mri->gradient))
            extra += d.mri->grid.voxel_count() * 8;
        return extra;
    }

    struct Entry {
        std::uint64_t serial = 0;  // the load it came from
        std::weak_ptr<const Dataset> lease;
        GpuDataset gpu;
        std::uint64_t bytes() const { return gpu.bytes(); }
    };

    std::expected<void, std::string> make_room(std::uint64_t need, const std::string& loading) {
        for (;;) {
            const std::uint64_t used = resident_bytes();
            if (used + need <= options_.budget_bytes)
                return {};
            auto victim = resident_.end();
            for (auto it = resident_.begin(); it != resident_.end(); ++it) {
                if (it->first != loading && it->second.lease.expired()) {
                    victim = it;
                    break;
                }
            }
            if (victim == resident_.end()) {
                std::string holders;
                for (const auto& [id, e] : resident_) {
                    holders += fmt::format("{}\"{}\" ({:.1f} MiB)", holders.empty() ? "" : ", ", id,
                                           e.bytes() / 1048576.0);
                }
                return std::unexpected(fmt::format(
                    "its textures need {:.1f} MiB but the GPU memory budget is {:.1f} MiB and "
                    "{:.1f} MiB is held by datasets in use: {}",
                    need / 1048576.0, options_.budget_bytes / 1048576.0, used / 1048576.0,
                    holders.empty() ? "none" : holders));
            }
            log_info("evicting the GPU copy of unused dataset \"{}\"", victim->first);
            resident_.erase(victim);
        }
    }

    // Declaration order matters: textures and programs are destroyed before the context.
    EglPlatform platform_;
    Renderer renderer_;
    GpuOptions options_;
    std::map<std::string, Entry, std::less<>> resident_;
    bool warmed_up_ = false;
    ReadbackReport readback_;
};

}  // namespace

std::optional<ReadbackChoice> readback_from_string(std::string_view name) {
    if (name == "auto")
        return ReadbackChoice::automatic;
    if (name == "sync")
        return ReadbackChoice::sync;
    if (name == "pbo")
        return ReadbackChoice::pbo;
    return std::nullopt;
}

std::string_view to_string(ReadbackChoice c) {
    return c == ReadbackChoice::automatic ? "auto" : c == ReadbackChoice::sync ? "sync" : "pbo";
}

std::string ReadbackReport::summary() const {
    if (requested != ReadbackChoice::automatic)
        return fmt::format("{} (requested)", to_string(chosen));
    if (!measured)
        return fmt::format("{} (measurement failed: {})", to_string(chosen), failure);
    return fmt::format("sync {:.2f} ms, pbo {:.2f} ms at {}x{} -> {}", measured->sync_ms,
                       measured->pbo_ms, measured->width, measured->height, to_string(chosen));
}

ReadbackReport choose_readback(Renderer& renderer, ReadbackChoice choice) {
    ReadbackReport r;
    r.requested = choice;
    if (choice == ReadbackChoice::automatic) {
        if (auto m = renderer.measure_readback(kReadbackProbeWidth, kReadbackProbeHeight)) {
            r.measured = *m;
            r.chosen = m->faster();
        } else {
            r.failure = m.error();
            r.chosen = Readback::sync;
        }
    } else {
        r.chosen = choice == ReadbackChoice::pbo ? Readback::pbo : Readback::sync;
    }
    renderer.set_readback(r.chosen);
    if (r.failure.empty())
        log_info("readback: {}", r.summary());
    else
        log_warn("readback: {}", r.summary());
    return r;
}

std::optional<ReadbackReport> readback_report(const RenderBackend& backend) {
    if (const auto* gl = dynamic_cast<const GlBackend*>(&backend))
        return gl->readback();
    return std::nullopt;
}

std::expected<std::unique_ptr<RenderBackend>, std::string> make_gl_backend(
    const EglPlatform::Options& options, const GpuOptions& gpu) {
    auto platform = EglPlatform::create(options);
    if (!platform)
        return std::unexpected(platform.error());
    log_info("OpenGL via {}: GL_RENDERER = {}; GL_VERSION = {}", platform->description(),
             platform->renderer(), platform->gl_version());
    // The render service parks a deferred frame and serves others while its variant is
    // prepared (RendererConfig::defer_new_variants).
    RendererConfig config = gpu.renderer;
    config.defer_new_variants = true;
    auto renderer = Renderer::create(ShaderLibrary::embedded(), config);
    if (!renderer)
        return std::unexpected(renderer.error());
    log_info("program cache: up to {} variants and {} MiB; new variants compiled {}",
             gpu.renderer.program_cache.max_programs, gpu.renderer.program_cache.max_bytes >> 20,
             renderer->program_cache_stats().async_compile
                 ? "on a compile thread (a broader variant draws meanwhile where one is cached)"
                 : "on the render thread");
    ReadbackReport readback = choose_readback(*renderer, gpu.readback);
    return std::make_unique<GlBackend>(std::move(*platform), std::move(*renderer), gpu,
                                       std::move(readback));
}

}  // namespace tc::gl

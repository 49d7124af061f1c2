// tensorcast-server: the headless render server, and offline tools.

#include <fmt/format.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include <boost/program_options.hpp>
#include <nlohmann/json.hpp>

#include "core/log.hpp"
#include "data/datasets.hpp"
#include "gl/gl_backend.hpp"
#include "net/auth.hpp"
#include "raycast/tensor_solvers.hpp"
#include "serve.hpp"
#include "volume/dti_fit.hpp"
#include "volume/nifti_io.hpp"
#include "volume/volume_file.hpp"
#include "volume/volume_loader.hpp"

namespace po = boost::program_options;

namespace {

using tc::serve::kExitData;
using tc::serve::kExitOk;
using tc::serve::kExitUsage;

std::string orientation_code(const glm::dmat4& a) {
    std::string code;
    for (int c = 0; c < 3; ++c) {
        const glm::dvec3 v(a[c]);
        int axis = 0;
        for (int k = 1; k < 3; ++k) {
            if (std::abs(v[k]) > std::abs(v[axis]))
                axis = k;
        }
        static constexpr const char* kPos = "RAS";
        static constexpr const char* kNeg = "LPI";
        code += v[axis] >= 0 ? kPos[axis] : kNeg[axis];
    }
    return code;
}

int info(int argc, char** argv) {
    if (argc < 2 || std::string(argv[1]) == "--help" || std::string(argv[1]) == "-h") {
        std::cout << "Usage: tensorcast-server info FILE...\n\n"
                     "Prints what each volume file is: format, data type, dimensions, voxel size,\n"
                     "the voxel-to-world transform and where it came from, the world box, the\n"
                     "tensor layout that would be detected, the value range and the number of\n"
                     "NaN/Inf values, and the warnings a load would give (no orientation, ...).\n"
                     "Reads NIfTI-1/2 (.nii, .nii.gz, .hdr/.img), ANALYZE 7.5 (.hdr/.img) and\n"
                     "NRRD (.nrrd, .nhdr). Exit status 5 when any file cannot be read.\n";
        return argc < 2 ? kExitUsage : kExitOk;
    }
    int status = kExitOk;
    for (int f = 1; f < argc; ++f) {
        const std::string path = argv[f];
        auto v = tc::read_volume(path);
        if (!v) {
            std::cout << path << "\n  error        " << v.error() << "\n";
            status = kExitData;
            continue;
        }
        const auto& h = v->header;
        const auto stats = tc::value_stats(v->data);
        std::cout << path << "\n";
        std::cout << fmt::format(
            "  format       {} ({}{})\n", h.format, h.datatype,
            h.scl_slope != 1.0 || h.scl_inter != 0.0
                ? fmt::format(", scaled by {:g} + {:g}", h.scl_slope, h.scl_inter)
                : std::string());
        std::cout << fmt::format(
            "  dimensions   {} x {} x {}{}\n", h.dims[0], h.dims[1], h.dims[2],
            h.components > 1 ? fmt::format(", {} components", h.components) : std::string());
        std::cout << fmt::format("  voxel size   {:.4g} x {:.4g} x {:.4g} mm\n", h.voxel_mm.x,
                                 h.voxel_mm.y, h.voxel_mm.z);
        std::cout << fmt::format("  transform    {} (orientation {})\n", h.transform_source,
                                 orientation_code(h.voxel_to_world));
        for (int r = 0; r < 3; ++r) {
            std::cout << fmt::format("               [{:9.4f} {:9.4f} {:9.4f} {:10.4f}]\n",
                                     h.voxel_to_world[0][r], h.voxel_to_world[1][r],
                                     h.voxel_to_world[2][r], h.voxel_to_world[3][r]);
        }
        tc::Grid g;
        g.dims = {static_cast<int>(h.dims[0]), static_cast<int>(h.dims[1]),
                  static_cast<int>(h.dims[2])};
        g.voxel_to_world = h.voxel_to_world;
        glm::dvec3 lo, hi;
        g.world_bounds(lo, hi);
        std::cout << fmt::format(
            "  world box    x {:.1f}..{:.1f}, y {:.1f}..{:.1f}, z {:.1f}..{:.1f} mm (RAS)\n", lo.x,
            hi.x, lo.y, hi.y, lo.z, hi.z);
        if (h.intent_code != 0 || !h.intent_name.empty()) {
            std::cout << fmt::format("  intent       {}{}\n", h.intent_code,
                                     h.intent_name.empty() ? "" : " (" + h.intent_name + ")");
        }
        if (!h.description.empty())
            std::cout << "  description  " << h.description << "\n";
        if (h.measurement_frame)
            std::cout << "  measurement frame present (rotated into world on load)\n";
        std::string kind;
        if (h.components == 1) {
            kind = "scalar volume (MRI or mask)";
        } else if (auto t = tc::interpret_tensor_header(h, tc::TensorLayout::automatic,
                                                        tc::TensorFrame::automatic)) {
            kind = fmt::format("tensor volume: layout {}, frame {} ({})", tc::to_string(t->layout),
                               tc::to_string(t->frame), t->reason);
        } else if (h.components == 6) {
            kind = "tensor volume of unknown order: set \"layout\" to fsl or mrtrix";
        } else {
            kind = fmt::format("a series of {} volumes (raw DWI: give it bval and bvec)",
                               h.components);
        }
        std::cout << "  content      " << kind << "\n";
        std::cout << fmt::format("  values       {:.6g} .. {:.6g}; {} NaN/Inf of {}\n", stats.min,
                                 stats.max, stats.non_finite, v->data.size());
        for (const auto& w : h.warnings)
            std::cout << "  warning      " << w << "\n";
    }
    return status;
}

std::expected<std::string, std::string> slurp(const std::string& path) {
    std::ifstream in(path);
    if (!in)
        return std::unexpected(fmt::format("{}: cannot open the file", path));
    std::stringstream ss;
    ss << in.rdbuf();
    return ss.str();
}

int fit(int argc, char** argv) {
    std::string dwi, bval, bvec, mask, method = "wls", out_tensor, out_fa, out_evals, out_v1;
    int threads = 0;
    double b0 = 50.0;
    po::options_description opts("fit options");
    opts.add_options()("help,h", "show this help")("dwi", po::value(&dwi)->required(),
                                                   "4-D DWI NIfTI (.nii or .nii.gz)")(
        "bval", po::value(&bval)->required(), "FSL bval file")("bvec", po::value(&bvec)->required(),
                                                               "FSL bvec file")(
        "mask", po::value(&mask), "brain mask NIfTI (non-zero = fit); default: every voxel")(
        "method", po::value(&method)->default_value(method), "ols or wls (log-linear)")(
        "b0-threshold", po::value(&b0)->default_value(b0), "b below this (s/mm^2) counts as b0")(
        "threads", po::value(&threads)->default_value(threads), "0: all cores")(
        "out-tensor", po::value(&out_tensor), "tensor, 6 volumes in FSL order xx xy xz yy yz zz")(
        "out-fa", po::value(&out_fa), "fractional anisotropy")(
        "out-evals", po::value(&out_evals), "eigenvalues, 3 volumes, descending")(
        "out-v1", po::value(&out_v1), "major eigenvector, 3 volumes");
    po::variables_map vm;
    try {
        po::store(po::command_line_parser(argc, argv).options(opts).run(), vm);
        if (vm.count("help")) {
            std::cout
                << "Usage: tensorcast-server fit --dwi F --bval F --bvec F [--mask F]\n"
                   "         [--method ols|wls] --out-tensor F --out-fa F --out-evals F "
                   "--out-v1 F\n\n"
                   "Fits diffusion tensors to raw DWI. Outputs are float32 NIfTI with the DWI's\n"
                   "geometry. Tensors and vectors are in the frame of the bvec file: for "
                   "FSL-style\n"
                   "bvecs (dcm2niix, FSL) that is the image's voxel axes, with x negated when the\n"
                   "image's voxel-to-world matrix has a positive determinant -- exactly what "
                   "FSL's\n"
                   "dtifit writes. Units: mm^2/s for b in s/mm^2.\n\n"
                << opts << "\nExit codes: 0 written, 2 bad command line, 5 bad input or output.\n";
            return kExitOk;
        }
        po::notify(vm);
    } catch (const po::error& e) {
        std::cerr << "tensorcast-server fit: " << e.what()
                  << "\n(see tensorcast-server fit --help)\n";
        return kExitUsage;
    }
    if (method != "ols" && method != "wls") {
        std::cerr << "tensorcast-server fit: --method must be ols or wls\n";
        return kExitUsage;
    }
    if (out_tensor.empty() && out_fa.empty() && out_evals.empty() && out_v1.empty()) {
        std::cerr << "tensorcast-server fit: give at least one of --out-tensor, --out-fa, "
                     "--out-evals, --out-v1\n";
        return kExitUsage;
    }
    auto fail = [](const std::string& msg) {
        std::cerr << "tensorcast-server fit: " << msg << "\n";
        return kExitData;
    };
    const auto t0 = std::chrono::steady_clock::now();
    auto bval_text = slurp(bval);
    if (!bval_text)
        return fail(bval_text.error());
    auto bvec_text = slurp(bvec);
    if (!bvec_text)
        return fail(bvec_text.error());
    auto table = tc::parse_fsl_gradients(*bval_text, *bvec_text);
    if (!table)
        return fail(fmt::format("{} / {}: {}", bval, bvec, table.error()));
    auto vol = tc::read_nifti(dwi);
    if (!vol)
        return fail(vol.error());
    if (static_cast<std::size_t>(vol->dims[3]) != table->bvals.size()) {
        return fail(fmt::format("{} has {} volumes but {} lists {} b-values", dwi, vol->dims[3],
                                bval, table->bvals.size()));
    }
    const std::size_t voxels = vol->voxels_per_volume();
    std::vector<unsigned char> mask_bytes;
    if (!mask.empty()) {
        auto m = tc::read_nifti(mask);
        if (!m)
            return fail(m.error());
        if (m->voxels_per_volume() != voxels) {
            return fail(fmt::format("{}: the mask's grid differs from the DWI's", mask));
        }
        mask_bytes.resize(voxels);
        for (std::size_t i = 0; i < voxels; ++i)
            mask_bytes[i] = m->data[i] != 0.0f;
    }
    tc::FitOptions options;
    options.method = method == "ols" ? tc::FitMethod::ols : tc::FitMethod::wls;
    options.b0_threshold = b0;
    options.threads = threads;
    const bool tty = ::isatty(STDERR_FILENO) != 0;
    int last = -1;
    options.progress = [&](double f) {
        const int pct = static_cast<int>(f * 100.0);
        if (pct == last || (!tty && pct % 25 != 0))
            return;
        last = pct;
        std::cerr << (tty ? "\r" : "") << "fitting: " << pct << "%" << (tty ? "" : "\n")
                  << std::flush;
    };
    auto fitter = tc::TensorFitter::create(*table, options);
    if (!fitter)
        return fail(fmt::format("{} / {}: {}", bval, bvec, fitter.error()));
    const auto tensors = fitter->fit_volume(vol->data, voxels, mask_bytes);
    if (tty)
        std::cerr << "\n";
    auto write = [&](const std::string& path, int nvol, auto&& fill) -> bool {
        if (path.empty())
            return true;
        tc::NiftiVolume out;
        out.dims = {vol->dims[0], vol->dims[1], vol->dims[2], nvol};
        out.data.assign(voxels * static_cast<std::size_t>(nvol), 0.0f);
        for (std::size_t i = 0; i < voxels; ++i)
            fill(i, out.data);
        if (auto ok = tc::write_nifti(path, out, dwi); !ok) {
            std::cerr << "tensorcast-server fit: " << ok.error() << "\n";
            return false;
        }
        return true;
    };
    std::vector<tc::EigenResult<double>> eig(voxels);
    for (std::size_t i = 0; i < voxels; ++i) {
        const auto& t = tensors[i];
        eig[i] = tc::eigen_robust(tc::Tensor6<double>{t.xx, t.xy, t.xz, t.yy, t.yz, t.zz});
    }
    const bool ok = write(out_tensor, 6,
                          [&](std::size_t i, std::vector<float>& d) {
                              const auto& t = tensors[i];
                              const float c[6] = {t.xx, t.xy, t.xz, t.yy, t.yz, t.zz};
                              for (int k = 0; k < 6; ++k)
                                  d[static_cast<std::size_t>(k) * voxels + i] = c[k];
                          }) &&
                    write(out_fa, 1,
                          [&](std::size_t i, std::vector<float>& d) {
                              d[i] = static_cast<float>(tc::anisotropy(eig[i].values).fa);
                          }) &&
                    write(out_evals, 3,
                          [&](std::size_t i, std::vector<float>& d) {
                              for (int k = 0; k < 3; ++k)
                                  d[static_cast<std::size_t>(k) * voxels + i] =
                                      static_cast<float>(eig[i].values[k]);
                          }) &&
                    write(out_v1, 3, [&](std::size_t i, std::vector<float>& d) {
                        const bool zero = eig[i].values.x == 0.0 && eig[i].values.z == 0.0;
                        for (int k = 0; k < 3; ++k) {
                            d[static_cast<std::size_t>(k) * voxels + i] =
                                zero ? 0.0f : static_cast<float>(eig[i].e1[k]);
                        }
                    });
    if (!ok)
        return kExitData;
    const double secs =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::cerr << fmt::format("fitted {} voxels ({} volumes, {} b0) by {} in {:.2f} s\n",
                             mask_bytes.empty() ? voxels
                                                : static_cast<std::size_t>(std::count(
                                                      mask_bytes.begin(), mask_bytes.end(), 1)),
                             table->bvals.size(), fitter->b0_count(), method, secs);
    return kExitOk;
}

/// `tensorcast-server token NAME ROLE`: a new random token and the entry for a tokens file.
int token(int argc, char** argv) {
    if (argc >= 2 && (std::string(argv[1]) == "--help" || std::string(argv[1]) == "-h")) {
        std::cout << "Usage: tensorcast-server token NAME ROLE\n\n"
                     "Prints a new random token (give it to the user) and, on the next line, the\n"
                     "entry for the --tokens file, which holds only the token's SHA-256.\n"
                     "ROLE is viewer, presenter or admin.\n";
        return kExitOk;
    }
    if (argc != 3) {
        std::cerr << "Usage: tensorcast-server token NAME ROLE (tensorcast-server token --help)\n";
        return kExitUsage;
    }
    const std::string name = argv[1];
    const auto role = tc::role_from_string(argv[2]);
    if (name.empty() || !role) {
        std::cerr << "tensorcast-server token: NAME must not be empty and ROLE must be viewer, "
                     "presenter or admin\n";
        return kExitUsage;
    }
    auto t = tc::generate_token();
    if (!t) {
        std::cerr << "tensorcast-server token: " << t.error() << "\n";
        return kExitData;
    }
    const nlohmann::json entry{{"name", name},
                               {"role", std::string(tc::to_string(*role))},
                               {"sha256", tc::TokenStore::sha256_hex(*t)}};
    std::cout << *t << "\n" << entry.dump() << "\n";
    return kExitOk;
}

}  // namespace

int main(int argc, char** argv) {
    std::signal(SIGPIPE, SIG_IGN);
    const std::string cmd = argc > 1 ? argv[1] : "";
    if (cmd == "serve") {
        auto config = tc::serve::parse_serve_command_line(argc - 1, argv + 1);
        if (!config)
            return config.error();  // printed (or the help was asked for: 0)
        return tc::serve::run_server(std::move(*config));
    }
    if (cmd == "fit") {
        return fit(argc - 1, argv + 1);
    }
    if (cmd == "info") {
        return info(argc - 1, argv + 1);
    }
    if (cmd == "token") {
        return token(argc - 1, argv + 1);
    }
    if (cmd == "--version") {
        std::cout << "tensorcast-server " TENSORCAST_VERSION "\n";
        return kExitOk;
    }
    if (cmd == "--help" || cmd == "-h" || cmd == "help") {
        std::cout << "Usage: tensorcast-server COMMAND [options]\n\n"
                     "Commands:\n"
                     "  serve    run the render server (tensorcast-server serve --help)\n"
                     "  fit      fit tensors to raw DWI (tensorcast-server fit --help)\n"
                     "  info     describe volume files (tensorcast-server info --help)\n"
                     "  token    make a client token (tensorcast-server token --help)\n\n"
                     "  --help     this text\n"
                     "  --version  print the version\n";
        return kExitOk;
    }
    std::cerr << (cmd.empty() ? std::string("tensorcast-server: a command is required")
                              : fmt::format("tensorcast-server: unknown command \"{}\"", cmd))
              << "\nUsage: tensorcast-server serve (--tokens FILE | --open) [--listen HOST:PORT]\n"
                 "       tensorcast-server --help\n";
    return kExitUsage;
}

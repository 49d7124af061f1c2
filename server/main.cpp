// tensorcast-server: the headless render server, and offline tools.

#include <fmt/format.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <future>
#include <iostream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>
#include <boost/asio/ssl/context.hpp>
#include <boost/program_options.hpp>
#include <nlohmann/json.hpp>

#include "core/datasets.hpp"
#include "core/dti_fit.hpp"
#include "core/log.hpp"
#include "core/nifti_io.hpp"
#include "core/tensor_solvers.hpp"
#include "core/volume_file.hpp"
#include "core/volume_loader.hpp"
#include "gl/gl_backend.hpp"
#include "net/auth.hpp"
#include "net/bookmarks.hpp"
#include "net/metrics.hpp"
#include "net/render_service.hpp"
#include "net/server.hpp"

namespace po = boost::program_options;

namespace {

constexpr int kExitOk = 0;
constexpr int kExitUsage = 2;
constexpr int kExitNoGl = 3;
constexpr int kExitNetwork = 4;
constexpr int kExitData = 5;

void print_usage(const po::options_description& serve) {
    std::cout
        << "Usage: tensorcast-server serve (--tokens FILE | --open) [options]\n"
           "       tensorcast-server --help | --version\n\n"
           "Runs the headless DTI render server. Clients connect over WebSocket at\n"
           "ws://HOST:PORT/v1 (wss:// with --tls-cert/--tls-key; protocol/PROTOCOL.md);\n"
           "GET /healthz and GET /metrics are served on the same port. The built-in dataset\n"
           "\"phantom\" is always offered. Clients need a token from --tokens FILE, unless the\n"
           "server is started --open, which only a loopback --listen address allows.\n\n"
        << serve
        << "\nExit codes: 0 clean shutdown, 2 bad command line, 3 no OpenGL 4.3 context,\n"
           "            4 cannot listen, 5 bad catalogue or dataset.\n"
           "Environment: TENSORCAST_EGL=device|surfaceless forces one EGL path.\n";
}

/// The client binary next to this build, for the hint printed at start.
std::string client_hint() {
    std::error_code ec;
    const auto self = std::filesystem::canonical("/proc/self/exe", ec);
    if (!ec) {
        const auto candidate = self.parent_path().parent_path() / "client_cli" / "tensorcast";
        if (std::filesystem::exists(candidate, ec)) {
            auto rel = std::filesystem::relative(candidate, std::filesystem::current_path(), ec);
            return ec ? candidate.string() : rel.string();
        }
    }
    return "tensorcast";
}

/// $XDG_STATE_HOME/tensorcast/bookmarks.db, else ~/.local/state/tensorcast/bookmarks.db, else
/// ./tensorcast-bookmarks.db.
std::string default_bookmarks_db() {
    if (const char* x = std::getenv("XDG_STATE_HOME"); x && *x)
        return (std::filesystem::path(x) / "tensorcast" / "bookmarks.db").string();
    if (const char* h = std::getenv("HOME"); h && *h)
        return (std::filesystem::path(h) / ".local" / "state" / "tensorcast" / "bookmarks.db")
            .string();
    return "tensorcast-bookmarks.db";
}

int serve(int argc, char** argv) {
    std::string listen = "127.0.0.1:8700";
    std::string catalog;
    std::string log_level = "info";
    unsigned threads = 2;
    double cpu_budget_mb = 16384, keep_unused_s = 0, gpu_budget_mb = 4096;
    std::string tensor_precision = "fp16", mri_format = "unorm16";
    std::string tokens_file, tls_cert, tls_key, log_format = "text", audit_file;
    std::string interactive_preset = "interactive", interactive_subsampling = "420";
    std::string readback = "auto";
    long program_cache = static_cast<long>(tc::gl::ProgramCacheLimits{}.max_programs);
    double program_cache_mb = static_cast<double>(tc::gl::ProgramCacheLimits{}.max_bytes >> 20);
    tc::ServerConfig cfg;
    int settle_ms = static_cast<int>(cfg.settle.count());
    double hello_timeout_s = 5, idle_timeout_s = 300, shutdown_grace_s = 5, http_timeout_s = 5;
    double gsamples_viewer = cfg.max_frame_samples_viewer / 1e9,
           gsamples_presenter = cfg.max_frame_samples_presenter / 1e9,
           gsamples_admin = cfg.max_frame_samples_admin / 1e9,
           tile_msamples = cfg.tile_samples / 1e6;
    unsigned encoder_threads = 0;
    std::string bookmarks_db = default_bookmarks_db();
    tc::BookmarkLimits bookmark_limits = tc::BookmarkLimits::server_defaults();
    double bookmarks_db_max_mb = 0;
    double rejoin_grace_s = 30, stall_timeout_s = 15;
    po::options_description opts("serve options");
    opts.add_options()("help,h", "show this help")(
        "listen", po::value(&listen)->default_value(listen),
        "HOST:PORT to listen on; port 0 picks a free port (printed on the first line)")(
        "catalog", po::value(&catalog), "JSON catalogue of datasets beyond the built-in phantom")(
        "threads", po::value(&threads)->default_value(threads), "network threads (1-64)")(
        "cpu-budget-mb", po::value(&cpu_budget_mb)->default_value(cpu_budget_mb),
        "CPU memory for loaded volumes; a load beyond it evicts unused datasets, else fails")(
        "keep-unused-s", po::value(&keep_unused_s)->default_value(keep_unused_s),
        "keep a dataset this long after its last session lets go (0: release at once)")(
        "gpu-budget-mb", po::value(&gpu_budget_mb)->default_value(gpu_budget_mb),
        "texture memory for datasets; beyond it unused datasets' textures are evicted, else the "
        "load fails")("tensor-precision",
                      po::value(&tensor_precision)->default_value(tensor_precision),
                      "tensor textures made at load: fp32 (24 bytes/voxel) or fp16 (12); a scene "
                      "whose quality.precision names the other gets it on first use")(
        "mri-format", po::value(&mri_format)->default_value(mri_format),
        "MRI textures: unorm8 (1 byte/voxel), unorm16 (2) or float32 (4)")(
        "program-cache", po::value(&program_cache)->default_value(program_cache),
        "shader program variants (one per feature combination) kept compiled; beyond it the least "
        "recently used is deleted")(
        "program-cache-mb", po::value(&program_cache_mb)->default_value(program_cache_mb),
        "memory for the kept program variants (llvmpipe: about 4.3 MB each)")(
        "log-level", po::value(&log_level)->default_value(log_level), "debug, info, warn or error")(
        "log-format", po::value(&log_format)->default_value(log_format),
        "text or json (one object per line)")(
        "audit-log", po::value(&audit_file),
        "also append the audit lines (who opened which dataset, when) to this file")(
        "tokens", po::value(&tokens_file),
        "JSON file of tokens and roles: {\"tokens\":[{\"name\",\"role\",\"token\" or "
        "\"sha256\"}]}")(
        "open", "serve without tokens (every client is admin); only on a loopback address")(
        "tls-cert", po::value(&tls_cert), "PEM certificate chain: serve wss:// (needs --tls-key)")(
        "tls-key", po::value(&tls_key), "PEM private key of --tls-cert")(
        "settle-ms", po::value(&settle_ms)->default_value(settle_ms),
        "stream: this long without an update, the next frame is full quality")(
        "interactive-preset", po::value(&interactive_preset)->default_value(interactive_preset),
        "stream: the quality preset while updates arrive")(
        "interactive-jpeg-quality",
        po::value(&cfg.interactive_jpeg_quality)->default_value(cfg.interactive_jpeg_quality),
        "stream: JPEG quality while updates arrive (1..100)")(
        "interactive-subsampling",
        po::value(&interactive_subsampling)->default_value(interactive_subsampling),
        "stream: JPEG chroma while updates arrive: 420 or 444 (labelled in every frame)")(
        "full-jpeg-quality",
        po::value(&cfg.full_jpeg_quality)->default_value(cfg.full_jpeg_quality),
        "the full-quality frame's JPEG quality (4:4:4)")(
        "max-frames-in-flight",
        po::value(&cfg.max_frames_in_flight)->default_value(cfg.max_frames_in_flight),
        "stream frames a client may leave unacknowledged (1..16)")(
        "rate-limit", po::value(&cfg.rate_per_s)->default_value(cfg.rate_per_s),
        "messages per second per connection, sustained")(
        "rate-burst", po::value(&cfg.rate_burst)->default_value(cfg.rate_burst),
        "messages a connection may send at once beyond the rate")(
        "hello-timeout-s", po::value(&hello_timeout_s)->default_value(hello_timeout_s),
        "close a connection that has not said hello after this long")(
        "max-frame-gsamples-viewer", po::value(&gsamples_viewer)->default_value(gsamples_viewer),
        "the most one frame of a viewer may cost, in 10^9 ray samples (pixels x samples along "
        "the tensor grid's diagonal); 0: no limit")(
        "max-frame-gsamples-presenter",
        po::value(&gsamples_presenter)->default_value(gsamples_presenter),
        "the same for a presenter")("max-frame-gsamples-admin",
                                    po::value(&gsamples_admin)->default_value(gsamples_admin),
                                    "the same for an admin (and every client of an --open server)")(
        "tile-msamples", po::value(&tile_msamples)->default_value(tile_msamples),
        "frames over this many 10^6 ray samples are rendered in bands of about that cost, "
        "between other clients' frames (smaller while others ask for frames: half of theirs, "
        "at least 1/16 of this; 0: every frame whole)")(
        "http-timeout-s", po::value(&http_timeout_s)->default_value(http_timeout_s),
        "close a connection whose TLS handshake and HTTP request (up to the WebSocket upgrade) "
        "take longer")("max-connections",
                       po::value(&cfg.max_connections)->default_value(cfg.max_connections),
                       "WebSocket connections at once; an upgrade beyond them gets HTTP 503")(
        "max-pending", po::value(&cfg.max_pending)->default_value(cfg.max_pending),
        "connections not yet authenticated (before a valid hello); beyond them the oldest is "
        "closed to make room")(
        "max-pending-per-address",
        po::value(&cfg.max_pending_per_address)->default_value(cfg.max_pending_per_address),
        "connections not yet authenticated from one address; beyond them a new one is closed")(
        "idle-timeout-s", po::value(&idle_timeout_s)->default_value(idle_timeout_s),
        "close a connection that has sent nothing for this long")(
        "shutdown-grace-s", po::value(&shutdown_grace_s)->default_value(shutdown_grace_s),
        "on SIGTERM/SIGINT: time for the frames in flight before connections are cut")(
        "encoder-threads", po::value(&encoder_threads)->default_value(encoder_threads),
        "frame encoders (0: one per core beyond the render thread, at least 1)")(
        "readback", po::value(&readback)->default_value(readback),
        "frame readback: auto (measured at start), sync (glReadPixels) or pbo")(
        "stall-timeout-s", po::value(&stall_timeout_s)->default_value(stall_timeout_s),
        "close a client whose stream frame waits this long for its ack (not_reading)")(
        "bookmarks-db", po::value(&bookmarks_db)->default_value(bookmarks_db),
        "SQLite file keeping review-session bookmarks (:memory: keeps none past the process)")(
        "bookmarks-db-max-mb", po::value(&bookmarks_db_max_mb)->default_value(bookmarks_db_max_mb),
        "cap on the bookmark database's size: beyond it a save fails as on a full disk "
        "(storage_failed); 0: none")(
        "bookmarks-per-user",
        po::value(&bookmark_limits.per_user)->default_value(bookmark_limits.per_user),
        "bookmarks kept per user (the token's name; an open server's clients are all one user, "
        "anonymous), counted in the database; 0: no limit")(
        "bookmarks-per-session",
        po::value(&bookmark_limits.per_session)->default_value(bookmark_limits.per_session),
        "bookmarks kept per review session, all users together; 0: no limit")(
        "bookmark-rate",
        po::value(&bookmark_limits.rate_per_s)->default_value(bookmark_limits.rate_per_s),
        "bookmark saves per second per user, sustained; 0: no limit")(
        "bookmark-burst", po::value(&bookmark_limits.burst)->default_value(bookmark_limits.burst),
        "bookmark saves a user may make at once beyond --bookmark-rate")(
        "max-sessions", po::value(&cfg.max_sessions)->default_value(cfg.max_sessions),
        "review sessions open at once")(
        "max-participants", po::value(&cfg.max_participants)->default_value(cfg.max_participants),
        "participants per review session")(
        "max-detached", po::value(&cfg.max_detached)->default_value(cfg.max_detached),
        "review participants on a private camera at once (each renders on its own)")(
        "rejoin-grace-s", po::value(&rejoin_grace_s)->default_value(rejoin_grace_s),
        "a review participant whose connection dropped keeps its place this long")(
        "low-tier-jpeg-quality",
        po::value(&cfg.low_tier_jpeg_quality)->default_value(cfg.low_tier_jpeg_quality),
        "review sessions: JPEG quality of the low tier (same size, 4:2:0)")(
        "small-tier-jpeg-quality",
        po::value(&cfg.small_tier_jpeg_quality)->default_value(cfg.small_tier_jpeg_quality),
        "review sessions: JPEG quality of the small tier (half size, 4:2:0)");
    po::variables_map vm;
    try {
        po::store(po::command_line_parser(argc, argv).options(opts).run(), vm);
        po::notify(vm);
    } catch (const po::error& e) {
        std::cerr << "tensorcast-server serve: " << e.what()
                  << "\n(see tensorcast-server --help)\n";
        return kExitUsage;
    }
    if (vm.count("help")) {
        print_usage(opts);
        return kExitOk;
    }
    if (log_level == "debug")
        tc::set_log_level(tc::LogLevel::debug);
    else if (log_level == "warn")
        tc::set_log_level(tc::LogLevel::warn);
    else if (log_level == "error")
        tc::set_log_level(tc::LogLevel::error);
    else if (log_level != "info") {
        std::cerr << "tensorcast-server serve: --log-level must be debug, info, warn or error\n";
        return kExitUsage;
    }
    if (log_format == "json") {
        tc::set_log_format(tc::LogFormat::json);
    } else if (log_format != "text") {
        std::cerr << "tensorcast-server serve: --log-format must be text or json\n";
        return kExitUsage;
    }
    if (!audit_file.empty()) {
        if (auto a = tc::set_audit_file(audit_file); !a) {
            std::cerr << "tensorcast-server serve: --audit-log: " << a.error() << "\n";
            return kExitUsage;
        }
    }
    if (threads < 1 || threads > 64) {
        std::cerr << "tensorcast-server serve: --threads must be in 1..64\n";
        return kExitUsage;
    }
    auto address = tc::parse_listen_address(listen);
    if (!address) {
        std::cerr << "tensorcast-server serve: --listen " << address.error() << "\n";
        return kExitUsage;
    }
    const bool open = vm.count("open") > 0;
    if (open && !tokens_file.empty()) {
        std::cerr << "tensorcast-server serve: give --tokens FILE or --open, not both\n";
        return kExitUsage;
    }
    if (!open && tokens_file.empty()) {
        std::cerr << "tensorcast-server serve: clients need tokens: give --tokens FILE (make one "
                     "with `tensorcast-server token NAME ROLE`), or --open to serve without "
                     "authentication on a loopback address\n";
        return kExitUsage;
    }
    if (open && !tc::is_loopback_address(address->first)) {
        std::cerr << "tensorcast-server serve: --open is allowed only on a loopback address (such "
                     "as 127.0.0.1 or [::1]), not "
                  << address->first << "; give --tokens FILE\n";
        return kExitUsage;
    }
    if (!tokens_file.empty()) {
        auto t = tc::TokenStore::load_file(tokens_file);
        if (!t) {
            std::cerr << "tensorcast-server serve: --tokens: " << t.error() << "\n";
            return kExitUsage;
        }
        cfg.tokens = std::make_shared<const tc::TokenStore>(std::move(*t));
    }
    if (tls_cert.empty() != tls_key.empty()) {
        std::cerr << "tensorcast-server serve: --tls-cert and --tls-key go together\n";
        return kExitUsage;
    }
    if (!tls_cert.empty()) {
        auto ctx =
            std::make_shared<boost::asio::ssl::context>(boost::asio::ssl::context::tls_server);
        ctx->set_options(boost::asio::ssl::context::default_workarounds |
                         boost::asio::ssl::context::no_sslv2 | boost::asio::ssl::context::no_sslv3 |
                         boost::asio::ssl::context::no_tlsv1 |
                         boost::asio::ssl::context::no_tlsv1_1);
        boost::system::error_code ec;
        ctx->use_certificate_chain_file(tls_cert, ec);
        if (ec) {
            std::cerr << "tensorcast-server serve: --tls-cert " << tls_cert << ": " << ec.message()
                      << "\n";
            return kExitUsage;
        }
        ctx->use_private_key_file(tls_key, boost::asio::ssl::context::pem, ec);
        if (ec) {
            std::cerr << "tensorcast-server serve: --tls-key " << tls_key << ": " << ec.message()
                      << "\n";
            return kExitUsage;
        }
        cfg.tls = std::move(ctx);
    }
    if (settle_ms < 0 || settle_ms > 60000) {
        std::cerr << "tensorcast-server serve: --settle-ms must be in 0..60000\n";
        return kExitUsage;
    }
    cfg.settle = std::chrono::milliseconds(settle_ms);
    if (auto p = tc::protocol::parse_preset(interactive_preset)) {
        cfg.interactive_preset = *p;
    } else {
        std::cerr << "tensorcast-server serve: --interactive-preset must be interactive, balanced, "
                     "refined or reference\n";
        return kExitUsage;
    }
    if (interactive_subsampling != "420" && interactive_subsampling != "444") {
        std::cerr << "tensorcast-server serve: --interactive-subsampling must be 420 or 444\n";
        return kExitUsage;
    }
    cfg.interactive_subsampled = interactive_subsampling == "420";
    if (cfg.interactive_jpeg_quality < 1 || cfg.interactive_jpeg_quality > 100 ||
        cfg.full_jpeg_quality < 1 || cfg.full_jpeg_quality > 100) {
        std::cerr << "tensorcast-server serve: JPEG qualities must be in 1..100\n";
        return kExitUsage;
    }
    if (cfg.max_frames_in_flight < 1 || cfg.max_frames_in_flight > 16) {
        std::cerr << "tensorcast-server serve: --max-frames-in-flight must be in 1..16\n";
        return kExitUsage;
    }
    if (!(cfg.rate_per_s >= 1) || !(cfg.rate_burst >= 1)) {
        std::cerr << "tensorcast-server serve: --rate-limit and --rate-burst must be >= 1\n";
        return kExitUsage;
    }
    if (!(hello_timeout_s > 0) || !(idle_timeout_s > 0) || !(shutdown_grace_s >= 0) ||
        !(http_timeout_s > 0)) {
        std::cerr << "tensorcast-server serve: timeouts must be positive\n";
        return kExitUsage;
    }
    const auto to_ms = [](double s) {
        return std::chrono::milliseconds(static_cast<long long>(s * 1000.0));
    };
    cfg.hello_timeout = to_ms(hello_timeout_s);
    cfg.http_timeout = to_ms(http_timeout_s);
    if (!(gsamples_viewer >= 0) || !(gsamples_presenter >= 0) || !(gsamples_admin >= 0) ||
        !(tile_msamples >= 0)) {
        std::cerr << "tensorcast-server serve: --max-frame-gsamples-* and --tile-msamples must be "
                     ">= 0\n";
        return kExitUsage;
    }
    cfg.max_frame_samples_viewer = gsamples_viewer * 1e9;
    cfg.max_frame_samples_presenter = gsamples_presenter * 1e9;
    cfg.max_frame_samples_admin = gsamples_admin * 1e9;
    cfg.tile_samples = tile_msamples * 1e6;
    if (cfg.max_connections < 1 || cfg.max_pending < 1 || cfg.max_pending_per_address < 1 ||
        cfg.max_pending_per_address > cfg.max_pending) {
        std::cerr << "tensorcast-server serve: --max-connections and --max-pending must be >= 1, "
                     "--max-pending-per-address in 1..--max-pending\n";
        return kExitUsage;
    }
    cfg.idle_timeout = to_ms(idle_timeout_s);
    if (!(stall_timeout_s > 0) || !(rejoin_grace_s >= 0) || rejoin_grace_s > 86400) {
        std::cerr << "tensorcast-server serve: --stall-timeout-s must be positive and "
                     "--rejoin-grace-s in 0..86400\n";
        return kExitUsage;
    }
    cfg.stall_timeout = to_ms(stall_timeout_s);
    cfg.rejoin_grace = to_ms(rejoin_grace_s);
    if (cfg.max_sessions < 1 || cfg.max_participants < 1 || cfg.max_participants > 1024 ||
        cfg.max_detached > 64) {
        std::cerr << "tensorcast-server serve: --max-sessions must be >= 1, --max-participants "
                     "in 1..1024, --max-detached in 0..64\n";
        return kExitUsage;
    }
    if (cfg.low_tier_jpeg_quality < 1 || cfg.low_tier_jpeg_quality > 100 ||
        cfg.small_tier_jpeg_quality < 1 || cfg.small_tier_jpeg_quality > 100) {
        std::cerr << "tensorcast-server serve: tier JPEG qualities must be in 1..100\n";
        return kExitUsage;
    }
    if (!(bookmark_limits.rate_per_s >= 0) || !(bookmark_limits.burst >= 0) ||
        (bookmark_limits.rate_per_s > 0 && bookmark_limits.burst < 1) ||
        !(bookmarks_db_max_mb >= 0) || bookmarks_db_max_mb > 1e9) {
        std::cerr << "tensorcast-server serve: --bookmark-rate must be >= 0, --bookmark-burst >= 1 "
                     "(when there is a rate), --bookmarks-db-max-mb in 0..1e9\n";
        return kExitUsage;
    }
    bookmark_limits.max_db_bytes = static_cast<std::uint64_t>(bookmarks_db_max_mb * 1024 * 1024);
    {
        auto db = tc::BookmarkStore::open(bookmarks_db, bookmark_limits);
        if (!db) {
            std::cerr << "tensorcast-server serve: --bookmarks-db: " << db.error() << "\n";
            return kExitData;
        }
        cfg.bookmarks = std::move(*db);
        tc::log_info(
            "bookmarks: {} (at most {} per user, {} per session, {:g} saves a second per "
            "user, {:g} at once; 0: no limit)",
            bookmarks_db, bookmark_limits.per_user, bookmark_limits.per_session,
            bookmark_limits.rate_per_s, bookmark_limits.burst);
    }
    if (encoder_threads > 64) {
        std::cerr << "tensorcast-server serve: --encoder-threads must be in 0..64\n";
        return kExitUsage;
    }
    cfg.metrics = std::make_shared<tc::ServerMetrics>();
    std::vector<tc::DatasetEntry> extra;
    if (!catalog.empty()) {
        auto entries = tc::read_catalog(catalog);
        if (!entries) {
            std::cerr << "tensorcast-server: " << entries.error() << "\n";
            return kExitData;
        }
        extra = std::move(*entries);
    }
    if (!(cpu_budget_mb >= 1) || !(keep_unused_s >= 0)) {
        std::cerr << "tensorcast-server serve: --cpu-budget-mb must be >= 1 and --keep-unused-s "
                     ">= 0\n";
        return kExitUsage;
    }
    tc::gl::GpuOptions gpu;
    gpu.budget_bytes = static_cast<std::uint64_t>(std::max(1.0, gpu_budget_mb) * 1048576.0);
    if (auto p = tc::gl::parse_tensor_precision(tensor_precision)) {
        gpu.tensor_precision = *p;
    } else {
        std::cerr << "tensorcast-server serve: --tensor-precision must be fp32 or fp16\n";
        return kExitUsage;
    }
    if (auto f = tc::gl::parse_mri_format(mri_format)) {
        gpu.mri_format = *f;
    } else {
        std::cerr << "tensorcast-server serve: --mri-format must be unorm8, unorm16 or float32\n";
        return kExitUsage;
    }
    if (auto r = tc::gl::readback_from_string(readback)) {
        gpu.readback = *r;
    } else {
        std::cerr << "tensorcast-server serve: --readback must be auto, sync or pbo\n";
        return kExitUsage;
    }
    if (program_cache < 1 || !(program_cache_mb >= 1)) {
        std::cerr
            << "tensorcast-server serve: --program-cache and --program-cache-mb must be >= 1\n";
        return kExitUsage;
    }
    gpu.renderer.program_cache = {static_cast<std::size_t>(program_cache),
                                  static_cast<std::uint64_t>(program_cache_mb * 1048576.0)};
    tc::StoreOptions store_options;
    store_options.cpu_budget_bytes = static_cast<std::uint64_t>(cpu_budget_mb * 1048576.0);
    store_options.keep_unused_s = keep_unused_s;
    tc::DatasetStore store(std::move(extra), store_options);

    boost::asio::io_context io;
    tc::WsServer server(io, cfg);
    auto port = server.listen(address->first, address->second);
    if (!port) {
        std::cerr << "tensorcast-server: " << port.error() << "\n";
        return kExitNetwork;
    }
    const std::string host =
        address->first.find(':') != std::string::npos ? "[" + address->first + "]" : address->first;
    const std::string url = fmt::format("{}://{}:{}", cfg.tls ? "wss" : "ws", host, *port);
    // The first line of output: scripts read the port from it.
    std::cout << "tensorcast-server listening on " << url << "/v1" << std::endl;

    auto options = tc::gl::EglPlatform::options_from_environment();
    auto renderer = tc::RenderService::start(
        [options, gpu]() { return tc::gl::make_gl_backend(options, gpu); }, store, encoder_threads);
    if (!renderer) {
        std::cerr << "tensorcast-server: cannot render: " << renderer.error() << "\n";
        return kExitNoGl;
    }
    // The default dataset stays resident (CPU and GPU) for the server's lifetime, so the first
    // frame anyone asks for is fast.
    std::promise<std::expected<tc::RenderService::LoadResult, tc::protocol::ProtocolError>> warm;
    (*renderer)->load("phantom", {}, [&warm](auto r) { warm.set_value(std::move(r)); });
    const auto phantom = warm.get_future().get();
    if (!phantom) {
        std::cerr << "tensorcast-server: " << phantom.error().message << "\n";
        return kExitData;
    }
    server.start(**renderer);
    tc::log_info(
        "{}; {} encoder thread(s); stream ladder: {} + JPEG q{} {} while moving, full "
        "quality + JPEG q{} 4:4:4 after {} ms",
        cfg.tokens ? fmt::format("{} token(s)", cfg.tokens->size())
                   : std::string("open (no tokens, loopback only)"),
        encoder_threads == 0 ? std::string("auto") : std::to_string(encoder_threads),
        interactive_preset, cfg.interactive_jpeg_quality,
        cfg.interactive_subsampled ? "4:2:0" : "4:4:4", cfg.full_jpeg_quality, settle_ms);
    if (cfg.tokens) {
        std::cout << "ready. Clients need a token (hello.token); health: GET " << url << "/healthz"
                  << std::endl;
    } else {
        std::cout << "ready. Render a frame to a PNG with:\n  " << client_hint()
                  << " render --server " << url << " --dataset phantom --size 512x512 --out "
                  << "frame.png" << std::endl;
    }

    boost::asio::signal_set signals(io, SIGINT, SIGTERM);
    signals.async_wait([&](const boost::system::error_code& ec, int sig) {
        if (ec)
            return;
        tc::log_info("signal {}: shutting down", sig);
        server.shutdown(to_ms(shutdown_grace_s), [&io] { io.stop(); });
        // A second signal cuts the grace short.
        signals.async_wait([&](const boost::system::error_code& e, int) {
            if (!e)
                io.stop();
        });
    });
    std::vector<std::jthread> pool;
    for (unsigned i = 1; i < threads; ++i) {
        pool.emplace_back([&io] { io.run(); });
    }
    io.run();
    io.stop();
    pool.clear();
    (*renderer)->stop();
    store.stop();  // while the io_context its callbacks post to still exists
    return kExitOk;
}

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
        return serve(argc - 1, argv + 1);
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

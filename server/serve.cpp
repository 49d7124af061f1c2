#include "serve.hpp"

#include <fmt/format.h>

#include <filesystem>
#include <future>
#include <iostream>
#include <memory>
#include <thread>

#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>
#include <boost/asio/ssl/context.hpp>
#include <boost/program_options.hpp>

#include "core/log.hpp"
#include "net/auth.hpp"
#include "net/bookmarks.hpp"
#include "net/metrics.hpp"
#include "render/render_service.hpp"

namespace tc::serve {

namespace po = boost::program_options;

namespace {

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

}  // namespace

std::expected<ServeConfig, int> parse_serve_command_line(int argc, char** argv) {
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
        return std::unexpected(kExitUsage);
    }
    if (vm.count("help")) {
        print_usage(opts);
        return std::unexpected(kExitOk);  // nothing to serve: the help was asked for
    }
    if (log_level == "debug")
        tc::set_log_level(tc::LogLevel::debug);
    else if (log_level == "warn")
        tc::set_log_level(tc::LogLevel::warn);
    else if (log_level == "error")
        tc::set_log_level(tc::LogLevel::error);
    else if (log_level != "info") {
        std::cerr << "tensorcast-server serve: --log-level must be debug, info, warn or error\n";
        return std::unexpected(kExitUsage);
    }
    if (log_format == "json") {
        tc::set_log_format(tc::LogFormat::json);
    } else if (log_format != "text") {
        std::cerr << "tensorcast-server serve: --log-format must be text or json\n";
        return std::unexpected(kExitUsage);
    }
    if (!audit_file.empty()) {
        if (auto a = tc::set_audit_file(audit_file); !a) {
            std::cerr << "tensorcast-server serve: --audit-log: " << a.error() << "\n";
            return std::unexpected(kExitUsage);
        }
    }
    if (threads < 1 || threads > 64) {
        std::cerr << "tensorcast-server serve: --threads must be in 1..64\n";
        return std::unexpected(kExitUsage);
    }
    auto address = tc::parse_listen_address(listen);
    if (!address) {
        std::cerr << "tensorcast-server serve: --listen " << address.error() << "\n";
        return std::unexpected(kExitUsage);
    }
    const bool open = vm.count("open") > 0;
    if (open && !tokens_file.empty()) {
        std::cerr << "tensorcast-server serve: give --tokens FILE or --open, not both\n";
        return std::unexpected(kExitUsage);
    }
    if (!open && tokens_file.empty()) {
        std::cerr << "tensorcast-server serve: clients need tokens: give --tokens FILE (make one "
                     "with `tensorcast-server token NAME ROLE`), or --open to serve without "
                     "authentication on a loopback address\n";
        return std::unexpected(kExitUsage);
    }
    if (open && !tc::is_loopback_address(address->first)) {
        std::cerr << "tensorcast-server serve: --open is allowed only on a loopback address (such "
                     "as 127.0.0.1 or [::1]), not "
                  << address->first << "; give --tokens FILE\n";
        return std::unexpected(kExitUsage);
    }
    if (!tokens_file.empty()) {
        auto t = tc::TokenStore::load_file(tokens_file);
        if (!t) {
            std::cerr << "tensorcast-server serve: --tokens: " << t.error() << "\n";
            return std::unexpected(kExitUsage);
        }
        cfg.tokens = std::make_shared<const tc::TokenStore>(std::move(*t));
    }
    if (tls_cert.empty() != tls_key.empty()) {
        std::cerr << "tensorcast-server serve: --tls-cert and --tls-key go together\n";
        return std::unexpected(kExitUsage);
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
            return std::unexpected(kExitUsage);
        }
        ctx->use_private_key_file(tls_key, boost::asio::ssl::context::pem, ec);
        if (ec) {
            std::cerr << "tensorcast-server serve: --tls-key " << tls_key << ": " << ec.message()
                      << "\n";
            return std::unexpected(kExitUsage);
        }
        cfg.tls = std::move(ctx);
    }
    if (settle_ms < 0 || settle_ms > 60000) {
        std::cerr << "tensorcast-server serve: --settle-ms must be in 0..60000\n";
        return std::unexpected(kExitUsage);
    }
    cfg.settle = std::chrono::milliseconds(settle_ms);
    if (auto p = tc::protocol::parse_preset(interactive_preset)) {
        cfg.interactive_preset = *p;
    } else {
        std::cerr << "tensorcast-server serve: --interactive-preset must be interactive, balanced, "
                     "refined or reference\n";
        return std::unexpected(kExitUsage);
    }
    if (interactive_subsampling != "420" && interactive_subsampling != "444") {
        std::cerr << "tensorcast-server serve: --interactive-subsampling must be 420 or 444\n";
        return std::unexpected(kExitUsage);
    }
    cfg.interactive_subsampled = interactive_subsampling == "420";
    if (cfg.interactive_jpeg_quality < 1 || cfg.interactive_jpeg_quality > 100 ||
        cfg.full_jpeg_quality < 1 || cfg.full_jpeg_quality > 100) {
        std::cerr << "tensorcast-server serve: JPEG qualities must be in 1..100\n";
        return std::unexpected(kExitUsage);
    }
    if (cfg.max_frames_in_flight < 1 || cfg.max_frames_in_flight > 16) {
        std::cerr << "tensorcast-server serve: --max-frames-in-flight must be in 1..16\n";
        return std::unexpected(kExitUsage);
    }
    if (!(cfg.rate_per_s >= 1) || !(cfg.rate_burst >= 1)) {
        std::cerr << "tensorcast-server serve: --rate-limit and --rate-burst must be >= 1\n";
        return std::unexpected(kExitUsage);
    }
    if (!(hello_timeout_s > 0) || !(idle_timeout_s > 0) || !(shutdown_grace_s >= 0) ||
        !(http_timeout_s > 0)) {
        std::cerr << "tensorcast-server serve: timeouts must be positive\n";
        return std::unexpected(kExitUsage);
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
        return std::unexpected(kExitUsage);
    }
    cfg.max_frame_samples_viewer = gsamples_viewer * 1e9;
    cfg.max_frame_samples_presenter = gsamples_presenter * 1e9;
    cfg.max_frame_samples_admin = gsamples_admin * 1e9;
    cfg.tile_samples = tile_msamples * 1e6;
    if (cfg.max_connections < 1 || cfg.max_pending < 1 || cfg.max_pending_per_address < 1 ||
        cfg.max_pending_per_address > cfg.max_pending) {
        std::cerr << "tensorcast-server serve: --max-connections and --max-pending must be >= 1, "
                     "--max-pending-per-address in 1..--max-pending\n";
        return std::unexpected(kExitUsage);
    }
    cfg.idle_timeout = to_ms(idle_timeout_s);
    if (!(stall_timeout_s > 0) || !(rejoin_grace_s >= 0) || rejoin_grace_s > 86400) {
        std::cerr << "tensorcast-server serve: --stall-timeout-s must be positive and "
                     "--rejoin-grace-s in 0..86400\n";
        return std::unexpected(kExitUsage);
    }
    cfg.stall_timeout = to_ms(stall_timeout_s);
    cfg.rejoin_grace = to_ms(rejoin_grace_s);
    if (cfg.max_sessions < 1 || cfg.max_participants < 1 || cfg.max_participants > 1024 ||
        cfg.max_detached > 64) {
        std::cerr << "tensorcast-server serve: --max-sessions must be >= 1, --max-participants "
                     "in 1..1024, --max-detached in 0..64\n";
        return std::unexpected(kExitUsage);
    }
    if (cfg.low_tier_jpeg_quality < 1 || cfg.low_tier_jpeg_quality > 100 ||
        cfg.small_tier_jpeg_quality < 1 || cfg.small_tier_jpeg_quality > 100) {
        std::cerr << "tensorcast-server serve: tier JPEG qualities must be in 1..100\n";
        return std::unexpected(kExitUsage);
    }
    if (!(bookmark_limits.rate_per_s >= 0) || !(bookmark_limits.burst >= 0) ||
        (bookmark_limits.rate_per_s > 0 && bookmark_limits.burst < 1) ||
        !(bookmarks_db_max_mb >= 0) || bookmarks_db_max_mb > 1e9) {
        std::cerr << "tensorcast-server serve: --bookmark-rate must be >= 0, --bookmark-burst >= 1 "
                     "(when there is a rate), --bookmarks-db-max-mb in 0..1e9\n";
        return std::unexpected(kExitUsage);
    }
    bookmark_limits.max_db_bytes = static_cast<std::uint64_t>(bookmarks_db_max_mb * 1024 * 1024);
    {
        auto db = tc::BookmarkStore::open(bookmarks_db, bookmark_limits);
        if (!db) {
            std::cerr << "tensorcast-server serve: --bookmarks-db: " << db.error() << "\n";
            return std::unexpected(kExitData);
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
        return std::unexpected(kExitUsage);
    }
    cfg.metrics = std::make_shared<tc::ServerMetrics>();
    std::vector<tc::DatasetEntry> extra;
    if (!catalog.empty()) {
        auto entries = tc::read_catalog(catalog);
        if (!entries) {
            std::cerr << "tensorcast-server: " << entries.error() << "\n";
            return std::unexpected(kExitData);
        }
        extra = std::move(*entries);
    }
    if (!(cpu_budget_mb >= 1) || !(keep_unused_s >= 0)) {
        std::cerr << "tensorcast-server serve: --cpu-budget-mb must be >= 1 and --keep-unused-s "
                     ">= 0\n";
        return std::unexpected(kExitUsage);
    }
    tc::gl::GpuOptions gpu;
    gpu.budget_bytes = static_cast<std::uint64_t>(std::max(1.0, gpu_budget_mb) * 1048576.0);
    if (auto p = tc::gl::parse_tensor_precision(tensor_precision)) {
        gpu.tensor_precision = *p;
    } else {
        std::cerr << "tensorcast-server serve: --tensor-precision must be fp32 or fp16\n";
        return std::unexpected(kExitUsage);
    }
    if (auto f = tc::gl::parse_mri_format(mri_format)) {
        gpu.mri_format = *f;
    } else {
        std::cerr << "tensorcast-server serve: --mri-format must be unorm8, unorm16 or float32\n";
        return std::unexpected(kExitUsage);
    }
    if (auto r = tc::gl::readback_from_string(readback)) {
        gpu.readback = *r;
    } else {
        std::cerr << "tensorcast-server serve: --readback must be auto, sync or pbo\n";
        return std::unexpected(kExitUsage);
    }
    if (program_cache < 1 || !(program_cache_mb >= 1)) {
        std::cerr
            << "tensorcast-server serve: --program-cache and --program-cache-mb must be >= 1\n";
        return std::unexpected(kExitUsage);
    }
    gpu.renderer.program_cache = {static_cast<std::size_t>(program_cache),
                                  static_cast<std::uint64_t>(program_cache_mb * 1048576.0)};
    tc::StoreOptions store_options;
    store_options.cpu_budget_bytes = static_cast<std::uint64_t>(cpu_budget_mb * 1048576.0);
    store_options.keep_unused_s = keep_unused_s;
    ServeConfig c;
    c.server = std::move(cfg);
    c.gpu = gpu;
    c.store = store_options;
    c.catalogue = std::move(extra);
    c.host = address->first;
    c.port = address->second;
    c.threads = threads;
    c.encoder_threads = encoder_threads;
    c.shutdown_grace = to_ms(shutdown_grace_s);
    c.interactive_preset = interactive_preset;
    return c;
}

int run_server(ServeConfig c) {
    tc::ServerConfig& cfg = c.server;
    const tc::gl::GpuOptions gpu = c.gpu;
    const unsigned encoder_threads = c.encoder_threads;
    tc::DatasetStore store(std::move(c.catalogue), c.store);
    boost::asio::io_context io;
    tc::WsServer server(io, cfg);
    auto port = server.listen(c.host, c.port);
    if (!port) {
        std::cerr << "tensorcast-server: " << port.error() << "\n";
        return kExitNetwork;
    }
    const std::string host = c.host.find(':') != std::string::npos ? "[" + c.host + "]" : c.host;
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
    server.start(**renderer, store);
    tc::log_info(
        "{}; {} encoder thread(s); stream ladder: {} + JPEG q{} {} while moving, full "
        "quality + JPEG q{} 4:4:4 after {} ms",
        cfg.tokens ? fmt::format("{} token(s)", cfg.tokens->size())
                   : std::string("open (no tokens, loopback only)"),
        encoder_threads == 0 ? std::string("auto") : std::to_string(encoder_threads),
        c.interactive_preset, cfg.interactive_jpeg_quality,
        cfg.interactive_subsampled ? "4:2:0" : "4:4:4", cfg.full_jpeg_quality, cfg.settle.count());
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
        server.shutdown(c.shutdown_grace, [&io] { io.stop(); });
        // A second signal cuts the grace short.
        signals.async_wait([&](const boost::system::error_code& e, int) {
            if (!e)
                io.stop();
        });
    });
    std::vector<std::jthread> pool;
    for (unsigned i = 1; i < c.threads; ++i) {
        pool.emplace_back([&io] { io.run(); });
    }
    io.run();
    io.stop();
    pool.clear();
    (*renderer)->stop();
    store.stop();  // while the io_context its callbacks post to still exists
    return kExitOk;
}

}  // namespace tc::serve

// tensorcast-server: the headless render server, and offline tools.

#include <fmt/format.h>
#include <csignal>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <string>
#include <thread>
#include <vector>

#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>
#include <boost/program_options.hpp>

#include "core/datasets.hpp"
#include "core/log.hpp"
#include "gl/gl_backend.hpp"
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
    std::cout << "Usage: tensorcast-server serve [options]\n"
                 "       tensorcast-server --help | --version\n\n"
                 "Runs the headless DTI render server. Clients connect over WebSocket at\n"
                 "ws://HOST:PORT/v1 (protocol/PROTOCOL.md). The built-in dataset \"phantom\" is\n"
                 "always offered.\n\n"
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

int serve(int argc, char** argv) {
    std::string listen = "127.0.0.1:8700";
    std::string catalog;
    std::string log_level = "info";
    unsigned threads = 2;
    po::options_description opts("serve options");
    opts.add_options()("help,h", "show this help")(
        "listen", po::value(&listen)->default_value(listen),
        "HOST:PORT to listen on; port 0 picks a free port (printed on the first line)")(
        "catalog", po::value(&catalog), "JSON catalogue of datasets beyond the built-in phantom")(
        "threads", po::value(&threads)->default_value(threads), "network threads (1-64)")(
        "log-level", po::value(&log_level)->default_value(log_level), "debug, info, warn or error");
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
    if (threads < 1 || threads > 64) {
        std::cerr << "tensorcast-server serve: --threads must be in 1..64\n";
        return kExitUsage;
    }
    auto address = tc::parse_listen_address(listen);
    if (!address) {
        std::cerr << "tensorcast-server serve: --listen " << address.error() << "\n";
        return kExitUsage;
    }
    std::vector<tc::DatasetEntry> extra;
    if (!catalog.empty()) {
        auto entries = tc::read_catalog(catalog);
        if (!entries) {
            std::cerr << "tensorcast-server: " << entries.error() << "\n";
            return kExitData;
        }
        extra = std::move(*entries);
    }
    tc::DatasetStore store(std::move(extra));

    boost::asio::io_context io;
    tc::WsServer server(io);
    auto port = server.listen(address->first, address->second);
    if (!port) {
        std::cerr << "tensorcast-server: " << port.error() << "\n";
        return kExitNetwork;
    }
    const std::string host =
        address->first.find(':') != std::string::npos ? "[" + address->first + "]" : address->first;
    const std::string url = fmt::format("ws://{}:{}", host, *port);
    // The first line of output: scripts read the port from it.
    std::cout << "tensorcast-server listening on " << url << "/v1" << std::endl;

    auto options = tc::gl::EglPlatform::options_from_environment();
    auto renderer =
        tc::RenderService::start([options]() { return tc::gl::make_gl_backend(options); }, store);
    if (!renderer) {
        std::cerr << "tensorcast-server: cannot render: " << renderer.error() << "\n";
        return kExitNoGl;
    }
    if (auto ph = store.get("phantom"); !ph) {
        std::cerr << "tensorcast-server: " << ph.error().message << "\n";
        return kExitData;
    }
    server.start(**renderer);
    std::cout << "ready. Render a frame to a PNG with:\n  " << client_hint() << " render --server "
              << url << " --dataset phantom --size 512x512 --out frame.png" << std::endl;

    boost::asio::signal_set signals(io, SIGINT, SIGTERM);
    signals.async_wait([&](const boost::system::error_code& ec, int sig) {
        if (ec)
            return;
        tc::log_info("signal {}: shutting down", sig);
        server.stop();
        io.stop();
    });
    std::vector<std::jthread> pool;
    for (unsigned i = 1; i < threads; ++i) {
        pool.emplace_back([&io] { io.run(); });
    }
    io.run();
    io.stop();
    pool.clear();
    (*renderer)->stop();
    return kExitOk;
}

}  // namespace

int main(int argc, char** argv) {
    std::signal(SIGPIPE, SIG_IGN);
    const std::string cmd = argc > 1 ? argv[1] : "";
    if (cmd == "serve") {
        return serve(argc - 1, argv + 1);
    }
    if (cmd == "--version") {
        std::cout << "tensorcast-server " TENSORCAST_VERSION "\n";
        return kExitOk;
    }
    if (cmd == "--help" || cmd == "-h" || cmd == "help") {
        std::cout << "Usage: tensorcast-server COMMAND [options]\n\n"
                     "Commands:\n"
                     "  serve    run the render server (tensorcast-server serve --help)\n\n"
                     "  --help     this text\n"
                     "  --version  print the version\n";
        return kExitOk;
    }
    std::cerr << (cmd.empty() ? std::string("tensorcast-server: a command is required")
                              : fmt::format("tensorcast-server: unknown command \"{}\"", cmd))
              << "\nUsage: tensorcast-server serve [--listen HOST:PORT] [--catalog FILE]\n"
                 "       tensorcast-server --help\n";
    return kExitUsage;
}

#include "cli_common.hpp"

#include <fmt/format.h>
#include <sys/stat.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>

#include "drive_control.hpp"
#include "frame_output.hpp"

namespace tc::cli {

namespace po = boost::program_options;
using nlohmann::json;

std::string exit_codes_help() {
    return "Exit codes: 0 success; 1 a failed expectation or benchmark check; 2 bad command line\n"
           "or input file; 3 cannot connect, TLS failure or token refused; 4 the server answered\n"
           "with an error; 5 cannot write an output file; 6 unexpected reply or no reply in "
           "time.\n";
}

int report(std::string_view command, const Failure& f) {
    std::cerr << "tensorcast " << command << ": " << f.message << "\n";
    return f.code;
}

int usage_error(std::string_view command, const std::string& message) {
    std::cerr << "tensorcast " << command << ": " << message << "\n(see tensorcast " << command
              << " --help)\n";
    return kExitUsage;
}

void add_connect_options(po::options_description& opts, ConnectOptions& o) {
    opts.add_options()("server", po::value(&o.server)->default_value(o.server),
                       "server URL: ws://HOST:PORT[/v1], or wss://HOST:PORT for TLS")(
        "token-file", po::value(&o.token_file),
        "file whose first line is the token, for a server with tokens (else $TENSORCAST_TOKEN)")(
        "ca", po::value(&o.ca_file),
        "wss://: PEM file of the CA certificates to trust (for a self-signed development "
        "certificate: the certificate itself); default: the system's trust store")(
        "insecure", po::bool_switch(&o.insecure),
        "wss://: do not verify the server's certificate (development only; a warning is "
        "printed)")("timeout", po::value(&o.timeout_s)->default_value(o.timeout_s),
                    "seconds to wait for each network step");
}

std::optional<int> parse_command_line(std::string_view command, int argc, char** argv,
                                      const po::options_description& opts, po::variables_map& vm,
                                      const CommandHelp& help,
                                      const po::positional_options_description* positional) {
    try {
        po::command_line_parser parser(argc, argv);
        parser.options(opts);
        if (positional)
            parser.positional(*positional);
        po::store(parser.run(), vm);
        if (vm.count("help")) {
            std::cout << help.before << opts << "\n"
                      << connect_help() << "\n"
                      << exit_codes_help() << help.after;
            return kExitOk;
        }
        po::notify(vm);
    } catch (const po::error& e) {
        return usage_error(command, e.what());
    }
    return std::nullopt;
}

void add_step_options(po::options_description& opts, DriveSteps& steps) {
    opts.add_options()("orbit-step", po::value(&steps.orbit_deg)->default_value(steps.orbit_deg),
                       "degrees per orbit key")("pan-step",
                                                po::value(&steps.pan)->default_value(steps.pan),
                                                "fraction of the view per pan key")(
        "zoom-step", po::value(&steps.zoom)->default_value(steps.zoom), "zoom factor per key");
}

void add_frame_save_options(po::options_description& opts, std::string& out_dir,
                            std::string& pattern, bool& no_window, std::string_view what) {
    opts.add_options()("out", po::value(&out_dir),
                       fmt::format("save {} into this folder (default without a window: "
                                   "./tensorcast-frames)",
                                   what)
                           .c_str())(
        "pattern", po::value(&pattern)->default_value(pattern),
        "file names of saved frames, numbered by frame (%05d: the frame number); the extension "
        "picks the format: .png, .jpg, .tif, .exr")(
        "no-window", po::bool_switch(&no_window),
        "do not open a window even where a display exists (save frames instead)");
}

std::expected<Loaded, int> connect_and_load(std::string_view command, const ConnectOptions& o,
                                            const std::string& dataset) {
    auto c = Connection::open(o, std::string(command));
    if (!c)
        return std::unexpected(report(command, c.error()));
    auto loaded = (*c)->load(dataset, 1);
    if (!loaded)
        return std::unexpected(report(command, loaded.error()));
    return Loaded{std::move(*c), std::move(*loaded)};
}

std::string connect_help() {
    return "The token (a server started with --tokens) comes from --token-file FILE or the\n"
           "TENSORCAST_TOKEN environment variable, never from the command line, which other\n"
           "users of the machine can read. For wss:// the server's certificate is checked against\n"
           "the system's CAs, or those in --ca FILE; --insecure skips the check (development\n"
           "certificates only).\n";
}

std::expected<std::optional<std::string>, Failure> read_token(const ConnectOptions& o) {
    if (!o.token_file.empty()) {
        std::ifstream in(o.token_file);
        std::string token;
        if (!in || !std::getline(in, token) || token.empty()) {
            return std::unexpected(Failure{
                kExitUsage, fmt::format("cannot read a token from {} (its first line must hold "
                                        "the token)",
                                        o.token_file)});
        }
        while (!token.empty() && (token.back() == '\r' || token.back() == ' '))
            token.pop_back();
        struct stat st {};
        if (::stat(o.token_file.c_str(), &st) == 0 && (st.st_mode & (S_IRWXG | S_IRWXO)) != 0) {
            std::cerr << fmt::format(
                "tensorcast: warning: {} can be read by other users; chmod 600 it\n", o.token_file);
        }
        return token;
    }
    if (const char* t = std::getenv("TENSORCAST_TOKEN"); t && *t)
        return std::string(t);
    return std::optional<std::string>{};
}

std::string describe_error(const protocol::ProtocolError& e) {
    std::string s = fmt::format("{}: {}", protocol::to_string(e.code), e.message);
    if (!e.field.empty())
        s += fmt::format(" (field {})", e.field);
    return s;
}

std::string describe_error(const json& j) {
    auto e = protocol::error_from_json(j);
    return e ? describe_error(*e) : j.dump();
}

Failure server_failure(const protocol::ProtocolError& error) {
    if (error.code == protocol::ErrorCode::unauthorized) {
        return {kExitConnect,
                "the server refused the token: " + describe_error(error) +
                    "\n  Give a valid token in TENSORCAST_TOKEN or with --token-file FILE (an "
                    "admin makes one with 'tensorcast-server token NAME ROLE')."};
    }
    return {kExitServerError, "the server answered: " + describe_error(error)};
}

Failure server_failure(const json& error) {
    auto e = protocol::error_from_json(error);
    if (!e)
        return {kExitServerError, "the server answered: " + error.dump()};
    return server_failure(*e);
}

namespace {

/// What to try after a failed connect.
std::string connect_hint(const client::Url& url, const std::string& error) {
    if (error.rfind("TLS handshake", 0) == 0) {
        if (error.find("not trusted") != std::string::npos ||
            error.find("certificate") != std::string::npos) {
            return "\n  Trust the server's certificate with --ca FILE (for a development "
                   "certificate from deploy/make-dev-cert.sh: --ca DIR/cert.pem), or skip the "
                   "check with --insecure (development only).";
        }
        return "\n  Does the server speak TLS? A server without --tls-cert serves ws://, not "
               "wss://.";
    }
    if (error.rfind("WebSocket handshake", 0) == 0 && !url.tls) {
        return "\n  If the server has a TLS certificate (--tls-cert), connect with wss://.";
    }
    if (error.rfind("cannot read CA", 0) == 0)
        return "\n  --ca must name a readable PEM file.";
    return "\n  Is the server running? Start it with 'bash deploy/run.sh' or "
           "'tensorcast-server serve'.";
}

}  // namespace

std::expected<std::unique_ptr<Connection>, Failure> Connection::open(const ConnectOptions& o,
                                                                     std::string command) {
    auto url = client::parse_url(o.server);
    if (!url)
        return std::unexpected(Failure{kExitUsage, "--server " + url.error()});
    if (o.timeout_s <= 0.0)
        return std::unexpected(Failure{kExitUsage, "--timeout must be positive"});
    auto token = read_token(o);
    if (!token)
        return std::unexpected(token.error());
    if (o.insecure && url->tls) {
        std::cerr << "tensorcast " << command
                  << ": WARNING: --insecure: the server's certificate is NOT verified; anyone "
                     "on the network path can pose as the server and read the token and the "
                     "images. Use it only with a development certificate.\n";
    } else if (!url->tls && (o.insecure || !o.ca_file.empty())) {
        std::cerr << "tensorcast " << command << ": note: " << (o.insecure ? "--insecure" : "--ca")
                  << " has no effect on a ws:// (plain) connection\n";
    }
    if (!url->tls && token->has_value() && url->host != "127.0.0.1" && url->host != "localhost" &&
        url->host != "::1") {
        std::cerr << "tensorcast " << command
                  << ": warning: sending the token over a plain ws:// connection to " << url->host
                  << "; use wss://\n";
    }
    std::unique_ptr<Connection> c(new Connection());
    c->command_ = std::move(command);
    c->token_ = *token;
    c->timeout_ = o.timeout();
    c->ws_ = std::make_unique<client::WsClient>(client::TlsOptions{o.ca_file, o.insecure});
    if (auto ok = c->ws_->connect(*url, c->timeout_); !ok) {
        return std::unexpected(Failure{kExitConnect, ok.error() + connect_hint(*url, ok.error())});
    }
    if (auto ok = c->send(c->hello_json()); !ok)
        return std::unexpected(ok.error());
    for (;;) {
        auto j = c->ws_->read_json(c->timeout_);
        if (!j) {
            return std::unexpected(Failure{kExitProtocol, "waiting for the welcome: " + j.error()});
        }
        auto m = protocol::parse_server_message(*j);
        if (!m)
            return std::unexpected(Failure{kExitProtocol, "waiting for the welcome: " + m.error()});
        if (auto* e = std::get_if<protocol::ProtocolError>(&*m))
            return std::unexpected(server_failure(*e));
        if (auto* w = std::get_if<protocol::Welcome>(&*m)) {
            c->welcome_ = std::move(*w);
            c->welcome_json_ = std::move(*j);
            return c;
        }
    }
}

json Connection::hello_json() const {
    protocol::Hello hello;
    hello.client = "tensorcast-cli/" TENSORCAST_VERSION " " + command_;
    hello.token = token_;
    return protocol::to_json(hello);
}

std::expected<void, Failure> Connection::send(const protocol::ClientMessage& message) {
    return send(protocol::to_json(message));
}

std::expected<protocol::ServerMessage, Failure> Connection::next_message(std::string_view what) {
    for (;;) {
        auto m = ws_->read(timeout_);
        if (!m)
            return std::unexpected(
                Failure{kExitProtocol, fmt::format("waiting for {}: {}", what, m.error())});
        if (m->binary)
            continue;
        auto decoded = decode_control(*m);
        if (!decoded)
            decoded.error().message =
                fmt::format("waiting for {}: {}", what, decoded.error().message);
        return decoded;
    }
}

std::expected<void, Failure> Connection::send(const json& message) {
    if (auto ok = ws_->send_json(message, timeout_); !ok)
        return std::unexpected(Failure{kExitConnect, ok.error()});
    return {};
}

std::expected<json, Failure> Connection::load_reply(const std::string& dataset,
                                                    std::optional<std::uint64_t> seq) {
    if (auto ok = send(protocol::to_json(protocol::Load{dataset, seq, true})); !ok)
        return std::unexpected(ok.error());
    const bool tty = ::isatty(STDERR_FILENO) != 0;
    std::string last_stage;
    for (;;) {
        auto m = ws_->read(timeout_);
        if (!m)
            return std::unexpected(Failure{kExitProtocol, "waiting for the load: " + m.error()});
        if (m->binary)
            continue;  // a frame of the previous dataset
        auto decoded = decode_control(*m);
        if (!decoded)
            return std::unexpected(decoded.error());
        if (const auto* p = std::get_if<protocol::Progress>(&*decoded)) {
            const int pct = static_cast<int>(p->fraction * 100.0 + 0.5);
            if (tty) {
                std::cerr << fmt::format("\rloading {}: {} {:3d}%", p->dataset, p->stage, pct)
                          << std::flush;
            } else if (p->stage != last_stage) {
                std::cerr << fmt::format("loading {}: {}\n", p->dataset, p->stage);
            }
            last_stage = p->stage;
            continue;
        }
        const auto* e = std::get_if<protocol::ProtocolError>(&*decoded);
        if (!e && !std::holds_alternative<protocol::Loaded>(*decoded))
            continue;
        if (e && e->seq && seq && *e->seq != *seq)
            continue;  // the answer to something else
        if (tty && !last_stage.empty())
            std::cerr << "\n";
        return json::parse(m->data.begin(), m->data.end());
    }
}

std::expected<protocol::Loaded, Failure> Connection::load(const std::string& dataset,
                                                          std::optional<std::uint64_t> seq) {
    auto j = load_reply(dataset, seq);
    if (!j)
        return std::unexpected(j.error());
    auto loaded = protocol::loaded_from_json(*j);
    if (!loaded)
        return std::unexpected(server_failure(*j));
    for (const auto& w : loaded->warnings)
        std::cerr << "tensorcast " << command_ << ": warning: " << w << "\n";
    return *loaded;
}

std::optional<std::array<float, 3>> parse_vec3(const std::string& s) {
    std::array<float, 3> v{};
    std::stringstream in(s);
    char comma = 0;
    if (!(in >> v[0] >> comma) || comma != ',' || !(in >> v[1] >> comma) || comma != ',' ||
        !(in >> v[2])) {
        return std::nullopt;
    }
    in >> std::ws;
    if (!in.eof())
        return std::nullopt;
    return v;
}

std::optional<std::pair<int, int>> parse_size(const std::string& s) {
    int width = 0, height = 0;
    char x = 0;
    std::stringstream in(s);
    if (!(in >> width >> x >> height) || x != 'x' || width < 1 || height < 1 ||
        width > protocol::kMaxViewportSide || height > protocol::kMaxViewportSide) {
        return std::nullopt;
    }
    in >> std::ws;
    if (!in.eof())
        return std::nullopt;
    return std::pair{width, height};
}

std::expected<protocol::DecodedFrame, Failure> decode(const client::Message& m) {
    auto f = protocol::decode_frame(m.data);
    if (!f)
        return std::unexpected(Failure{kExitProtocol, "bad frame: " + f.error()});
    return *f;
}

std::expected<protocol::ServerMessage, Failure> decode_control(const client::Message& m) {
    auto j = json::parse(m.data.begin(), m.data.end(), nullptr, false);
    auto decoded = protocol::parse_server_message(j);
    if (!decoded)
        return std::unexpected(
            Failure{kExitProtocol,
                    "the server sent a message this client cannot read: " + decoded.error()});
    return std::move(*decoded);
}

std::string describe_quality(const protocol::FrameHeader& h) {
    const std::string what = h.encoding == protocol::Encoding::jpeg
                                 ? (h.subsampled ? "lossy JPEG 4:2:0" : "lossy JPEG 4:4:4")
                                 : (h.lossless ? "lossless PNG" : "PNG");
    if (h.level == protocol::Level::lossless && h.lossless)
        return what;
    return fmt::format("{} {}", protocol::to_string(h.level), what);
}

std::expected<std::string, Failure> save_numbered_frame(const std::string& out_dir,
                                                        const std::string& pattern,
                                                        std::uint64_t number,
                                                        std::span<const std::uint8_t> payload,
                                                        protocol::Encoding encoding) {
    auto name = numbered_path(pattern, number);
    if (!name)
        return std::unexpected(Failure{kExitUsage, name.error()});
    std::string path = (std::filesystem::path(out_dir) / *name).string();
    if (auto ok = save_frame(payload, encoding, path); !ok)
        return std::unexpected(Failure{kExitOutput, ok.error()});
    return path;
}

}  // namespace tc::cli

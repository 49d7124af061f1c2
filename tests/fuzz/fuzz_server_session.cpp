// libFuzzer target: the WebSocket server's whole message handling, in process. One tc::WsServer
// on 127.0.0.1 (port 0, two network threads), with tokens, review sessions, an in-memory
// bookmark store and metrics, rendering with the CPU reference backend (as the protocol tests
// do, tests/protocol/protocol_fixture.hpp) the small phantom or the built-in one (both kept
// resident), is started on the first input and kept for the process.
//
// Input: JSON Lines, one client message per line ('\n'; empty lines are skipped; at most
// kMaxLines). Per input, real WebSocket clients (client_cli's WsClient) connect: client A sends
// its hello (the admin token), then every line, reading the replies until the server has
// handled them; then it closes. Lines may also be:
//   "B <message>"     sent by a second client B (connected and hello'd as a viewer on first
//                     use), so review sessions get a second participant;
//   "GET <target>"    a plain HTTP GET of <target> (/healthz, /metrics, anything) with the
//                     admin token, on its own connection;
//   "#hello=viewer", "#hello=presenter", "#hello=none" (no hello: hello_required, then
//                     whatever the lines send), "#hello=bad" (a token the server does not
//                     know: unauthorized), "#noread" (A closes without reading what the server
//                     sent): directives for the harness, not sent.
// "@SID" in a line is replaced by the id of the newest review session a reply announced (ids
// are random, so the fuzzer could not guess them). Before a line goes to the other client, the
// client that sent the previous lines is synchronised: it sends a message of an unknown type
// with a fresh seq and reads until that error comes back (replies keep the order of requests,
// so everything before it has been handled). Frames are read and dropped, never acked unless a
// line acks them.
//
// Invariants: the server never crashes (ASan, UBSan, an uncaught exception on its threads);
// it accepts the next connection and answers its hello with welcome (checked for every input:
// A's welcome; after a synchronisation that timed out, a fresh client's); once the input's
// clients have closed, all its connections go (WsServer::connections() drops to 0).
//
// Frames are kept cheap by the server's own cost limits (ServerConfig::max_frame_samples_*:
// frames over them get too_costly) and tiling, not by changing what clients ask for. The
// tokens below are in the dictionary, so lines can hello with them too. TENSORCAST_FUZZ_LOG=1
// writes the server's log to stderr (to follow a reproducer). docs/fuzzing.md has more.

#include <unistd.h>

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <future>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>

#include <fmt/format.h>

#include "core/log.hpp"
#include "net/auth.hpp"
#include "net/bookmarks.hpp"
#include "net/metrics.hpp"
#include "net/server.hpp"
#include "render/render_service.hpp"
#include "small_phantom.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "ws_client.hpp"

namespace {

using namespace std::chrono_literals;
using nlohmann::json;
namespace asio = boost::asio;

constexpr std::size_t kMaxLines = 48;
constexpr const char* kAdminToken = "fuzz-admin-token-0123456789";
constexpr const char* kPresenterToken = "fuzz-presenter-token-012345";
constexpr const char* kViewerToken = "fuzz-viewer-token-0123456789";
constexpr auto kConnectTimeout = 5s;
constexpr auto kHelloTimeout = 10s;
constexpr auto kSyncTimeout = 3s;
constexpr auto kAdmitTimeout = 6s;  // > ServerConfig::hello_timeout below
// A frame or load in flight may hold a session for a moment; on a machine whose other work
// starves this process (a long run at nice 19 beside builds and benchmarks), for seconds: 5 s
// was exceeded once that way (docs/fuzzing.md, finding 6). A session that leaks stays forever,
// so a longer wait still catches it.
constexpr auto kDrainTimeout = 30s;

[[noreturn]] void broken(const char* what, const std::string& detail = {}) {
    std::fprintf(stderr, "fuzz_server_session: invariant broken: %s\n  %s\n", what, detail.c_str());
    std::abort();
}

/// The server, its render service and stores; made once, stopped at exit.
struct World {
    tc::DatasetStore* store = nullptr;
    tc::RenderService* service = nullptr;
    asio::io_context* io = nullptr;
    tc::WsServer* server = nullptr;
    std::uint16_t port = 0;
    std::vector<tc::RenderService::LoadResult> resident;
    using Work = asio::executor_work_guard<asio::io_context::executor_type>;
    std::optional<Work> work;
    std::vector<std::thread> threads;
};

World* g_world = nullptr;

void stop_world() {
    World& w = *g_world;
    w.server->stop();
    w.store->stop();
    w.service->stop();  // no callback runs after this
    w.work.reset();
    w.io->stop();
    for (auto& t : w.threads)
        t.join();
    w.threads.clear();
    // The objects stay allocated (reachable from g_world): connections that remain hold
    // pointers into them until the process ends.
}

World& world() {
    if (g_world)
        return *g_world;
    auto* w = new World;
    g_world = w;
    // Every record formatted (debug), none written: the log's formatting runs, stderr stays
    // quiet. TENSORCAST_FUZZ_LOG=1 writes them (to follow a reproducer).
    if (const char* v = std::getenv("TENSORCAST_FUZZ_LOG"); !v || std::string_view(v) != "1")
        tc::set_log_sink([](std::string_view) {});
    tc::set_log_level(tc::LogLevel::debug);

    w->store = new tc::DatasetStore({tc::small_phantom()});
    auto svc = tc::RenderService::start(
        [] {
            return std::expected<std::unique_ptr<tc::RenderBackend>, std::string>(
                tc::make_cpu_reference_backend());
        },
        *w->store, 1);
    if (!svc)
        broken("RenderService::start failed", svc.error());
    w->service = svc->release();
    w->service->set_tile_samples(2e4);
    // Both datasets resident for the process, as the real server keeps its default one: a load
    // is then quick, and each input starts from the same store.
    for (const char* id : {"small", "phantom"}) {
        std::promise<std::expected<tc::RenderService::LoadResult, tc::protocol::ProtocolError>>
            loaded;
        w->service->load(id, {}, [&loaded](auto r) { loaded.set_value(std::move(r)); });
        auto r = loaded.get_future().get();
        if (!r)
            broken("loading a dataset failed", r.error().message);
        w->resident.push_back(std::move(*r));
    }

    tc::ServerConfig c;
    auto tokens = tc::TokenStore::from_json(
        json{{"tokens",
              {{{"name", "fuzz-admin"}, {"role", "admin"}, {"token", kAdminToken}},
               {{"name", "fuzz-presenter"}, {"role", "presenter"}, {"token", kPresenterToken}},
               {{"name", "fuzz-viewer"}, {"role", "viewer"}, {"token", kViewerToken}}}}});
    if (!tokens)
        broken("TokenStore::from_json failed", tokens.error());
    c.tokens = std::make_shared<const tc::TokenStore>(std::move(*tokens));
    c.metrics = std::make_shared<tc::ServerMetrics>();
    tc::BookmarkLimits limits;
    limits.per_user = 64;
    limits.per_session = 32;
    auto db = tc::BookmarkStore::open(":memory:", limits);
    if (!db)
        broken("BookmarkStore::open failed", db.error());
    c.bookmarks = std::move(*db);
    c.rejoin_grace = 0ms;  // a participant that goes leaves at once: sessions do not pile up
    c.settle = 50ms;
    c.hello_timeout = 2s;
    // Frames the CPU reference renderer (under ASan, ~1 us a sample) makes in tens of ms: on
    // the small phantom (diagonal 36 voxels) 16x16 pixels at 2 samples per voxel is 1.8e4
    // samples. The tile budget makes frames over 2e4 samples render in bands.
    c.max_frame_samples_viewer = 3e4;
    c.max_frame_samples_presenter = 6e4;
    c.max_frame_samples_admin = 1.2e5;
    c.tile_samples = 2e4;

    w->io = new asio::io_context;
    w->work.emplace(asio::make_work_guard(*w->io));
    w->server = new tc::WsServer(*w->io, std::move(c));
    auto port = w->server->listen("127.0.0.1", 0);
    if (!port)
        broken("listen failed", port.error());
    w->port = *port;
    w->server->start(*w->service, *w->store);
    for (int i = 0; i < 2; ++i)
        w->threads.emplace_back([io = w->io] { io->run(); });
    std::atexit(stop_world);
    return *w;
}

/// One client connection of an input.
struct Client {
    std::unique_ptr<tc::client::WsClient> ws = std::make_unique<tc::client::WsClient>();
    bool open = false;
    bool pending = false;  // lines sent since the last synchronisation
};

std::uint64_t g_sync_seq = 0;
std::string g_session_id;  // the newest review session id a reply named

void note_reply(const tc::client::Message& m) {
    if (m.binary)
        return;
    const json j = json::parse(m.text(), nullptr, /*allow_exceptions=*/false);
    if (j.is_object() && j.value("type", "") == "session") {
        if (auto id = j.find("id"); id != j.end() && id->is_string())
            g_session_id = id->get<std::string>();
    }
}

/// Connects; the server may refuse a connection for a moment by design (at most
/// max_pending_per_address connections from one address may be waiting for their hello, and
/// the last input's may not have gone yet), so it is retried until kAdmitTimeout, which is over
/// the hello timeout: by then every connection that has not said hello has been closed.
void connect(Client& c) {
    const auto deadline = std::chrono::steady_clock::now() + kAdmitTimeout;
    for (;;) {
        auto ok =
            c.ws->connect({"127.0.0.1", std::to_string(world().port), "/v1"}, kConnectTimeout);
        if (ok)
            break;
        if (std::chrono::steady_clock::now() >= deadline)
            broken("the server does not accept a connection",
                   ok.error() + fmt::format(" ({} connections open, {} review sessions)",
                                            world().server->connections(),
                                            world().server->review_sessions()));
        std::this_thread::sleep_for(50ms);
    }
    c.open = true;
}

/// Sends hello and reads to the welcome; a server that does not answer breaks the invariant.
void hello(Client& c, const char* token) {
    json h{{"type", "hello"}, {"protocol", 1}, {"client", "fuzz_server_session"}};
    if (token)
        h["token"] = token;
    if (!c.ws->send_json(h, kConnectTimeout))
        broken("cannot send hello");
    const auto deadline = std::chrono::steady_clock::now() + kHelloTimeout;
    for (;;) {
        const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
            deadline - std::chrono::steady_clock::now());
        auto m = c.ws->read(std::max(left, 1ms));
        if (!m)
            broken("no reply to hello", m.error());
        if (m->binary)
            continue;
        const json j = json::parse(m->text(), nullptr, false);
        const std::string type = j.is_object() ? j.value("type", "") : "";
        if (type == "welcome")
            return;
        if (type == "error" && token != kAdminToken && token != kPresenterToken &&
            token != kViewerToken) {
            c.open = false;  // unauthorized: fatal, the server closes
            return;
        }
        broken("hello not answered with welcome", m->text());
    }
}

/// Whether the server still takes a new client: connect, hello, welcome.
void check_alive() {
    Client fresh;
    connect(fresh);
    hello(fresh, kAdminToken);
    fresh.ws->close();
}

/// With every client of the input closed, the server's connections must go: a session that
/// outlives its connection leaks, and one that never said hello keeps counting against the
/// per-address limit of such connections (which then shuts that address out).
void drained() {
    const auto deadline = std::chrono::steady_clock::now() + kDrainTimeout;
    while (world().server->connections() > 0) {
        if (std::chrono::steady_clock::now() >= deadline)
            broken("connections stay open after their clients closed",
                   fmt::format("{} connections open, {} review sessions",
                               world().server->connections(), world().server->review_sessions()));
        std::this_thread::sleep_for(1ms);
    }
}

/// Reads until the server has handled everything `c` sent (or closed the connection).
void sync(Client& c) {
    if (!c.open || !c.pending)
        return;
    c.pending = false;
    const std::uint64_t seq = ++g_sync_seq;
    const json marker{{"type", "fuzz_sync"}, {"seq", seq}};
    if (!c.ws->send_json(marker, kConnectTimeout)) {
        c.open = false;
        return;
    }
    const auto deadline = std::chrono::steady_clock::now() + kSyncTimeout;
    for (;;) {
        const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
            deadline - std::chrono::steady_clock::now());
        if (left <= 0ms) {
            c.open = false;
            check_alive();  // slow (a frame, a load) is fine; not answering a hello is not
            return;
        }
        auto m = c.ws->read(left);
        if (!m) {
            c.open = false;  // closed by the server (a fatal error) or timed out
            if (c.ws->close_code() == 0)
                check_alive();
            return;
        }
        note_reply(*m);
        if (m->binary)
            continue;
        const json j = json::parse(m->text(), nullptr, false);
        if (j.is_object() && j.value("type", "") == "error" && j.value("field", "") == "type" &&
            j.value("seq", std::uint64_t{0}) == seq)
            return;
    }
}

void send_line(Client& c, std::string text) {
    if (!c.open)
        return;
    for (std::size_t at; (at = text.find("@SID")) != std::string::npos;)
        text.replace(at, 4, g_session_id);
    if (!c.ws->send_text(text, kConnectTimeout)) {
        c.open = false;
        return;
    }
    c.pending = true;
}

/// A GET with the admin token; asynchronous, so that libFuzzer's SIGALRM (its -timeout check)
/// cannot interrupt a blocking connect (EINTR), and every step has a deadline.
void http_get(std::string_view target) {
    namespace beast = boost::beast;
    namespace http = beast::http;
    asio::io_context io;
    beast::tcp_stream stream(io);
    http::request<http::empty_body> req(http::verb::get, std::string(target), 11);
    req.set(http::field::host, "127.0.0.1");
    req.set(http::field::authorization, std::string("Bearer ") + kAdminToken);
    beast::flat_buffer buffer;
    http::response<http::string_body> res;
    beast::error_code connect_ec;
    stream.expires_after(kConnectTimeout);
    stream.async_connect(
        asio::ip::tcp::endpoint(asio::ip::make_address("127.0.0.1"), world().port),
        [&](beast::error_code ec) {
            connect_ec = ec;
            if (ec)
                return;
            http::async_write(stream, req, [&](beast::error_code wec, std::size_t) {
                if (wec)
                    return;
                stream.expires_after(kSyncTimeout);
                http::async_read(stream, buffer, res, [](beast::error_code, std::size_t) {});
            });
        });
    io.run();  // the stream's deadline ends whatever is still pending
    if (connect_ec)
        broken("the server does not accept an HTTP connection", connect_ec.message());
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
    (void)world();
    const std::string_view input(reinterpret_cast<const char*>(data), size);

    // Split into lines and directives.
    std::vector<std::string_view> lines;
    const char* a_token = kAdminToken;
    bool a_hello = true, read_replies = true;
    for (std::size_t at = 0; at < input.size() && lines.size() < kMaxLines;) {
        std::size_t end = input.find('\n', at);
        if (end == std::string_view::npos)
            end = input.size();
        const std::string_view line = input.substr(at, end - at);
        at = end + 1;
        if (line.empty())
            continue;
        if (line == "#hello=viewer")
            a_token = kViewerToken;
        else if (line == "#hello=presenter")
            a_token = kPresenterToken;
        else if (line == "#hello=bad")
            a_token = "fuzz-unknown-token-012345678";
        else if (line == "#hello=none")
            a_hello = false;
        else if (line == "#noread")
            read_replies = false;
        else
            lines.push_back(line);
    }

    g_session_id.clear();
    Client a, b;
    connect(a);
    if (a_hello)
        hello(a, a_token);
    Client* last = &a;
    for (std::string_view line : lines) {
        if (line.substr(0, 4) == "GET ") {
            if (read_replies)
                sync(*last);
            http_get(line.substr(4));
            continue;
        }
        Client* to = &a;
        if (line.substr(0, 2) == "B ") {
            line.remove_prefix(2);
            to = &b;
            if (!b.open) {
                connect(b);
                hello(b, kViewerToken);
            }
        }
        if (to != last && read_replies)
            sync(*last);
        last = to;
        send_line(*to, std::string(line));
    }
    if (read_replies) {
        sync(a);
        sync(b);
    }
    a.ws->close();
    b.ws->close();
    drained();
    return 0;
}

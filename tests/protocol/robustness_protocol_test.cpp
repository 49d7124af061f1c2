// Robustness against what a security probe of issue 15 threw at the server, where no other test
// had it: malformed and deeply nested JSON, NaN and Infinity, wrong types on every path of the
// scene (walked from protocol/scene.schema.json), invalid UTF-8, oversize messages, WebSocket
// frames that break RFC 6455 and bad HTTP before the upgrade (bytes written by hand on a plain
// TCP socket), 300 rapid dataset switches, 300 connections from several loopback addresses, 70
// connections reset mid-frame, the role checks no other test makes, catalogue ids that look
// like paths, client strings reaching the log, 70 session joiners, annotation and pointer floods
// while reading, and bookmark names with SQL metacharacters. Each test asserts what the server
// answers (error codes, close codes) and that it still serves another client afterwards, never
// how long anything took. (The probe's other items have their tests elsewhere: floods, stalled
// readers and resets without reading in hardening_protocol_test.cpp; tokens in
// stream_protocol_test.cpp; --open, TLS versions and kill -9 in tests/e2e.)
#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstdlib>
#include <fstream>
#include <functional>
#include <map>
#include <mutex>
#include <set>
#include <span>

#include <fmt/format.h>

#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/write.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/websocket.hpp>

#include "core/log.hpp"
#include "net/auth.hpp"
#include "net/bookmarks.hpp"
#include "protocol_fixture.hpp"

namespace tc {
namespace {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace websocket = beast::websocket;
using tcp = asio::ip::tcp;
using Clock = std::chrono::steady_clock;

// ---- bytes on a plain TCP socket ---------------------------------------------------------------

/// One WebSocket frame as a client would write it, or would not: any opcode, reserved bits,
/// unmasked, a length field of another size than needed (`length_form` 126 or 127) or
/// `declared` instead of the payload's length.
std::string ws_frame(int opcode, std::string_view payload, bool fin = true, int rsv = 0,
                     bool masked = true, int length_form = 0,
                     std::optional<std::uint64_t> declared = std::nullopt) {
    std::string f;
    f += static_cast<char>((fin ? 0x80 : 0) | ((rsv & 7) << 4) | (opcode & 0x0f));
    const std::uint64_t len = declared.value_or(payload.size());
    const int form = length_form != 0 ? length_form : len < 126 ? 0 : len < 65536 ? 126 : 127;
    const int mask_bit = masked ? 0x80 : 0;
    if (form == 0) {
        f += static_cast<char>(mask_bit | static_cast<int>(len));
    } else if (form == 126) {
        f += static_cast<char>(mask_bit | 126);
        f += static_cast<char>((len >> 8) & 0xff);
        f += static_cast<char>(len & 0xff);
    } else {
        f += static_cast<char>(mask_bit | 127);
        for (int i = 7; i >= 0; --i)
            f += static_cast<char>((len >> (8 * i)) & 0xff);
    }
    if (!masked) {
        f += payload;
        return f;
    }
    const char key[4] = {'\x5a', '\x13', '\xc7', '\x2e'};
    f.append(key, 4);
    for (std::size_t i = 0; i < payload.size(); ++i)
        f += static_cast<char>(payload[i] ^ key[i % 4]);
    return f;
}

/// A TCP connection from a loopback address that speaks HTTP and WebSocket by hand, so it can
/// send what no WebSocket library would. Every read has a deadline.
class RawSocket {
  public:
    explicit RawSocket(std::uint16_t port, const std::string& from = "127.0.0.1") {
        fd_ = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
        if (fd_ < 0)
            return;
        sockaddr_in local{};
        local.sin_family = AF_INET;
        ::inet_pton(AF_INET, from.c_str(), &local.sin_addr);
        sockaddr_in remote{};
        remote.sin_family = AF_INET;
        remote.sin_port = htons(port);
        ::inet_pton(AF_INET, "127.0.0.1", &remote.sin_addr);
        connected_ = ::bind(fd_, reinterpret_cast<sockaddr*>(&local), sizeof local) == 0 &&
                     ::connect(fd_, reinterpret_cast<sockaddr*>(&remote), sizeof remote) == 0;
    }
    ~RawSocket() {
        if (fd_ >= 0)
            ::close(fd_);
    }
    RawSocket(const RawSocket&) = delete;
    RawSocket& operator=(const RawSocket&) = delete;

    bool connected() const { return connected_; }

    /// Writes all of `bytes`; false when the connection has gone (or stays full for 5 s).
    bool write(std::string_view bytes) {
        while (!bytes.empty()) {
            pollfd p{fd_, POLLOUT, 0};
            if (::poll(&p, 1, 5000) <= 0)
                return false;
            const ssize_t n = ::send(fd_, bytes.data(), bytes.size(), MSG_NOSIGNAL | MSG_DONTWAIT);
            if (n < 0) {
                if (errno == EINTR || errno == EAGAIN)
                    continue;
                return false;
            }
            bytes.remove_prefix(static_cast<std::size_t>(n));
        }
        return true;
    }

    /// Sends the opening handshake for `path` (with `extra` header lines) and reads the
    /// response's head: its status code, 0 when none came.
    int upgrade(const std::string& path = "/v1", const std::string& extra = "") {
        write("GET " + path +
              " HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n" +
              extra + "\r\n");
        return response_status();
    }
    /// The status code of the HTTP response the server sends (0 when none came in `wait`).
    int response_status(std::chrono::milliseconds wait = 10s) {
        const auto deadline = Clock::now() + wait;
        std::size_t end = std::string::npos;
        while ((end = in_.find("\r\n\r\n")) == std::string::npos) {
            if (fill(in_.size() + 1, deadline) != Status::ok)
                break;
        }
        if (end == std::string::npos) {
            head_ = std::exchange(in_, {});
        } else {
            head_ = in_.substr(0, end + 4);
            in_.erase(0, end + 4);
        }
        if (head_.rfind("HTTP/1.", 0) != 0 || head_.size() < 12)
            return 0;
        return std::atoi(head_.c_str() + 9);
    }
    const std::string& head() const { return head_; }

    enum class Status { ok, closed, timeout };
    struct WsFrame {
        bool fin = true;
        int opcode = 0;
        std::string payload;
    };
    /// The server's next frame; nullopt when the connection ended or the deadline passed (`why`).
    std::optional<WsFrame> read_frame(Clock::time_point deadline, Status* why = nullptr) {
        Status st = fill(2, deadline);
        std::size_t need = 2;
        std::uint64_t len = 0;
        if (st == Status::ok) {
            len = static_cast<unsigned char>(in_[1]) & 0x7f;
            need += len == 126 ? 2 : len == 127 ? 8 : 0;
            need += (static_cast<unsigned char>(in_[1]) & 0x80) ? 4 : 0;
            st = fill(need, deadline);
        }
        if (st == Status::ok && (len == 126 || len == 127)) {
            const int n = len == 126 ? 2 : 8;
            len = 0;
            for (int i = 0; i < n; ++i)
                len = (len << 8) | static_cast<unsigned char>(in_[2 + static_cast<std::size_t>(i)]);
            st = fill(need + len, deadline);
        } else if (st == Status::ok) {
            st = fill(need + len, deadline);
        }
        if (why)
            *why = st;
        if (st != Status::ok)
            return std::nullopt;
        WsFrame f;
        f.fin = (static_cast<unsigned char>(in_[0]) & 0x80) != 0;
        f.opcode = static_cast<unsigned char>(in_[0]) & 0x0f;
        f.payload = in_.substr(need, len);
        in_.erase(0, need + len);
        return f;
    }
    /// Reads the server's frames until its close frame: the close code (1005 when the frame
    /// has none), 0 when the connection ended without one, nullopt when it was still open after
    /// `wait`. Text messages on the way go to `texts`.
    std::optional<int> close_code(std::chrono::milliseconds wait = 10s,
                                  std::vector<std::string>* texts = nullptr) {
        const auto deadline = Clock::now() + wait;
        for (;;) {
            Status why = Status::ok;
            auto f = read_frame(deadline, &why);
            if (!f)
                return why == Status::timeout ? std::nullopt : std::optional<int>(0);
            if (f->opcode == 8) {
                if (f->payload.size() < 2)
                    return 1005;
                return (static_cast<unsigned char>(f->payload[0]) << 8) |
                       static_cast<unsigned char>(f->payload[1]);
            }
            if (f->opcode == 1 && texts)
                texts->push_back(f->payload);
        }
    }
    /// Whether the server ends the TCP connection (EOF or a reset) within `wait`; what it sends
    /// meanwhile is dropped.
    bool ends(std::chrono::milliseconds wait = 10s) {
        const auto deadline = Clock::now() + wait;
        for (;;) {
            in_.clear();
            const Status st = fill(1, deadline);
            if (st == Status::closed)
                return true;
            if (st == Status::timeout)
                return false;
        }
    }

  private:
    /// Waits until `in_` holds at least `n` bytes (a deadline that has passed: takes only what
    /// has already arrived).
    Status fill(std::size_t n, Clock::time_point deadline) {
        while (in_.size() < n) {
            const auto left = std::max<std::int64_t>(
                0, std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now())
                       .count());
            pollfd p{fd_, POLLIN, 0};
            const int r = ::poll(&p, 1, static_cast<int>(left));
            if (r == 0)
                return Status::timeout;
            if (r < 0) {
                if (errno == EINTR)
                    continue;
                return Status::closed;
            }
            char buf[16384];
            const ssize_t got = ::recv(fd_, buf, sizeof buf, MSG_DONTWAIT);
            if (got > 0) {
                in_.append(buf, static_cast<std::size_t>(got));
                continue;
            }
            if (got < 0 && (errno == EINTR || errno == EAGAIN))
                continue;
            return Status::closed;  // EOF, or a reset
        }
        return Status::ok;
    }

    int fd_ = -1;
    bool connected_ = false;
    std::string in_;
    std::string head_;
};

// ---- many WebSocket clients on one event loop ---------------------------------------------------

/// A WebSocket client from a chosen loopback address, on an io_context it shares with others
/// (hundreds of them cost one event loop and one socket each). Used from one thread at a time;
/// every operation has a timeout.
class Peer {
  public:
    Peer(asio::io_context& io, std::uint16_t port, const std::string& from = "127.0.0.1",
         int receive_buffer = 0)
        : io_(io), ws_(io) {
        auto& s = ws_.next_layer();
        beast::error_code ec;
        s.open(tcp::v4(), ec);
        if (!ec && receive_buffer > 0)
            s.set_option(asio::socket_base::receive_buffer_size(receive_buffer), ec);
        if (!ec)
            s.bind(tcp::endpoint(asio::ip::make_address(from), 0), ec);
        if (!ec) {
            const tcp::endpoint to(asio::ip::make_address("127.0.0.1"), port);
            ec = run(10s, [&](auto h) { s.async_connect(to, h); });
        }
        if (!ec)
            ec = run(10s, [&](auto h) { ws_.async_handshake(response_, "127.0.0.1", "/v1", h); });
        handshake_ = ec;
        ws_.text(true);
    }
    /// Whether the connection and the WebSocket handshake succeeded.
    bool ok() const { return !handshake_; }
    /// The server's answer to the upgrade (101, or the status it refused with).
    int status() const { return static_cast<int>(response_.result_int()); }

    beast::error_code send(const json& j, std::chrono::milliseconds timeout = 5s) {
        const std::string text = j.dump();
        return run(timeout, [&](auto h) { ws_.async_write(asio::buffer(text), h); });
    }
    struct Msg {
        bool text = true;
        std::string data;
    };
    std::expected<Msg, beast::error_code> read(std::chrono::milliseconds timeout = 20s) {
        beast::flat_buffer b;
        auto ec = run(timeout, [&](auto h) { ws_.async_read(b, h); });
        if (ec)
            return std::unexpected(ec);
        return Msg{ws_.got_text(), beast::buffers_to_string(b.data())};
    }
    /// The next JSON message; frames before it are acknowledged (and counted in `frames`).
    json read_json(std::vector<protocol::FrameHeader>* frames = nullptr,
                   std::chrono::milliseconds timeout = 20s) {
        for (;;) {
            auto m = read(timeout);
            if (!m)
                return json{{"type", "read failed"}, {"message", m.error().message()}};
            if (m->text)
                return json::parse(m->data, nullptr, false);
            auto f = protocol::decode_frame(
                std::span(reinterpret_cast<const std::uint8_t*>(m->data.data()), m->data.size()));
            if (!f)
                return json{{"type", "bad frame"}};
            (void)send({{"type", "ack"}, {"frame", f->header.frame_number}});
            if (frames)
                frames->push_back(f->header);
        }
    }
    /// Reads (acknowledging frames) until a frame showing state seq >= `seq`.
    std::optional<protocol::FrameHeader> frame_showing(std::uint64_t seq,
                                                       std::chrono::milliseconds timeout = 30s) {
        for (;;) {
            auto m = read(timeout);
            if (!m)
                return std::nullopt;
            if (m->text)
                continue;
            auto f = protocol::decode_frame(
                std::span(reinterpret_cast<const std::uint8_t*>(m->data.data()), m->data.size()));
            if (!f)
                return std::nullopt;
            (void)send({{"type", "ack"}, {"frame", f->header.frame_number}});
            if (f->header.state_seq >= seq)
                return f->header;
        }
    }
    /// Reads raw bytes from the socket, under the WebSocket (the middle of a frame).
    std::string read_raw(std::size_t max, std::chrono::milliseconds timeout = 20s) {
        std::string out(max, '\0');
        std::size_t got = 0;
        (void)run(timeout, [&](auto h) {
            ws_.next_layer().async_read_some(
                asio::buffer(out), [&got, h](beast::error_code ec, std::size_t n) mutable {
                    got = n;
                    h(ec);
                });
        });
        out.resize(got);
        return out;
    }
    /// Writes raw bytes on the socket (a frame cut short, say).
    void write_raw(const std::string& bytes) {
        (void)run(5s, [&](auto h) { asio::async_write(ws_.next_layer(), asio::buffer(bytes), h); });
    }
    /// Goes at once with a TCP reset (linger 0), whatever is in flight.
    void reset() {
        beast::error_code ignored;
        ws_.next_layer().set_option(asio::socket_base::linger(true, 0), ignored);
        ws_.next_layer().close(ignored);
    }
    void close() {
        beast::error_code ignored;
        ws_.next_layer().close(ignored);
    }

  private:
    template <class Start>
    beast::error_code run(std::chrono::milliseconds timeout, Start start) {
        beast::error_code result = asio::error::timed_out;
        bool done = false;
        start([&](beast::error_code ec, auto&&...) {
            result = ec;
            done = true;
        });
        const auto deadline = Clock::now() + timeout;
        while (!done) {
            io_.restart();
            if (io_.run_one_until(deadline) == 0)
                break;
        }
        if (done)
            return result;
        beast::error_code ignored;
        ws_.next_layer().cancel(ignored);
        while (!done) {
            io_.restart();
            if (io_.run_one() == 0)
                break;
        }
        return asio::error::timed_out;
    }

    asio::io_context& io_;
    websocket::stream<tcp::socket> ws_;
    websocket::response_type response_;
    beast::error_code handshake_;
};

/// A second small phantom, so that switching datasets changes the frame.
DatasetEntry other_phantom() {
    DatasetEntry e = small_phantom();
    e.id = "small_b";
    e.title = "Another small phantom";
    e.phantom.dims = {16, 20, 14};
    return e;
}

class Robustness : public LoopbackProtocol {
  protected:
    /// The fixture's suite, with two small datasets.
    static void SetUpTestSuite() {
        store_ = new DatasetStore({small_phantom(), other_phantom()});
        auto svc = RenderService::start(
            [] {
                return std::expected<std::unique_ptr<RenderBackend>, std::string>(
                    make_cpu_reference_backend());
            },
            *store_, 2);
        ASSERT_TRUE(svc) << svc.error();
        service_ = svc->release();
        io_ = new asio::io_context;
        work_ = new Work(asio::make_work_guard(*io_));
        for (int i = 0; i < 2; ++i)
            threads_.emplace_back([] { io_->run(); });
    }
    /// The defaults, but without a rate limit: for tests that send hundreds of messages where
    /// the rate limit is not what is tested.
    static ServerConfig unlimited_config() {
        ServerConfig c = base_config();
        c.rate_per_s = 1e6;
        c.rate_burst = 1e6;
        c.rejoin_grace = 0ms;
        return c;
    }
    static json text_roundtrip(client::WsClient& c, const std::string& text) {
        auto sent = c.send_text(text, 5s);
        EXPECT_TRUE(sent) << sent.error();
        auto reply = c.read_json(20s);
        EXPECT_TRUE(reply) << text.substr(0, 200) << ": " << reply.error();
        return reply ? *reply : json();
    }
    /// Reads until a JSON message `pred` accepts; frames before it are acknowledged.
    static json read_until(client::WsClient& c, const std::function<bool(const json&)>& pred) {
        for (;;) {
            auto m = c.read(20s);
            EXPECT_TRUE(m) << m.error();
            if (!m)
                return json();
            if (m->binary) {
                auto f = protocol::decode_frame(m->data);
                if (f)
                    send(c, {{"type", "ack"}, {"frame", f->header.frame_number}});
                continue;
            }
            json j = json::parse(m->text());
            if (pred(j))
                return j;
        }
    }
    static json read_type(client::WsClient& c, const std::string& type) {
        return read_until(c, [&](const json& j) { return j.value("type", "") == type; });
    }
    static json read_error(client::WsClient& c) { return read_type(c, "error"); }
    /// The frame of a `render` (request seq `seq`), JSON before it skipped, stream frames acked.
    static std::optional<Frame> frame_for(client::WsClient& c, std::uint64_t seq) {
        for (int i = 0; i < 1000; ++i) {
            auto f = next_frame(c, 60s);
            if (!f)
                return std::nullopt;
            if (f->header.streamed)
                send(c, {{"type", "ack"}, {"frame", f->header.frame_number}});
            if (!f->header.streamed && f->header.request_seq == seq)
                return f;
        }
        return std::nullopt;
    }
};

// ---- malformed JSON, deep nesting, NaN and Infinity
// ----------------------------------------------

TEST_F(Robustness, MalformedJsonIsBadJsonAndTheConnectionGoesOn) {
    auto& s = server();
    auto& c = connect(s);
    start(c);
    struct Case {
        std::string text;
        const char* code;
    };
    const std::vector<Case> cases = {
        {"", "bad_json"},
        {"   ", "bad_json"},
        {"{", "bad_json"},
        {"}", "bad_json"},
        {R"({"type":"render",})", "bad_json"},
        {R"({'type':'render'})", "bad_json"},
        {R"({type:"render"})", "bad_json"},
        {R"({"type":"render"} {"type":"render"})", "bad_json"},
        {R"({"type":"render"}])", "bad_json"},
        {R"({"type":"render" /* a comment */})", "bad_json"},
        {R"({"type":"render","seq":01})", "bad_json"},
        {R"({"type":"render","seq":0x10})", "bad_json"},
        {R"({"type":"render","seq":+1})", "bad_json"},
        {R"({"type":"render","seq":1.})", "bad_json"},
        {R"({"type":"render","seq":.5})", "bad_json"},
        {R"({"type":"render","seq":tru})", "bad_json"},
        {R"({"type":"hello","client":"\x"})", "bad_json"},  // not an escape
        {R"({"type":"hello","client":"\u12"})", "bad_json"},
        {"{\"type\":\"hello\",\"client\":\"a\x01"
         "b\"}",
         "bad_json"},  // a raw control character
        {"{\"type\":\"hello\",\"client\":\"a\nb\"}", "bad_json"},
        {R"({"type":"hello","protocol":1,"client":"\ud800"})", "bad_json"},  // lone surrogates
        {R"({"type":"hello","protocol":1,"client":"\udc00\ud800"})", "bad_json"},
        {R"({"type":"hello","protocol":1,"client":"unterminated)", "bad_json"},
        // JSON, but not an object with a string type.
        {"null", "bad_message"},
        {"42", "bad_message"},
        {R"("render")", "bad_message"},
        {"[]", "bad_message"},
        {R"([{"type":"render"}])", "bad_message"},
        {"{}", "bad_message"},
        {R"({"type":null})", "bad_message"},
        {R"({"type":7})", "bad_message"},
        {R"({"type":["render"]})", "bad_message"},
    };
    for (const auto& k : cases) {
        const json e = text_roundtrip(c, k.text);
        EXPECT_EQ(e.value("type", ""), "error") << k.text;
        EXPECT_EQ(e.value("code", ""), k.code) << k.text << " -> " << e.dump();
        EXPECT_EQ(e.value("fatal", true), false) << k.text;
    }
    // None of it changed anything: the state is seq 1, 40x40.
    send(c, {{"type", "render"}, {"seq", 3}});
    auto f = next_frame(c, 60s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.state_seq, 1u);
    EXPECT_EQ(f->header.width, 40u);
    another_client_renders(s);
}

TEST_F(Robustness, DeepNestingIsRefusedBeforeParsingAndBracketsInStringsDoNotCount) {
    auto& s = server();
    auto& c = connect(s);
    start(c);
    // `{"type":"update",...,"scene":{"x":[[...]]}}` nests 2 + k deep.
    const auto nested = [](int k) {
        return R"({"type":"update","seq":2,"scene":{"x":)" +
               std::string(static_cast<std::size_t>(k), '[') +
               std::string(static_cast<std::size_t>(k), ']') + "}}";
    };
    // At the limit: parsed, and refused for what it says (an unknown member).
    json e = text_roundtrip(c, nested(protocol::kMaxJsonDepth - 2));
    EXPECT_EQ(e.value("code", ""), "bad_field") << e.dump();
    EXPECT_EQ(e.value("field", ""), "scene.x") << e.dump();
    // One deeper, and far deeper, in every shape that fits in a message.
    std::string objects;
    for (int i = 0; i < 10000; ++i)
        objects += R"({"a":)";
    objects += "1" + std::string(10000, '}');
    std::string mixed;
    for (int i = 0; i < 10000; ++i)
        mixed += "[{\"a\":";
    const std::vector<std::string> deep = {
        nested(protocol::kMaxJsonDepth - 1),
        std::string(60000, '['),
        std::string(30000, '[') + std::string(30000, ']'),
        objects,
        mixed,
        R"({"type":"render","seq":)" + std::string(60000, '[') + "}",
        std::string(60000, ']'),
        std::string(60000, '}'),
    };
    for (const auto& text : deep) {
        e = text_roundtrip(c, text);
        EXPECT_EQ(e.value("code", ""), "bad_json") << text.substr(0, 80) << " -> " << e.dump();
        EXPECT_EQ(e.value("fatal", true), false);
    }
    // Brackets inside a string are text, not nesting (a 60 KB string: in hello's token, which
    // an open server ignores; hello.client is limited to 200 bytes).
    const json w = text_roundtrip(c, R"({"type":"hello","protocol":1,"token":")" +
                                         std::string(60000, '[') + std::string(60, '{') + R"("})");
    EXPECT_EQ(w.value("type", ""), "welcome") << w.dump().substr(0, 200);
    send(c, {{"type", "render"}, {"seq", 3}});
    auto f = next_frame(c, 60s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.state_seq, 1u);
    another_client_renders(s);
}

TEST_F(Robustness, NanAndInfinityAreRefusedInEveryNumber) {
    auto& s = server(unlimited_config());
    auto& c = connect(s);
    start(c);
    struct Case {
        std::string text;
        const char* code;
        const char* field;
    };
    const std::string cam = R"("target":[0,0,0],"up":[0,0,1])";
    std::vector<Case> cases;
    // JSON has no NaN or Infinity, and a number beyond a double is not one either.
    for (const char* bad : {"NaN", "-NaN", "nan", "Infinity", "-Infinity", "inf", "-inf", "1e999",
                            "-1e999", "1e400", "-2e308"}) {
        const std::string b = bad;
        for (const std::string& text : {
                 R"({"type":"update","seq":)" + b + R"(,"scene":{}})",
                 R"({"type":"update","seq":2,"scene":{"dti":{"weight":)" + b + "}}}",
                 R"({"type":"update","seq":2,"scene":{"viewport":{"width":)" + b + "}}}",
                 R"({"type":"update","seq":2,"scene":{"background":[0,0,0,)" + b + "]}}",
                 R"({"type":"update","seq":2,"scene":{"camera":{"eye":[)" + b + ",0,300]," + cam +
                     "}}}",
                 R"({"type":"update","seq":2,"scene":{"camera":{"fov_deg":)" + b + "}}}",
                 R"({"type":"update","seq":2,"scene":{"dti":{"transfer":{"opacity":[[)" + b +
                     ",0]]}}}}",
                 R"({"type":"update","seq":2,"scene":{"clip_planes":[{"offset_mm":)" + b + "}]}}",
                 R"({"type":"render","seq":3,"quality":)" + b + "}",
                 R"({"type":"ack","frame":)" + b + "}",
                 R"({"type":"pointer","world":[)" + b + ",0,0]}",
                 R"({"type":"annotate","screen":[0.5,)" + b + R"(],"label":"x"})",
                 R"({"type":"floor","action":"grant","participant":)" + b + "}",
             })
            cases.push_back({text, "bad_json", nullptr});
    }
    // Finite, but beyond every range: refused by the member's check, naming it.
    const std::vector<Case> finite = {
        {R"({"type":"update","seq":2,"scene":{"dti":{"weight":1.7976931348623157e308}}})",
         "bad_field", "scene.dti.weight"},
        {R"({"type":"update","seq":2,"scene":{"dti":{"weight":-1.7976931348623157e308}}})",
         "bad_field", "scene.dti.weight"},
        {R"({"type":"update","seq":2,"scene":{"dti":{"weight":4.9e-324}}})", nullptr, nullptr},
        {R"({"type":"update","seq":3,"scene":{"camera":{"eye":[1e308,0,300],)" + cam + "}}}",
         "bad_field", "scene.camera.eye[0]"},
        {R"({"type":"update","seq":3,"scene":{"viewport":{"width":1e300}}})", "bad_field",
         "scene.viewport.width"},
        {R"({"type":"update","seq":3,"scene":{"dti":{"weight":"NaN"}}})", "bad_field",
         "scene.dti.weight"},
        {R"({"type":"update","seq":3,"scene":{"dti":{"weight":"Infinity"}}})", "bad_field",
         "scene.dti.weight"},
        {R"({"type":"update","seq":1e300,"scene":{}})", "bad_field", "seq"},
        {R"({"type":"render","seq":3,"quality":1e300})", "bad_field", "quality"},
        {R"({"type":"ack","frame":1e300})", "bad_field", "frame"},
    };
    cases.insert(cases.end(), finite.begin(), finite.end());
    for (const auto& k : cases) {
        if (!k.code) {  // valid: no reply
            ASSERT_TRUE(c.send_text(k.text, 5s));
            continue;
        }
        const json e = text_roundtrip(c, k.text);
        EXPECT_EQ(e.value("code", ""), k.code) << k.text << " -> " << e.dump();
        EXPECT_EQ(e.value("fatal", true), false) << k.text;
        if (k.field) {
            EXPECT_EQ(e.value("field", ""), k.field) << k.text << " -> " << e.dump();
        }
    }
    // Only the valid update (a subnormal weight, seq 2) was applied.
    send(c, {{"type", "render"}, {"seq", 4}});
    auto f = next_frame(c, 60s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.state_seq, 2u);
    EXPECT_EQ(f->header.width, 40u);
}

// ---- wrong types on every path of the scene
// -------------------------------------------------------

/// One path of the scene patch and how to write a value there.
struct ScenePath {
    std::string path;                        // "dti.filters[0].direction[0]"
    std::set<std::string> types;             // the JSON types the schema allows there
    std::function<json(const json&)> patch;  // the scene patch with that value at the path
};

/// Every path of the scene patch in protocol/scene.schema.json ($defs/patch), each with the
/// types it allows. Array elements are written as a whole array of them; objects inside other
/// objects start from a valid value where the schema requires members (`valid`).
std::vector<ScenePath> scene_paths(const json& schema) {
    const json& defs = schema["$defs"];
    const std::map<std::string, json> valid = {
        {"mri.transfer2d", {{"x", {0, 1}}, {"y", {0, 1}}, {"opacity", {{0, 0.5}, {0.5, 1}}}}},
        {"lens.mri_transfer2d", {{"x", {0, 1}}, {"y", {0, 1}}, {"opacity", {{0, 0.5}, {0.5, 1}}}}},
        {"lens.dti_transfer", {{"opacity", {{0, 1}}}}},
        {"lens.mri_transfer", {{"opacity", {{0, 1}}}}},
    };
    std::vector<ScenePath> out;
    // Resolves $ref and merges anyOf/allOf branches into one node: its types, properties, items.
    std::function<json(const json&)> resolve = [&](const json& node) -> json {
        json r = json::object();
        r["types"] = json::array();
        const auto merge = [&](const json& n) {
            const json m = resolve(n);
            for (const auto& t : m["types"])
                r["types"].push_back(t);
            for (const char* k : {"properties", "items", "minItems"})
                if (m.contains(k) && !r.contains(k))
                    r[k] = m[k];
        };
        if (node.contains("$ref")) {
            const std::string ref = node["$ref"];
            merge(defs.at(ref.substr(std::string("#/$defs/").size())));
        }
        for (const char* k : {"anyOf", "allOf", "oneOf"})
            if (node.contains(k))
                for (const auto& b : node[k])
                    merge(b);
        if (node.contains("type")) {
            if (node["type"].is_array()) {
                for (const auto& t : node["type"])
                    r["types"].push_back(t);
            } else {
                r["types"].push_back(node["type"]);
            }
        }
        if (node.contains("enum"))
            for (const auto& v : node["enum"])
                r["types"].push_back(v.is_string()    ? "string"
                                     : v.is_boolean() ? "boolean"
                                                      : "number");
        if (node.contains("properties"))
            r["properties"] = node["properties"];
        if (node.contains("prefixItems"))
            r["items"] = node["prefixItems"][0];
        else if (node.contains("items") && node["items"].is_object())
            r["items"] = node["items"];
        if (node.contains("minItems"))
            r["minItems"] = node["minItems"];
        return r;
    };
    std::function<void(const json&, const std::string&, std::function<json(const json&)>)> walk =
        [&](const json& node, const std::string& path, std::function<json(const json&)> build) {
            const json r = resolve(node);
            std::set<std::string> types;
            for (const auto& t : r["types"])
                types.insert(t.get<std::string>());
            if (!path.empty())
                out.push_back({path, types, build});
            if (r.contains("properties")) {
                const json base = valid.contains(path) ? valid.at(path) : json::object();
                for (const auto& [name, sub] : r["properties"].items()) {
                    const std::string p = path.empty() ? name : path + "." + name;
                    walk(sub, p, [build, base, name](const json& v) {
                        json o = base;
                        o[name] = v;
                        return build(o);
                    });
                }
            }
            if (r.contains("items") && types.contains("array")) {
                const std::size_t n = std::max<std::size_t>(r.value("minItems", 1), 1);
                walk(r["items"], path + "[0]",
                     [build, n](const json& v) { return build(json::array_t(n, v)); });
            }
        };
    walk(defs["patch"], "", [](const json& v) { return v; });
    return out;
}

TEST_F(Robustness, WrongTypesOnEveryScenePathAreRefusedNamingThePath) {
    std::ifstream in(TENSORCAST_SOURCE_DIR "/protocol/scene.schema.json");
    ASSERT_TRUE(in) << "protocol/scene.schema.json";
    const json schema = json::parse(in);
    const auto paths = scene_paths(schema);
    ASSERT_GT(paths.size(), 80u) << "the walk of the schema missed most of it";

    auto& s = server(unlimited_config());
    auto& c = connect(s);
    start(c);
    // A camera, so that a camera member alone is a valid patch but for its type.
    send(c, {{"type", "update"}, {"seq", 2}, {"scene", {{"camera", camera_at(0.5)}}}});
    // A value of each JSON type; null is not among them (null removes a member in a patch).
    const std::vector<std::pair<std::string, json>> values = {
        {"string", "wrong"}, {"boolean", true},          {"integer", 7},
        {"number", 0.5},     {"object", json::object()}, {"array", json::array()},
    };
    std::uint64_t seq = 10;
    std::size_t tried = 0;
    std::set<std::string> paths_tried;
    for (const auto& p : paths) {
        for (const auto& [type, value] : values) {
            const bool allowed =
                p.types.contains(type) || (type == "integer" && p.types.contains("number"));
            if (allowed)
                continue;
            const json patch = p.patch(value);
            const json m = {{"type", "update"}, {"seq", ++seq}, {"scene", patch}};
            const json e = roundtrip(c, m);
            ++tried;
            paths_tried.insert(p.path);
            EXPECT_EQ(e.value("code", ""), "bad_field") << m.dump() << " -> " << e.dump();
            EXPECT_EQ(e.value("fatal", true), false);
            EXPECT_EQ(e.value("seq", 0u), seq) << e.dump();
            EXPECT_EQ(e.value("field", ""), "scene." + p.path) << m.dump() << " -> " << e.dump();
        }
    }
    EXPECT_GT(tried, 300u);
    EXPECT_EQ(paths_tried.size(), paths.size()) << "a path that allows every type?";
    // Nothing was applied: the frame shows seq 2, 40x40.
    send(c, {{"type", "render"}, {"seq", 3}});
    auto f = next_frame(c, 60s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.state_seq, 2u);
    EXPECT_EQ(f->header.width, 40u);
}

// ---- invalid UTF-8, oversize messages, bad framing (bytes by hand)
// ---------------------------------

class RawProtocol : public Robustness {
  protected:
    /// A raw connection, upgraded (and with a welcome after a hello when `hello`).
    static std::unique_ptr<RawSocket> upgraded(TestServer& s, bool hello, const std::string& from) {
        auto r = std::make_unique<RawSocket>(s.port, from);
        EXPECT_TRUE(r->connected());
        EXPECT_EQ(r->upgrade(), 101) << r->head();
        if (hello) {
            EXPECT_TRUE(r->write(ws_frame(1, kHello)));
            auto f = r->read_frame(Clock::now() + 20s);
            EXPECT_TRUE(f && f->opcode == 1 &&
                        json::parse(f->payload, nullptr, false).value("type", "") == "welcome");
        }
        return r;
    }
    struct Case {
        std::string what;
        std::vector<std::string> frames;
        int close_code;
    };
    /// Each case on a new connection, before and after a hello: the server answers with a close
    /// frame of the expected code, then ends the TCP connection.
    static void expect_closes(TestServer& s, const std::vector<Case>& cases) {
        int n = 0;
        for (const auto& k : cases) {
            for (const bool hello : {false, true}) {
                SCOPED_TRACE(k.what + (hello ? ", after hello" : ", before hello"));
                auto r = upgraded(s, hello, fmt::format("127.0.3.{}", 1 + (n++ % 200)));
                for (const auto& f : k.frames)
                    r->write(f);
                EXPECT_EQ(r->close_code(10s), std::optional<int>(k.close_code));
                EXPECT_TRUE(r->ends(10s)) << "the TCP connection was left open";
            }
        }
    }
    static inline const std::string kHello = R"({"type":"hello","protocol":1})";
};

TEST_F(RawProtocol, AValidHandMadeExchangeWorks) {
    // The hand-made frames are right: a hello in three fragments, a ping between them and a
    // two-byte character split across two of them, then a clean close.
    auto& s = server();
    auto r = upgraded(s, false, "127.0.0.1");
    ASSERT_TRUE(r->write(ws_frame(1, R"({"type":"hello","protocol":1,"client":"caf)", false)));
    ASSERT_TRUE(r->write(ws_frame(9, "are you there")));
    ASSERT_TRUE(r->write(ws_frame(0, "\xc3", false)));
    ASSERT_TRUE(r->write(ws_frame(0, "", false)));
    ASSERT_TRUE(r->write(ws_frame(0, "\xa9\"}")));
    bool pong = false;
    json welcome;
    for (int i = 0; i < 4 && (!pong || welcome.is_null()); ++i) {
        auto f = r->read_frame(Clock::now() + 20s);
        ASSERT_TRUE(f);
        if (f->opcode == 10) {
            EXPECT_EQ(f->payload, "are you there");
            pong = true;
        } else if (f->opcode == 1) {
            welcome = json::parse(f->payload);
        }
    }
    EXPECT_TRUE(pong);
    EXPECT_EQ(welcome.value("type", ""), "welcome") << welcome.dump();
    // A close with a code and a reason is echoed with the code; one without a code gets 1000.
    ASSERT_TRUE(r->write(ws_frame(8, std::string("\x03\xe8", 2) + "bye")));
    EXPECT_EQ(r->close_code(10s), std::optional<int>(1000));
    EXPECT_TRUE(r->ends(10s));
    auto q = upgraded(s, true, "127.0.0.1");
    ASSERT_TRUE(q->write(ws_frame(8, "")));
    EXPECT_EQ(q->close_code(10s), std::optional<int>(1000));
    EXPECT_TRUE(q->ends(10s));
}

TEST_F(RawProtocol, InvalidUtf8InATextMessageClosesWith1007) {
    auto& s = server();
    const std::size_t before = s.server.connections();
    const auto text = [](const std::string& bytes) {
        return R"({"type":"hello","protocol":1,"client":")" + bytes + "\"}";
    };
    expect_closes(
        s, {
               {"a 0xff byte", {ws_frame(1, text("\xff"))}, 1007},
               {"a stray continuation byte", {ws_frame(1, text("a\x80z"))}, 1007},
               {"an overlong slash", {ws_frame(1, text("\xc0\xaf"))}, 1007},
               {"an overlong NUL", {ws_frame(1, text("\xe0\x80\x80"))}, 1007},
               {"a UTF-16 surrogate", {ws_frame(1, text("\xed\xa0\x80"))}, 1007},
               {"above U+10FFFF", {ws_frame(1, text("\xf4\x90\x80\x80"))}, 1007},
               {"a 5-byte form", {ws_frame(1, text("\xf8\x88\x80\x80\x80"))}, 1007},
               {"cut at the end of the message", {ws_frame(1, "{\"a\":\"\xe2\x82")}, 1007},
               {"invalid in the second fragment",
                {ws_frame(1, R"({"type":"hello","client":"ok)", false), ws_frame(0, "\xff\"}")},
                1007},
               {"a character cut between fragments, then a bad byte",
                {ws_frame(1, "{\"a\":\"\xc3", false), ws_frame(0, "\x28\"}")},
                1007},
           });
    // A lone surrogate written as a JSON escape is valid UTF-8 text but not valid JSON.
    auto& c = connect(s);
    const json e = text_roundtrip(c, R"({"type":"hello","protocol":1,"client":"\ud83d"})");
    EXPECT_EQ(e.value("code", ""), "bad_json") << e.dump();
    EXPECT_EQ(text_roundtrip(c, kHello).value("type", ""), "welcome");
    clients_.clear();
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
}

TEST_F(RawProtocol, OversizeMessagesCloseWith1009BeforeTheyAreRead) {
    auto& s = server();
    const std::size_t before = s.server.connections();
    // Exactly the limit is a message; one byte more closes the connection with 1009.
    {
        auto& c = connect(s);
        std::string at_limit = kHello;
        at_limit.resize(protocol::kMaxMessageBytes, ' ');
        EXPECT_EQ(text_roundtrip(c, at_limit).value("type", ""), "welcome");
        std::string over = kHello;
        over.resize(protocol::kMaxMessageBytes + 1, ' ');
        (void)c.send_text(over, 5s);
        EXPECT_FALSE(c.read(10s));
        EXPECT_EQ(c.close_code(), 1009);
    }
    // Frame headers that announce more than the limit: refused from the header alone (the
    // payload is never sent), whether the length is huge or has its top bit set, and a message
    // whose fragments add up to more than the limit.
    const std::string pad(40000, ' ');
    expect_closes(
        s, {
               {"65537 bytes announced", {ws_frame(1, "", true, 0, true, 127, 65537)}, 1009},
               {"1 TiB announced", {ws_frame(1, "", true, 0, true, 127, 1ull << 40)}, 1009},
               {"a length with its top bit set",
                {ws_frame(1, "", true, 0, true, 127, 0x8000000000000000ull)},
                1009},
               {"fragments of 40000 bytes", {ws_frame(1, pad, false), ws_frame(0, pad)}, 1009},
               {"a binary message announced over the limit",
                {ws_frame(2, "", true, 0, true, 127, 1ull << 32)},
                1009},
           });
    clients_.clear();
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
}

TEST_F(RawProtocol, FramesThatBreakTheWebSocketProtocolCloseWith1002) {
    auto& s = server();
    const std::size_t before = s.server.connections();
    std::vector<Case> cases = {
        {"RSV1 on a text frame (no extension agreed)", {ws_frame(1, kHello, true, 4)}, 1002},
        {"RSV2 on a text frame", {ws_frame(1, kHello, true, 2)}, 1002},
        {"RSV3 on a text frame", {ws_frame(1, kHello, true, 1)}, 1002},
        {"RSV1 on a continuation",
         {ws_frame(1, R"({"type":)", false), ws_frame(0, R"("hello","protocol":1})", true, 4)},
         1002},
        {"RSV1 on a ping", {ws_frame(9, "x", true, 4)}, 1002},
        {"an unmasked text frame", {ws_frame(1, kHello, true, 0, false)}, 1002},
        {"an unmasked ping", {ws_frame(9, "x", true, 0, false)}, 1002},
        {"an unmasked close", {ws_frame(8, "\x03\xe8", true, 0, false)}, 1002},
        {"a fragmented ping", {ws_frame(9, "x", false)}, 1002},
        {"a fragmented pong", {ws_frame(10, "x", false)}, 1002},
        {"a fragmented close", {ws_frame(8, "\x03\xe8", false)}, 1002},
        {"a ping of 126 bytes", {ws_frame(9, std::string(126, 'p'))}, 1002},
        {"a close of 126 bytes", {ws_frame(8, "\x03\xe8" + std::string(124, 'r'))}, 1002},
        {"a continuation without a message", {ws_frame(0, kHello)}, 1002},
        {"a text frame inside a fragmented message",
         {ws_frame(1, "{", false), ws_frame(1, kHello)},
         1002},
        {"a binary frame inside a fragmented text message",
         {ws_frame(1, "{", false), ws_frame(2, "x")},
         1002},
        {"a 16-bit length for 5 bytes", {ws_frame(1, "hello", true, 0, true, 126)}, 1002},
        {"a 64-bit length for 200 bytes",
         {ws_frame(1, std::string(200, ' '), true, 0, true, 127)},
         1002},
        {"a close with a 1-byte payload", {ws_frame(8, "\x03")}, 1002},
        {"a close whose reason is not UTF-8", {ws_frame(8, "\x03\xe8\xff\xfe")}, 1002},
    };
    for (int op : {3, 4, 5, 6, 7, 11, 12, 13, 14, 15})
        cases.push_back({fmt::format("reserved opcode {}", op), {ws_frame(op, kHello)}, 1002});
    // (Codes from 5000 up are not assigned by RFC 6455 either, but Beast accepts and echoes them,
    // as the Autobahn suite allows.)
    for (int code : {0, 999, 1004, 1005, 1006, 1015, 1016, 1100, 2000, 2999}) {
        const std::string payload{static_cast<char>(code >> 8), static_cast<char>(code & 0xff)};
        cases.push_back({fmt::format("a close with code {}", code), {ws_frame(8, payload)}, 1002});
    }
    expect_closes(s, cases);
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
}

TEST_F(RawProtocol, BadHttpBeforeTheUpgradeIsRefusedAndTheConnectionClosed) {
    ServerConfig config = base_config();
    // Longer than the test waits: a connection must be closed for what it sent, not timed out.
    config.http_timeout = 60s;
    auto& s = server(config);
    const std::string key = "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    const std::string upgrade = "Upgrade: websocket\r\nConnection: Upgrade\r\n";
    std::string many_fields = "GET /v1 HTTP/1.1\r\nHost: x\r\n";
    for (int i = 0; i < 2000; ++i)
        many_fields += fmt::format("X-F{}: v\r\n", i);
    many_fields += "\r\n";
    const std::vector<std::pair<std::string, std::string>> cases = {
        {"a TLS hello on a plain port",
         std::string("\x16\x03\x01\x00\xa5\x01\x00\x00\xa1\x03\x03", 11) +
             std::string(200, '\x00') + "\r\n\r\n"},
        {"not a request line", "HELLO THERE\r\n\r\n"},
        {"a request line without a version", "GET /v1\r\n\r\n"},
        {"an unknown HTTP version", "GET /v1 HTTP/9.9\r\nHost: x\r\n\r\n"},
        {"a header field over 16 KiB",
         "GET /v1 HTTP/1.1\r\nHost: x\r\nX-Big: " + std::string(20000, 'a') + "\r\n\r\n"},
        {"a header of 2000 fields", many_fields},
        {"a header field without a colon", "GET /v1 HTTP/1.1\r\nHost x\r\n\r\n"},
        {"a NUL in a header field",
         "GET /v1 HTTP/1.1\r\nHost: a" + std::string(1, '\0') + "b\r\n\r\n"},
        {"an upgrade without a key",
         "GET /v1 HTTP/1.1\r\nHost: x\r\n" + upgrade + "Sec-WebSocket-Version: 13\r\n\r\n"},
        {"an upgrade of another WebSocket version",
         "GET /v1 HTTP/1.1\r\nHost: x\r\n" + upgrade + key + "Sec-WebSocket-Version: 8\r\n\r\n"},
        {"an upgrade by POST", "POST /v1 HTTP/1.1\r\nHost: x\r\n" + upgrade + key +
                                   "Sec-WebSocket-Version: 13\r\nContent-Length: 0\r\n\r\n"},
        {"an upgrade over HTTP/1.0",
         "GET /v1 HTTP/1.0\r\nHost: x\r\n" + upgrade + key + "Sec-WebSocket-Version: 13\r\n\r\n"},
        {"a path that climbs out", "GET /../v1 HTTP/1.1\r\nHost: x\r\n" + upgrade + key +
                                       "Sec-WebSocket-Version: 13\r\n\r\n"},
        {"an encoded path that climbs out", "GET /%2e%2e/healthz HTTP/1.1\r\nHost: x\r\n\r\n"},
        {"a bad chunked body",
         "POST /healthz HTTP/1.1\r\nHost: x\r\n"
         "Transfer-Encoding: chunked\r\n\r\nzz\r\n"},
        {"a body larger than announced",
         "POST /healthz HTTP/1.1\r\nHost: x\r\n"
         "Content-Length: 99999999999999999999\r\n\r\n"},
    };
    int n = 0;
    for (const auto& [what, bytes] : cases) {
        SCOPED_TRACE(what);
        RawSocket r(s.port, fmt::format("127.0.4.{}", 1 + n++));
        ASSERT_TRUE(r.connected());
        r.write(bytes);
        const int status = r.response_status(10s);
        EXPECT_NE(status, 101) << r.head();
        EXPECT_TRUE(r.ends(10s)) << "still open; answered " << r.head();
    }
    another_client_renders(s);
}

// ---- 300 rapid dataset switches
// --------------------------------------------------------------------

TEST_F(Robustness, ThreeHundredRapidDatasetSwitchesAnswerEveryLoad) {
    auto& s = server();
    // The frame of each dataset, for telling which one a frame shows.
    std::map<std::string, std::vector<std::uint8_t>> reference;
    {
        auto& r = connect(s);
        start(r);
        for (const std::string d : {"small_b", "small"}) {
            ASSERT_EQ(roundtrip(r, {{"type", "load"}, {"dataset", d}})["type"], "loaded");
            send(r, {{"type", "render"}, {"seq", 5}, {"encoding", "png"}});
            auto f = next_frame(r, 60s);
            ASSERT_TRUE(f);
            reference[d] = f->payload;
        }
        ASSERT_NE(reference["small"], reference["small_b"]);
    }
    // By hand, so that one thread can send without waiting and still read what comes meanwhile
    // (a client that leaves 64 replies unread is cut for not reading).
    RawSocket c(s.port);
    ASSERT_EQ(c.upgrade(), 101);
    std::vector<json> texts;
    std::optional<Frame> rendered;
    const auto put = [&](const json& j) { ASSERT_TRUE(c.write(ws_frame(1, j.dump()))); };
    // Takes what has come within `wait` (nothing more once it has passed): JSON into `texts`,
    // stream frames acknowledged, a render's frame into `rendered`.
    const auto take = [&](Clock::time_point until) {
        for (;;) {
            RawSocket::Status why = RawSocket::Status::ok;
            auto f = c.read_frame(until, &why);
            if (!f) {
                ASSERT_NE(why, RawSocket::Status::closed) << "the server closed the connection";
                return;
            }
            if (f->opcode == 1) {
                texts.push_back(json::parse(f->payload));
            } else if (f->opcode == 2) {
                auto d = protocol::decode_frame(std::span(
                    reinterpret_cast<const std::uint8_t*>(f->payload.data()), f->payload.size()));
                ASSERT_TRUE(d);
                if (d->header.streamed)
                    put({{"type", "ack"}, {"frame", d->header.frame_number}});
                else
                    rendered = Frame{d->header, {d->payload.begin(), d->payload.end()}};
            }
        }
    };
    const auto wait_for = [&](const std::function<bool()>& done) {
        const auto deadline = Clock::now() + 60s;
        while (!done() && Clock::now() < deadline)
            take(Clock::now() + 50ms);
        return done();
    };
    put({{"type", "hello"}, {"protocol", 1}});
    put({{"type", "load"}, {"dataset", "small"}, {"seq", 1}});
    put({{"type", "update"},
         {"seq", 1},
         {"scene", {{"viewport", {{"width", 40}, {"height", 40}}}}}});
    put({{"type", "stream"}, {"enabled", true}});
    ASSERT_TRUE(wait_for([&] { return texts.size() >= 2; }));
    ASSERT_EQ(texts[1].value("type", ""), "loaded") << texts[1].dump();
    texts.clear();
    // 300 loads back to back, alternating, reading only what has already come in between.
    constexpr int kLoads = 300;
    const auto dataset_of = [](int i) { return i % 2 ? "small_b" : "small"; };
    for (int i = 0; i < kLoads; ++i) {
        put({{"type", "load"}, {"dataset", dataset_of(i)}, {"seq", 100 + i}});
        take(Clock::now());
    }
    // Every load gets one reply: `loaded`, in the order they were sent, or `busy` when 256
    // messages already waited for a load.
    ASSERT_TRUE(wait_for([&] { return texts.size() >= static_cast<std::size_t>(kLoads); }))
        << texts.size() << " replies";
    std::set<int> answered;
    int last_loaded_seq = 0, busy = 0;
    std::string last_loaded;
    json without_seq;
    for (const json& j : texts) {
        if (j.value("type", "") == "loaded") {
            const int seq = j.value("seq", 0);
            EXPECT_GT(seq, last_loaded_seq) << "loaded out of order: " << j.dump();
            EXPECT_EQ(j["dataset"], dataset_of(seq - 100)) << j.dump();
            EXPECT_TRUE(answered.insert(seq).second) << "two replies to load " << seq;
            last_loaded_seq = seq;
            last_loaded = j["dataset"];
            continue;
        }
        EXPECT_EQ(j.value("code", ""), "busy") << j.dump();
        EXPECT_FALSE(j.value("fatal", true));
        ++busy;
        if (j.contains("seq"))
            EXPECT_TRUE(answered.insert(j.value("seq", 0)).second) << j.dump();
        else
            without_seq = j;
    }
    // The busy error of a message refused because 256 already wait for a load carries that
    // message's seq (it had none before issue 15's fix), so a client can tell which of its loads
    // were refused.
    EXPECT_TRUE(without_seq.is_null())
        << busy << " busy errors, among them without the load's seq: " << without_seq.dump();
    EXPECT_EQ(texts.size(), static_cast<std::size_t>(kLoads)) << "more replies than loads";
    EXPECT_LT(busy, kLoads);
    ASSERT_FALSE(last_loaded.empty());
    // The frame of a render now shows the dataset of the last `loaded`, in the view the
    // connection had before all the switches.
    put({{"type", "render"}, {"seq", 1000}, {"encoding", "png"}});
    ASSERT_TRUE(wait_for([&] { return rendered.has_value(); }));
    EXPECT_EQ(rendered->header.request_seq, 1000u);
    EXPECT_EQ(rendered->header.width, 40u);
    EXPECT_EQ(rendered->payload, reference[last_loaded]) << "the frame is not of " << last_loaded;
    // And on: one more switch, and its frame.
    texts.clear();
    rendered.reset();
    put({{"type", "load"}, {"dataset", "small"}, {"seq", 2000}});
    put({{"type", "render"}, {"seq", 2001}, {"encoding", "png"}});
    ASSERT_TRUE(wait_for([&] { return rendered.has_value(); }));
    ASSERT_FALSE(texts.empty());
    EXPECT_EQ(texts.front().value("type", ""), "loaded");
    EXPECT_EQ(rendered->payload, reference["small"]);
    another_client_renders(s);
}

// ---- 300 connections
// -------------------------------------------------------------------------------

TEST_F(Robustness, ThreeHundredConnectionsFromManyAddressesAreAllServed) {
    constexpr int kClients = 300;
    ServerConfig config = base_config();
    config.max_connections = kClients;  // exactly: the 301st is refused
    auto& s = server(config);
    const std::size_t before = s.server.connections();
    asio::io_context io;
    std::vector<std::unique_ptr<Peer>> peers;
    // In batches of 50 (fewer than the 64 unauthenticated connections allowed in all), 8 from
    // each address (fewer than 16): each batch upgrades, then says hello.
    for (int batch = 0; batch < kClients / 50; ++batch) {
        const std::size_t first = peers.size();
        for (int i = 0; i < 50; ++i) {
            const int n = batch * 50 + i;
            peers.push_back(
                std::make_unique<Peer>(io, s.port, fmt::format("127.0.0.{}", 2 + n / 8)));
            ASSERT_TRUE(peers.back()->ok()) << "connection " << n << ": " << peers.back()->status();
        }
        for (std::size_t i = first; i < peers.size(); ++i)
            ASSERT_FALSE(peers[i]->send({{"type", "hello"}, {"protocol", 1}, {"client", "crowd"}}));
        for (std::size_t i = first; i < peers.size(); ++i)
            ASSERT_EQ(peers[i]->read_json()["type"], "welcome") << "connection " << i;
    }
    EXPECT_EQ(s.server.connections(), before + kClients);
    const auto health = http_get(s.port, "/healthz");
    EXPECT_EQ(health.first, 200);
    // (The /healthz request's own connection is counted too.)
    EXPECT_EQ(json::parse(health.second)["connections"], before + kClients + 1) << health.second;
    // The 301st upgrade is answered 503; the others are untouched.
    {
        Peer extra(io, s.port, "127.0.0.100");
        EXPECT_FALSE(extra.ok());
        EXPECT_EQ(extra.status(), 503);
    }
    // Every one of them loads and renders its own view.
    for (std::size_t i = 0; i < peers.size(); ++i) {
        auto& p = *peers[i];
        ASSERT_FALSE(p.send({{"type", "load"}, {"dataset", i % 2 ? "small_b" : "small"}}));
        ASSERT_FALSE(p.send({{"type", "update"},
                             {"seq", 1},
                             {"scene", {{"viewport", {{"width", 8 + i % 32}, {"height", 8}}}}}}));
        ASSERT_FALSE(p.send({{"type", "render"}, {"seq", i + 1}}));
    }
    int frames = 0;
    for (std::size_t i = 0; i < peers.size(); ++i) {
        auto& p = *peers[i];
        EXPECT_EQ(p.read_json()["type"], "loaded") << "connection " << i;
        auto m = p.read(60s);
        ASSERT_TRUE(m) << "connection " << i << ": " << m.error().message();
        ASSERT_FALSE(m->text) << m->data;
        auto f = protocol::decode_frame(
            std::span(reinterpret_cast<const std::uint8_t*>(m->data.data()), m->data.size()));
        ASSERT_TRUE(f);
        EXPECT_EQ(f->header.request_seq, i + 1);
        EXPECT_EQ(f->header.width, 8 + i % 32);
        ++frames;
    }
    EXPECT_EQ(frames, kClients);
    // One goes: a new one gets its place.
    peers.front()->close();
    peers.erase(peers.begin());
    bool replaced = false;
    for (int attempt = 0; attempt < 100 && !replaced; ++attempt) {
        Peer again(io, s.port, "127.0.0.101");
        replaced = again.ok() && !again.send({{"type", "hello"}, {"protocol", 1}}) &&
                   again.read_json()["type"] == "welcome";
        if (!replaced)
            std::this_thread::sleep_for(20ms);
    }
    EXPECT_TRUE(replaced);
    peers.clear();
    connections_return_to(s, before);
    another_client_renders(s);
}

// ---- 70 resets mid-frame
// ---------------------------------------------------------------------------

TEST_F(Robustness, SeventyConnectionsResetMidFrameLeaveNothingBehind) {
    auto& s = server(unlimited_config());
    const std::size_t before = s.server.connections();
    asio::io_context io;
    int mid_frame = 0;
    for (int i = 0; i < 70; ++i) {
        SCOPED_TRACE(fmt::format("connection {}", i));
        // A small receive buffer: the server's frame cannot all be taken off its hands.
        Peer p(io, s.port, "127.0.0.1", 4096);
        ASSERT_TRUE(p.ok());
        ASSERT_FALSE(p.send({{"type", "hello"}, {"protocol", 1}}));
        ASSERT_EQ(p.read_json()["type"], "welcome");
        ASSERT_FALSE(p.send({{"type", "load"}, {"dataset", "small"}}));
        ASSERT_EQ(p.read_json()["type"], "loaded");
        ASSERT_FALSE(p.send({{"type", "update"},
                             {"seq", 1},
                             {"scene",
                              {{"viewport", {{"width", 128}, {"height", 96}}},
                               {"quality", {{"preset", "interactive"}}},
                               {"background", {0.2, 0.3, 0.4, 1}}}}}));
        const int kind = i % 5;
        if (kind == 3) {
            // In a review session of its own: the session's frame is on its way.
            ASSERT_FALSE(p.send({{"type", "session_create"}, {"dataset", "small"}}));
            (void)p.read_raw(300);
        } else if (kind == 4) {
            // The client's own frame cut short: a header announcing 5000 bytes, then 1000.
            ASSERT_FALSE(p.send({{"type", "stream"}, {"enabled", true}, {"lossless", true}}));
            std::string partial = ws_frame(1, std::string(5000, ' '));
            partial.resize(1000);
            p.write_raw(partial);
        } else {
            // The middle of the server's frame: its header and a few hundred bytes of it.
            if (kind == 1) {
                ASSERT_FALSE(p.send({{"type", "stream"}, {"enabled", true}}));
            }
            ASSERT_FALSE(p.send({{"type", "render"}, {"seq", 2}, {"encoding", "png"}}));
            const std::string got = p.read_raw(300);
            ASSERT_GE(got.size(), 2u);
            EXPECT_EQ(static_cast<unsigned char>(got[0]), 0x82) << "not a binary frame's start";
            const unsigned len7 = static_cast<unsigned char>(got[1]) & 0x7f;
            EXPECT_GE(len7, 126u) << "a frame smaller than what was read";
            ++mid_frame;
        }
        p.reset();
    }
    EXPECT_EQ(mid_frame, 42);
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
    for (int i = 0; i < 200 && s.server.review_sessions() > 0; ++i)
        std::this_thread::sleep_for(25ms);
    EXPECT_EQ(s.server.review_sessions(), 0u) << "a reset connection's session was left open";
}

// ---- auth and role checks no other test makes
// --------------------------------------------------------

constexpr const char* kPresenterToken = "robust-presenter-token-0123456";
constexpr const char* kViewerBToken = "robust-viewer-b-token-01234567";

class RobustRoles : public Robustness {
  protected:
    static ServerConfig token_config() {
        ServerConfig c = base_config();
        auto tokens = TokenStore::from_json(
            json{{"tokens",
                  {{{"name", "dr-lee"}, {"role", "viewer"}, {"token", kViewerToken}},
                   {{"name", "dr-park"}, {"role", "viewer"}, {"token", kViewerBToken}},
                   {{"name", "dr-chen"}, {"role", "presenter"}, {"token", kPresenterToken}},
                   {{"name", "ops"},
                    {"role", "admin"},
                    {"sha256", TokenStore::sha256_hex(kAdminToken)}}}}});
        EXPECT_TRUE(tokens) << tokens.error();
        c.tokens = std::make_shared<const TokenStore>(std::move(*tokens));
        auto db = BookmarkStore::open(":memory:");
        EXPECT_TRUE(db) << db.error();
        c.bookmarks = std::move(*db);
        c.rejoin_grace = 0ms;
        return c;
    }
    static json hello_with(const json& token) {
        return {{"type", "hello"}, {"protocol", 1}, {"token", token}};
    }
};

TEST_F(RobustRoles, TokensThatAreNotTheTokenAreRefused) {
    auto& s = server(token_config());
    const std::string viewer = kViewerToken;
    for (const json& token :
         {json(TokenStore::sha256_hex(kAdminToken)),  // the stored digest is not the token
          json(""), json(viewer + " "), json(" " + viewer),
          json(viewer.substr(0, viewer.size() - 1)), json(viewer + std::string(1, '\0')),
          json("dr-lee"), json("ops"), json(std::string(4000, 'a'))}) {
        auto& c = connect(s);
        const json e = roundtrip(c, hello_with(token));
        EXPECT_EQ(e.value("code", ""), "unauthorized") << token.dump() << " -> " << e.dump();
        EXPECT_TRUE(e.value("fatal", false));
        EXPECT_FALSE(c.read(10s));
        EXPECT_EQ(c.close_code(), 4001) << token.dump();
    }
    // A token of the wrong type is a bad field: nothing authenticated, the connection goes on.
    auto& c = connect(s);
    for (const json& token :
         {json(12345), json(true), json::array({kAdminToken}), json{{"token", kAdminToken}}}) {
        const json e = roundtrip(c, hello_with(token));
        EXPECT_EQ(e.value("code", ""), "bad_field") << token.dump() << " -> " << e.dump();
        EXPECT_EQ(e.value("field", ""), "token") << e.dump();
        EXPECT_EQ(roundtrip(c, {{"type", "load"}, {"dataset", "small"}}).value("code", ""),
                  "hello_required");
    }
    const json w = roundtrip(c, hello_with(kPresenterToken));
    EXPECT_EQ(w.value("user", ""), "dr-chen");
    EXPECT_EQ(w.value("role", ""), "presenter");
}

TEST_F(RobustRoles, ASecondHelloNeverChangesWhoTheConnectionIs) {
    auto& s = server(token_config());
    auto& v = connect(s);
    ASSERT_EQ(roundtrip(v, hello_with(kViewerToken))["role"], "viewer");
    for (const json& token : {json(kAdminToken), json(kPresenterToken), json("not-a-token-x")}) {
        const json w = roundtrip(v, hello_with(token));
        EXPECT_EQ(w.value("type", ""), "welcome") << w.dump();
        EXPECT_EQ(w.value("user", ""), "dr-lee");
        EXPECT_EQ(w.value("role", ""), "viewer");
    }
    ASSERT_EQ(roundtrip(v, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
    const json e = roundtrip(v, {{"type", "session_create"}, {"dataset", "small"}, {"seq", 4}});
    EXPECT_EQ(e.value("code", ""), "forbidden") << e.dump();
}

TEST_F(RobustRoles, MetricsNeedsExactlyAnAdminBearerToken) {
    auto& s = server(token_config());
    const std::string admin = kAdminToken;
    EXPECT_EQ(http_get(s.port, "/metrics").first, 401);
    EXPECT_EQ(http_get(s.port, "/metrics", TokenStore::sha256_hex(kAdminToken)).first, 401);
    EXPECT_EQ(http_get(s.port, "/metrics", admin + "x").first, 401);
    EXPECT_EQ(http_get(s.port, "/metrics", kViewerToken).first, 403);
    EXPECT_EQ(http_get(s.port, "/metrics", kPresenterToken).first, 403);
    EXPECT_EQ(http_get(s.port, "/metrics", admin).first, 200);
    // Other schemes, or the token without one, are not a bearer token.
    for (const std::string& header :
         std::vector<std::string>{"Basic " + admin, admin, "Bearer", "Token " + admin}) {
        RawSocket r(s.port);
        r.write("GET /metrics HTTP/1.1\r\nHost: x\r\nAuthorization: " + header + "\r\n\r\n");
        EXPECT_EQ(r.response_status(), 401) << header;
    }
    EXPECT_EQ(http_get(s.port, "/healthz").first, 200);
}

TEST_F(RobustRoles, AnUnauthorizedHelloThenInvalidUtf8LeavesNoConnectionBehind) {
    // Finding 4 of fuzz_server_session (docs/fuzzing.md): after the fatal `unauthorized`, the
    // server closes after flushing; a text frame that is not UTF-8 arriving meanwhile makes
    // Beast fail the connection itself, racing that close. Sometimes the session then outlived
    // its client, and 16 such sessions locked their address out (max_pending_per_address).
    // The race is timing-dependent: many rounds, both frames in one TCP write or apart.
    auto& s = server(token_config());
    const std::size_t before = s.server.connections();
    const std::string hello = ws_frame(1, R"({"type":"hello","protocol":1})");
    const std::string bad = ws_frame(1, "{\"type\":\"\xff\"}");
    for (int i = 0; i < 40; ++i) {
        SCOPED_TRACE(fmt::format("round {}", i));
        // One address for all: left-behind sessions would refuse the 17th connection.
        RawSocket r(s.port, "127.0.4.1");
        ASSERT_TRUE(r.connected());
        ASSERT_EQ(r.upgrade(), 101) << r.head();
        if (i % 3 == 0) {
            ASSERT_TRUE(r.write(hello + bad));
        } else {
            ASSERT_TRUE(r.write(hello));
            if (i % 3 == 2)
                std::this_thread::sleep_for(std::chrono::milliseconds(i % 5));
            ASSERT_TRUE(r.write(bad));
        }
        if (i % 4 == 1)
            continue;  // the client goes at once, as the fuzzer's did
        // Either close is right (4001 for the hello, 1007 for the frame); the TCP connection
        // must end either way.
        const auto code = r.close_code(10s);
        EXPECT_TRUE(code == 4001 || code == 1007 || code == 0) << (code ? *code : -1);
        if (i % 2 == 0)
            (void)r.write(ws_frame(8, "\x03\xe8"));  // the close handshake's reply
        EXPECT_TRUE(r.ends(10s)) << "the TCP connection was left open";
    }
    connections_return_to(s, before);
    another_client_renders(s, hello_with(kAdminToken));
}

TEST_F(RobustRoles, InASessionEachActionChecksItsRole) {
    auto& s = server(token_config());
    auto& p = connect(s);
    ASSERT_EQ(roundtrip(p, hello_with(kPresenterToken))["type"], "welcome");
    ASSERT_EQ(roundtrip(p, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
    send(p, {{"type", "update"},
             {"seq", 1},
             {"scene", {{"viewport", {{"width", 40}, {"height", 40}}}}}});
    send(p, {{"type", "session_create"}, {"dataset", "small"}, {"seq", 2}});
    const std::string id = read_type(p, "session")["id"];
    auto& a = connect(s);  // viewer, participant 2
    auto& b = connect(s);  // viewer, participant 3
    for (auto [c, token] : {std::pair{&a, kViewerToken}, std::pair{&b, kViewerBToken}}) {
        ASSERT_EQ(roundtrip(*c, hello_with(token))["type"], "welcome");
        send(*c, {{"type", "session_join"}, {"id", id}});
        ASSERT_EQ(read_type(*c, "session")["id"], id);
    }
    // A viewer that neither holds the floor nor presents may not grant, deny or take it.
    send(a, {{"type", "floor"}, {"action", "request"}, {"seq", 10}});
    read_until(p, [](const json& j) { return j.value("event", "") == "requested"; });
    send(b, {{"type", "floor"}, {"action", "grant"}, {"participant", 2}, {"seq", 11}});
    json e = read_error(b);
    EXPECT_EQ(e.value("code", ""), "floor_refused") << e.dump();
    EXPECT_EQ(e.value("seq", 0), 11);
    send(b, {{"type", "floor"}, {"action", "deny"}, {"participant", 2}, {"seq", 12}});
    e = read_error(b);
    EXPECT_EQ(e.value("code", ""), "floor_refused") << e.dump();
    send(b, {{"type", "floor"}, {"action", "take"}, {"seq", 13}});
    EXPECT_EQ(read_error(b).value("code", ""), "forbidden");
    // Nor remove another's annotation; the presenter may.
    send(a, {{"type", "annotate"}, {"screen", {0.5, 0.5}}, {"label", "by a"}, {"seq", 14}});
    const auto first = read_until(a, [](const json& j) { return j.value("seq", 0) == 14; });
    ASSERT_EQ(first.value("type", ""), "annotation") << first.dump();
    send(b, {{"type", "annotation_remove"}, {"id", first["id"]}, {"seq", 15}});
    e = read_error(b);
    EXPECT_EQ(e.value("code", ""), "forbidden") << e.dump();
    EXPECT_EQ(e.value("seq", 0), 15);
    send(p, {{"type", "annotation_remove"}, {"id", first["id"]}, {"seq", 16}});
    EXPECT_EQ(read_until(p, [](const json& j) { return j.value("seq", 0) == 16; })["type"],
              "annotation_removed");
    // Holding the floor, a viewer drives and may remove others' annotations.
    send(a, {{"type", "annotate"}, {"screen", {0.2, 0.5}}, {"label", "by a again"}, {"seq", 17}});
    const auto second = read_until(a, [](const json& j) { return j.value("seq", 0) == 17; });
    send(p, {{"type", "floor"}, {"action", "grant"}, {"participant", 3}, {"seq", 18}});
    read_until(b, [](const json& j) { return j.value("event", "") == "handed_over"; });
    send(b, {{"type", "annotation_remove"}, {"id", second["id"]}, {"seq", 19}});
    EXPECT_EQ(read_until(b, [](const json& j) { return j.value("seq", 0) == 19; })["type"],
              "annotation_removed");
    // The viewer without the floor may save a bookmark but not restore one, nor drive.
    send(a, {{"type", "bookmark_save"}, {"name", "a's view"}, {"seq", 20}});
    const json saved = read_until(a, [](const json& j) { return j.value("seq", 0) == 20; });
    ASSERT_EQ(saved.value("type", ""), "bookmark") << saved.dump();
    send(a, {{"type", "bookmark_restore"}, {"id", saved["bookmark"]["id"]}, {"seq", 21}});
    EXPECT_EQ(read_error(a).value("code", ""), "not_driver");
    send(a, {{"type", "update"}, {"seq", 22}, {"scene", {{"camera", camera_at(1.0)}}}});
    EXPECT_EQ(read_error(a).value("code", ""), "not_driver");
    // The presenter (not the driver now) may take the floor back.
    send(p, {{"type", "floor"}, {"action", "take"}, {"seq", 23}});
    EXPECT_EQ(read_until(p, [](const json& j) { return j.value("event", "") == "taken"; })["to"],
              1);
}

// ---- catalogue ids that look like paths
// ------------------------------------------------------------

TEST_F(Robustness, DatasetIdsAreNeverPaths) {
    auto& s = server(unlimited_config());
    auto& c = connect(s);
    ASSERT_EQ(roundtrip(c, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    const std::vector<std::string> ids = {
        "../small",
        "small/../small",
        "./small",
        "/small",
        "small/",
        "small\\..\\small",
        "..\\..\\windows\\win.ini",
        "%2e%2e%2fsmall",
        "..%2fsmall",
        "small%00",
        std::string("small\0", 6),
        "SMALL",
        " small",
        "small ",
        "small\n",
        "~/.ssh/id_rsa",
        "file:///etc/passwd",
        "phantom/../../../../../../etc/passwd",
        "/etc/passwd",
        "/proc/self/environ",
        TENSORCAST_SOURCE_DIR "/protocol/scene.schema.json",
        TENSORCAST_SOURCE_DIR,
        "/dev/zero",
        "\\\\server\\share\\x.nii",
    };
    int seq = 10;
    for (const auto& id : ids) {
        const json e = roundtrip(c, {{"type", "load"}, {"dataset", id}, {"seq", ++seq}});
        EXPECT_EQ(e.value("code", ""), "unknown_dataset") << json(id).dump() << " -> " << e.dump();
        EXPECT_EQ(e.value("field", ""), "dataset");
        EXPECT_EQ(e.value("seq", 0), seq);
        const json f = roundtrip(c, {{"type", "session_create"}, {"dataset", id}, {"seq", ++seq}});
        EXPECT_EQ(f.value("code", ""), "unknown_dataset") << json(id).dump() << " -> " << f.dump();
    }
    EXPECT_EQ(s.server.review_sessions(), 0u);
    EXPECT_EQ(roundtrip(c, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
}

// ---- client strings reaching the log
// ---------------------------------------------------------------

/// Captures the log's lines while alive; restores the level, the format and the sink.
struct LogCapture {
    LogCapture(LogLevel level, LogFormat format)
        : level_before(log_level()), format_before(log_format()) {
        set_log_level(level);
        set_log_format(format);
        set_log_sink([this](std::string_view line) {
            std::lock_guard lock(mutex);
            lines.emplace_back(line);
        });
    }
    ~LogCapture() {
        set_log_sink({});
        set_log_level(level_before);
        set_log_format(format_before);
    }
    std::vector<std::string> snapshot() {
        std::lock_guard lock(mutex);
        return lines;
    }
    /// Waits until a line contains `what`.
    bool wait_for(const std::string& what) {
        for (int i = 0; i < 400; ++i) {
            for (const auto& l : snapshot())
                if (l.find(what) != std::string::npos)
                    return true;
            std::this_thread::sleep_for(10ms);
        }
        return false;
    }
    std::mutex mutex;
    std::vector<std::string> lines;
    LogLevel level_before;
    LogFormat format_before;
};

/// A line is one record: one newline, at its end, and no other C0 control character but tab
/// (no CR, no ESC, no NUL). (DEL and the C1 controls: see the known failure below.)
void expect_one_record(const std::string& line) {
    ASSERT_FALSE(line.empty());
    EXPECT_EQ(line.back(), '\n') << line;
    for (std::size_t i = 0; i + 1 < line.size(); ++i) {
        const auto c = static_cast<unsigned char>(line[i]);
        EXPECT_FALSE(c < 0x20 && c != '\t')
            << "control character " << static_cast<int>(c) << " at " << i << " in " << line;
    }
}

/// What a client sends to forge log records: newlines, a fake record, terminal escapes, NUL.
const std::string kForged = "2026-01-01T00:00:00.000Z error forged record";
std::string forging_text() {
    return "probe\n" + kForged + "\r\n" + kForged + "\r\x1b[2J\x1b]0;title\x07\b\v\f\x7f" +
           std::string(1, '\0') + "end\ttab";
}

TEST_F(RobustRoles, ClientStringsCannotForgeLogRecordsAndTokensAreNeverLogged) {
    const std::string evil = forging_text();
    for (const LogFormat format : {LogFormat::text, LogFormat::json}) {
        SCOPED_TRACE(format == LogFormat::text ? "text" : "json");
        LogCapture log(LogLevel::debug, format);
        auto& s = server(token_config());
        auto& c = connect(s);
        const json w = roundtrip(
            c, {{"type", "hello"}, {"protocol", 1}, {"token", kPresenterToken}, {"client", evil}});
        ASSERT_EQ(w["type"], "welcome");
        ASSERT_EQ(roundtrip(c, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
        // Client text in an error (logged at debug), a session and a bookmark name.
        EXPECT_EQ(roundtrip(c, {{"type", "render"}, {"seq", 2}, {evil, 1}}).value("code", ""),
                  "bad_field");
        EXPECT_EQ(roundtrip(c, {{"type", "load"}, {"dataset", evil}}).value("code", ""),
                  "unknown_dataset");
        send(c, {{"type", "session_create"}, {"dataset", "small"}, {"name", "x"}, {"seq", 3}});
        read_type(c, "session");
        send(c, {{"type", "bookmark_save"}, {"name", evil.substr(0, 150)}, {"seq", 4}});
        read_until(c, [](const json& j) { return j.value("seq", 0) == 4; });
        auto& d = connect(s);
        ASSERT_EQ(roundtrip(d, {{"type", "hello"},
                                {"protocol", 1},
                                {"token", kViewerToken},
                                {"client", evil}})["type"],
                  "welcome");
        send(d, {{"type", "session_join"}, {"id", "x\n" + kForged}});
        read_error(d);
        // A wrong token: refused; neither it nor a right one reaches the log.
        auto& bad = connect(s);
        EXPECT_EQ(roundtrip(bad, {{"type", "hello"},
                                  {"protocol", 1},
                                  {"token", "wrong-secret-token-0123456789"},
                                  {"client", evil}})
                      .value("code", ""),
                  "unauthorized");
        clients_.clear();
        ASSERT_TRUE(log.wait_for("dataset_open"));
        const auto lines = log.snapshot();
        ASSERT_GT(lines.size(), 5u);
        bool hello_seen = false, audit_seen = false;
        for (const auto& line : lines) {
            expect_one_record(line);
            EXPECT_NE(line.rfind(kForged, 0), 0u) << "a forged record: " << line;
            for (const char* secret :
                 {kPresenterToken, kViewerToken, "wrong-secret-token-0123456789"})
                EXPECT_EQ(line.find(secret), std::string::npos) << "a token in the log: " << line;
            if (format == LogFormat::text) {
                hello_seen = hello_seen ||
                             (line.find("hello from \"probe\\n" + kForged) != std::string::npos);
                audit_seen =
                    audit_seen || (line.find("audit event=dataset_open") != std::string::npos &&
                                   line.find("client=\"probe\\n") != std::string::npos);
            } else {
                const json j = json::parse(line, nullptr, false);
                ASSERT_TRUE(j.is_object()) << line;
                hello_seen = hello_seen ||
                             j.value("msg", "").find("hello from \"" + evil) != std::string::npos;
                audit_seen = audit_seen || (j.value("event", "") == "dataset_open" &&
                                            j.value("client", "") == evil);
            }
        }
        EXPECT_TRUE(hello_seen) << "the client's name did not reach the log, escaped";
        EXPECT_TRUE(audit_seen) << "the audit record does not name the client, escaped";
        servers_.clear();
    }
}

// C1 control characters arrive from the client as UTF-8 (U+0085 NEL is C2 85, U+009B CSI is
// C2 9B); NEL is a line break to Unicode-aware readers (Python's splitlines, Java's \R), so a
// client could start what looks like a new record there, and CSI is an escape sequence to
// terminals in 8-bit mode. The text log escapes them (and DEL), in the message and in the audit
// record's values (found by this test; fixed for issue 15).
TEST_F(Robustness, C1ControlsAndDelFromAClientAreEscapedInTheTextLog) {
    LogCapture log(LogLevel::info, LogFormat::text);
    auto& s = server();
    auto& c = connect(s);
    const std::string evil = "probe\xc2\x85" + kForged +
                             "\xc2\x9b"
                             "2J\xc2\x80\xc2\x9f\x7f"
                             "end";
    ASSERT_EQ(roundtrip(c, {{"type", "hello"}, {"protocol", 1}, {"client", evil}})["type"],
              "welcome");
    ASSERT_EQ(roundtrip(c, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
    clients_.clear();
    ASSERT_TRUE(log.wait_for("dataset_open"));
    for (const auto& line : log.snapshot()) {
        for (std::size_t i = 0; i + 1 < line.size(); ++i) {
            const auto a = static_cast<unsigned char>(line[i]);
            const auto b = static_cast<unsigned char>(line[i + 1]);
            EXPECT_FALSE(a == 0xc2 && b >= 0x80 && b <= 0x9f)
                << fmt::format("C1 control U+{:04X} written as is: ", b) << line;
            EXPECT_NE(a, 0x7f) << "DEL written as is: " << line;
        }
    }
}

// ---- 70 session joiners
// ----------------------------------------------------------------------------

TEST_F(Robustness, SeventySessionJoinersFillTheSessionAndTheRestAreRefused) {
    ServerConfig config = unlimited_config();
    config.stall_timeout = 120s;  // what is tested is the joining, not the stall timeout
    auto& s = server(config);
    const std::size_t before = s.server.connections();
    auto& p = connect(s);
    start(p);
    send(p, {{"type", "session_create"}, {"dataset", "small"}, {"seq", 2}});
    const json created = read_type(p, "session");
    const std::string id = created["id"];
    const std::size_t max = created["limits"]["max_participants"];
    ASSERT_EQ(max, config.max_participants);
    asio::io_context io;
    std::vector<std::unique_ptr<Peer>> in, refused;
    for (int i = 0; i < 70; ++i) {
        auto peer = std::make_unique<Peer>(io, s.port, fmt::format("127.0.5.{}", 1 + i / 8));
        ASSERT_TRUE(peer->ok());
        ASSERT_FALSE(peer->send({{"type", "hello"}, {"protocol", 1}}));
        ASSERT_EQ(peer->read_json()["type"], "welcome");
        ASSERT_FALSE(peer->send({{"type", "session_join"}, {"id", id}, {"seq", 100 + i}}));
        const json r = peer->read_json();
        if (in.size() + 1 < max) {
            ASSERT_EQ(r.value("type", ""), "session") << i << ": " << r.dump().substr(0, 300);
            EXPECT_EQ(r["participants"].size(), in.size() + 2);
            in.push_back(std::move(peer));
        } else {
            EXPECT_EQ(r.value("code", ""), "limit_reached") << i << ": " << r.dump();
            EXPECT_EQ(r.value("seq", 0), 100 + i);
            EXPECT_FALSE(r.value("fatal", true));
            refused.push_back(std::move(peer));
        }
    }
    ASSERT_EQ(in.size(), max - 1);
    ASSERT_EQ(refused.size(), 70 - (max - 1));
    // The driver moves: every follower sees it.
    send(p, {{"type", "update"}, {"seq", 5}, {"scene", {{"camera", camera_at(0.4)}}}});
    for (std::size_t i = 0; i < in.size(); ++i) {
        auto f = in[i]->frame_showing(5);
        ASSERT_TRUE(f) << "follower " << i;
        EXPECT_TRUE(f->shared);
        EXPECT_EQ(f->width, 40u);
    }
    // Some leave; as many of the refused get in, and see the next move too.
    for (std::size_t i = 0; i < refused.size(); ++i) {
        ASSERT_FALSE(in[i]->send({{"type", "session_leave"}, {"seq", 7}}));
        for (json r = in[i]->read_json(); r.value("type", "") != "session_left";
             r = in[i]->read_json())
            ASSERT_NE(r.value("type", ""), "read failed");
    }
    in.erase(in.begin(), in.begin() + static_cast<std::ptrdiff_t>(refused.size()));
    for (auto& peer : refused) {
        ASSERT_FALSE(peer->send({{"type", "session_join"}, {"id", id}, {"seq", 8}}));
        json r = peer->read_json();
        ASSERT_EQ(r.value("type", ""), "session") << r.dump().substr(0, 300);
        EXPECT_EQ(r["participants"].size(), in.size() + 2);
        in.push_back(std::move(peer));
    }
    ASSERT_EQ(in.size(), max - 1);
    send(p, {{"type", "update"}, {"seq", 6}, {"scene", {{"camera", camera_at(0.8)}}}});
    for (std::size_t i = 0; i < in.size(); ++i)
        ASSERT_TRUE(in[i]->frame_showing(6)) << "follower " << i;
    in.clear();
    clients_.clear();
    connections_return_to(s, before);
    for (int i = 0; i < 200 && s.server.review_sessions() > 0; ++i)
        std::this_thread::sleep_for(25ms);
    EXPECT_EQ(s.server.review_sessions(), 0u);
}

// ---- annotation and pointer floods while reading
// ----------------------------------------------------

TEST_F(Robustness, AnAnnotationFloodStopsAtTheSessionsCap) {
    ServerConfig config = base_config();
    config.rejoin_grace = 0ms;
    auto& s = server(config);
    auto& p = connect(s);
    start(p);
    send(p, {{"type", "session_create"}, {"dataset", "small"}, {"seq", 2}});
    const std::string id = read_type(p, "session")["id"];
    auto& f = connect(s);
    ASSERT_EQ(roundtrip(f, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    send(f, {{"type", "session_join"}, {"id", id}});
    read_type(f, "session");
    read_until(p, [](const json& j) { return j.value("event", "") == "joined"; });

    // 300 annotations: 256 are kept (the session's cap), the rest refused; the follower is told
    // of each kept one. Each side reads on its own thread, as a real client would.
    constexpr int kAnnotations = 300;
    std::atomic<int> follower_saw{0};
    std::jthread follower([&] {
        for (;;) {
            const json j =
                read_until(f, [](const json& m) { return m.value("type", "") == "annotation"; });
            if (j.is_null() || j.value("label", "") == "end")
                return;
            ++follower_saw;
        }
    });
    // (In bursts of 25, each read before the next: a client that leaves 64 replies unread is cut
    // for not reading, which is not what is tested here.)
    int kept = 0, capped = 0;
    json first_kept;
    for (int burst = 0; burst < kAnnotations; burst += 25) {
        for (int i = burst; i < burst + 25; ++i)
            send(p, {{"type", "annotate"},
                     {"world", {1.0 * i, -2.0, 3.0}},
                     {"label", fmt::format("mark {}", i)},
                     {"seq", 1000 + i}});
        for (int i = burst; i < burst + 25; ++i) {
            const json r = read_until(p, [](const json& j) { return j.contains("seq"); });
            EXPECT_EQ(r.value("seq", 0), 1000 + i) << r.dump();
            if (r.value("type", "") == "annotation") {
                if (kept++ == 0)
                    first_kept = r;
            } else {
                EXPECT_EQ(r.value("code", ""), "limit_reached") << r.dump();
                EXPECT_FALSE(r.value("fatal", true));
                ++capped;
            }
        }
    }
    EXPECT_EQ(kept, 256);
    EXPECT_EQ(capped, kAnnotations - 256);
    // Room again once one is removed.
    send(p, {{"type", "annotation_remove"}, {"id", first_kept["id"]}, {"seq", 5000}});
    EXPECT_EQ(read_until(p, [](const json& j) { return j.value("seq", 0) == 5000; })["type"],
              "annotation_removed");
    send(p, {{"type", "annotate"}, {"screen", {0.5, 0.5}}, {"label", "end"}, {"seq", 5001}});
    EXPECT_EQ(read_until(p, [](const json& j) { return j.value("seq", 0) == 5001; })["type"],
              "annotation");
    follower.join();
    EXPECT_EQ(follower_saw.load(), 256);

    // A late joiner gets the 256 annotations the session holds.
    auto& late = connect(s);
    ASSERT_EQ(roundtrip(late, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    send(late, {{"type", "session_join"}, {"id", id}});
    EXPECT_EQ(read_type(late, "session")["annotations"].size(), 256u);
}

// A burst of pointers from one participant (within the rate limit's burst of 480) is read and
// fanned out far faster than each receiver's one-message-at-a-time write loop empties its queue.
// Before issue 15's fix the receivers' queues passed 64 within milliseconds and readers were cut
// as "not reading" (the driver after 71 pointers). Now a participant's newer pointer replaces its
// older one still queued, and only a backlog that lasts (over 64 for 1 s) or grows past 1 MiB
// counts as not reading.
TEST_F(Robustness, APointerFloodIsRateLimitedAndTheOthersKeepTheirConnection) {
    ServerConfig config = base_config();
    config.rejoin_grace = 0ms;
    // A limit the flood exceeds however slowly this machine sends (the default 240/s with a
    // burst of 480 is not exceeded when 600 sends take over half a second, as under the
    // sanitizers beside a build), and no closing for flooding while it lasts.
    config.rate_per_s = 40;
    config.rate_burst = 200;
    config.flood_after = 60s;
    auto& s = server(config);
    auto& p = connect(s);
    start(p);
    send(p, {{"type", "session_create"}, {"dataset", "small"}, {"seq", 2}});
    const std::string id = read_type(p, "session")["id"];
    auto& f = connect(s);
    ASSERT_EQ(roundtrip(f, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    send(f, {{"type", "session_join"}, {"id", id}});
    read_type(f, "session");
    read_until(p, [](const json& j) { return j.value("event", "") == "joined"; });
    // 600 pointers at once from the follower, over the burst of 200: the rest are dropped with
    // rate_limited (not fatal); the driver, reading all the while, gets pointers (a newer one
    // replaces an older one still queued for it, so not necessarily all of those let through)
    // and keeps its connection.
    std::atomic<int> pointers{0};
    std::jthread driver([&] {
        for (;;) {
            const json j =
                read_until(p, [](const json& m) { return m.value("type", "") == "pointer"; });
            if (j.is_null() || j.value("label", "") == "sentinel")
                return;  // the follower's last pointer, sent after its flood and a pause
            ++pointers;
        }
    });
    for (int i = 0; i < 600; ++i)
        send(f, {{"type", "pointer"}, {"screen", {(i % 100) / 100.0, 0.5}}, {"label", "here"}});
    const json limited =
        read_until(f, [](const json& j) { return j.value("type", "") == "error"; });
    EXPECT_EQ(limited.value("code", ""), "rate_limited") << limited.dump();
    EXPECT_FALSE(limited.value("fatal", true));
    std::this_thread::sleep_for(1500ms);  // the bucket refills
    send(f, {{"type", "annotation_remove"}, {"id", 999999}, {"seq", 6000}});
    EXPECT_EQ(
        read_until(f, [](const json& j) { return j.value("seq", 0) == 6000; }).value("field", ""),
        "id");
    send(f, {{"type", "pointer"}, {"screen", {0.1, 0.1}}, {"label", "sentinel"}});
    driver.join();
    EXPECT_GE(pointers.load(), 1);
    EXPECT_LT(pointers.load(), 600);
    // Both go on.
    for (auto* c : {&p, &f}) {
        send(*c, {{"type", "ack"}, {"frame", 1000000}});
        const json e = read_error(*c);
        EXPECT_EQ(e.is_object() ? e.value("field", "") : "", "frame")
            << (c == &p ? "the driver's" : "the follower's") << " connection was cut";
    }
}

// ---- bookmark names with SQL metacharacters
// ---------------------------------------------------------

TEST_F(Robustness, BookmarkNamesWithSqlMetacharactersAreStoredAsTheyAre) {
    ServerConfig config = base_config();
    auto db = BookmarkStore::open(":memory:");
    ASSERT_TRUE(db) << db.error();
    std::shared_ptr<BookmarkStore> store = std::move(*db);
    config.bookmarks = store;
    config.rejoin_grace = 0ms;
    auto& s = server(config);
    auto& p = connect(s);
    start(p);
    send(p, {{"type", "session_create"}, {"dataset", "small"}, {"seq", 2}});
    const std::string id = read_type(p, "session")["id"];
    const std::vector<std::string> names = {
        "x'); DROP TABLE bookmarks; --",
        "'; DELETE FROM bookmarks WHERE 1=1; --",
        "' OR '1'='1",
        "\" OR \"\"=\"",
        "' UNION SELECT name, sql, 1, 1, 1, 1, 1 FROM sqlite_master --",
        "Robert'); DROP TABLE students;--",
        "%",
        "_",
        "%_%",
        "a%b_c[d]^e*",
        "\\",
        "\\'; --",
        "?1 ?2 :name @var $x",
        "/* comment */ --",
        "; ATTACH DATABASE '/tmp/x.db' AS x; --",
        "PRAGMA writable_schema=1;",
        std::string("name with a NUL ") + '\0' + " inside",
        "\xe2\x80\x94 \xf0\x9f\x98\x80 \xe6\xbc\xa2",
        std::string(200, '\''),
    };
    std::map<std::int64_t, std::string> saved;
    int seq = 10;
    for (const auto& name : names) {
        send(p, {{"type", "bookmark_save"}, {"name", name}, {"seq", ++seq}});
        const json r = read_until(p, [&](const json& j) { return j.value("seq", 0) == seq; });
        ASSERT_EQ(r.value("type", ""), "bookmark") << json(name).dump() << " -> " << r.dump();
        EXPECT_EQ(r["bookmark"]["name"], name);
        saved[r["bookmark"]["id"].get<std::int64_t>()] = name;
    }
    ASSERT_EQ(saved.size(), names.size());
    // Every one is listed, byte for byte.
    send(p, {{"type", "bookmark_list"}, {"session", id}, {"seq", 100}});
    const json list = read_type(p, "bookmarks");
    ASSERT_EQ(list["items"].size(), names.size());
    for (const auto& b : list["items"])
        EXPECT_EQ(b["name"], saved[b["id"].get<std::int64_t>()]) << b.dump();
    // Filters are values, not patterns or SQL.
    for (const json& filter :
         {json{{"session", "' OR '1'='1"}}, json{{"session", "%"}}, json{{"session", "_%"}},
          json{{"dataset", "%"}}, json{{"dataset", "small' --"}}, json{{"dataset", "' OR 1=1 --"}},
          json{{"session", id + "' OR '1'='1"}}}) {
        json m = {{"type", "bookmark_list"}, {"seq", 101}};
        m.update(filter);
        send(p, m);  // the session's frames may come first: read past them
        const json r = read_until(p, [](const json& j) { return j.value("seq", 0) == 101; });
        ASSERT_EQ(r.value("type", ""), "bookmarks") << r.dump();
        EXPECT_EQ(r["items"].size(), 0u) << filter.dump();
    }
    // The table is there, whole; a bookmark forks with its name.
    ASSERT_EQ(store->integrity_check_sync().value_or("failed"), "ok");
    auto all = store->list_sync({.session = id, .limit = 1000});
    ASSERT_TRUE(all) << all.error();
    EXPECT_EQ(all->size(), names.size());
    auto& q = connect(s);
    ASSERT_EQ(roundtrip(q, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    send(q, {{"type", "session_create"}, {"from_bookmark", saved.begin()->first}, {"seq", 1}});
    EXPECT_EQ(read_type(q, "session")["name"], saved.begin()->second);
}

}  // namespace
}  // namespace tc

// What a security probe of issue 15 checked that only the real server binary decides: where
// --open is allowed (only on a loopback address, whatever way the address is written), and that
// TLS below 1.2 is refused (the TLS context is made in server/main.cpp). (kill -9 during bookmark
// bursts: tests/e2e/session_e2e_test.cpp.)
#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <openssl/err.h>
#include <openssl/ssl.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "e2e/e2e_support.hpp"
#include "ws_client.hpp"

namespace {

using namespace tc::e2e;
using namespace std::chrono_literals;
using nlohmann::json;

/// tensorcast-server serve with exactly `args` (after "serve"); stopped (SIGTERM) when destroyed.
/// Reads its first two lines: the address it listens on, then "ready".
class Serve {
  public:
    explicit Serve(const std::vector<std::string>& options) {
        std::vector<std::string> args{TENSORCAST_SERVER_BIN, "serve"};
        args.insert(args.end(), options.begin(), options.end());
        int out[2];
        if (::pipe(out) != 0)
            return;
        std::vector<char*> argv;
        for (auto& a : args)
            argv.push_back(a.data());
        argv.push_back(nullptr);
        posix_spawn_file_actions_t fa;
        posix_spawn_file_actions_init(&fa);
        posix_spawn_file_actions_adddup2(&fa, out[1], STDOUT_FILENO);
        posix_spawn_file_actions_addclose(&fa, out[0]);
        if (posix_spawn(&pid_, argv[0], &fa, nullptr, argv.data(), environ) != 0)
            pid_ = -1;
        posix_spawn_file_actions_destroy(&fa);
        ::close(out[1]);
        out_ = ::fdopen(out[0], "r");
        for (int line = 0; line < 2 && out_; ++line) {
            char buf[512];
            if (!std::fgets(buf, sizeof buf, out_))
                break;
            const std::string l(buf);
            if (line == 0) {
                // tensorcast-server listening on ws://HOST:PORT/v1
                const auto scheme = l.find("://");
                const auto path = l.rfind("/v1");
                if (scheme != std::string::npos && path != std::string::npos) {
                    const std::string authority = l.substr(scheme + 3, path - scheme - 3);
                    const auto colon = authority.rfind(':');
                    host_ = authority.substr(0, colon);
                    if (host_.size() > 2 && host_.front() == '[')
                        host_ = host_.substr(1, host_.size() - 2);
                    port_ = std::atoi(authority.c_str() + colon + 1);
                }
            }
            ready_ = ready_ || l.rfind("ready", 0) == 0;
        }
    }
    ~Serve() {
        if (pid_ > 0) {
            ::kill(pid_, SIGTERM);
            int st = 0;
            ::waitpid(pid_, &st, 0);
        }
        if (out_)
            std::fclose(out_);
    }
    Serve(const Serve&) = delete;
    Serve& operator=(const Serve&) = delete;
    bool ready() const { return ready_ && port_ > 0; }
    const std::string& host() const { return host_; }
    int port() const { return port_; }

  private:
    pid_t pid_ = -1;
    FILE* out_ = nullptr;
    std::string host_;
    int port_ = 0;
    bool ready_ = false;
};

/// Whether this machine can listen on `host` (an IPv6 loopback may be missing in a container).
bool can_bind(const std::string& host) {
    const bool v6 = host.find(':') != std::string::npos;
    const int fd = ::socket(v6 ? AF_INET6 : AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    if (fd < 0)
        return false;
    bool ok = false;
    if (v6) {
        sockaddr_in6 a{};
        a.sin6_family = AF_INET6;
        ok = ::inet_pton(AF_INET6, host.c_str(), &a.sin6_addr) == 1 &&
             ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0;
    } else {
        sockaddr_in a{};
        a.sin_family = AF_INET;
        ok = ::inet_pton(AF_INET, host.c_str(), &a.sin_addr) == 1 &&
             ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0;
    }
    ::close(fd);
    return ok;
}

TEST(RobustnessEndToEnd, OpenIsRefusedOnEveryAddressButLoopback) {
    // Any address, a public or private one, a link-local one, a name (other than "localhost",
    // which the server takes as 127.0.0.1 without asking a resolver): refused before anything
    // listens, with what to do instead.
    for (const std::string listen :
         {"0.0.0.0:0", "[::]:0", "192.0.2.10:0", "10.11.12.13:0", "172.16.0.1:0", "169.254.1.1:0",
          "[2001:db8::1]:0", "[fe80::1]:0", "127.0.0.1.nip.io:0", "localhost.:0", "0:0",
          "[::ffff:0.0.0.0]:0"}) {
        // (timeout: a server that did start is stopped, and fails the test, instead of hanging it.)
        const CommandResult r = run(fmt::format("timeout -s TERM 20 {} serve --open --listen '{}'",
                                                TENSORCAST_SERVER_BIN, listen));
        EXPECT_EQ(r.status, 2) << listen << ": " << r.output;
        EXPECT_NE(r.output.find("loopback"), std::string::npos) << listen << ": " << r.output;
        EXPECT_EQ(r.output.find("listening on"), std::string::npos) << listen << ": " << r.output;
    }
    // Tokens and --open together: refused too.
    const std::string tokens = temp_path("robust_tokens.json");
    std::ofstream(tokens)
        << R"({"tokens":[{"name":"a","role":"viewer","token":"tok-0123456789abcdef"}]})";
    const CommandResult both =
        run(fmt::format("timeout -s TERM 20 {} serve --open --tokens {} --listen 127.0.0.1:0",
                        TENSORCAST_SERVER_BIN, tokens));
    EXPECT_EQ(both.status, 2) << both.output;
    std::filesystem::remove(tokens);
}

TEST(RobustnessEndToEnd, OpenServesOnAnyLoopbackAddress) {
    // All of 127/8 is loopback, and so is ::1 ("localhost" is 127.0.0.1); a client there is the
    // anonymous admin.
    for (const auto& [listen, host] :
         std::vector<std::pair<std::string, std::string>>{{"127.0.0.1:0", "127.0.0.1"},
                                                          {"127.0.0.2:0", "127.0.0.2"},
                                                          {"127.255.255.254:0", "127.255.255.254"},
                                                          {"localhost:0", "127.0.0.1"},
                                                          {"[::1]:0", "::1"}}) {
        SCOPED_TRACE(listen);
        if (!can_bind(host)) {
            std::cout << "[ skipped ] " << host << ": no such address here\n";
            continue;
        }
        Serve s({"--open", "--listen", listen});
        ASSERT_TRUE(s.ready()) << "the server did not start on " << listen;
        EXPECT_EQ(s.host(), host);
        tc::client::WsClient c;
        auto ok = c.connect({host, std::to_string(s.port()), "/v1"}, 10s);
        ASSERT_TRUE(ok) << ok.error();
        ASSERT_TRUE(c.send_json({{"type", "hello"}, {"protocol", 1}}, 5s));
        auto w = c.read_json(10s);
        ASSERT_TRUE(w) << w.error();
        EXPECT_EQ((*w)["user"], "anonymous");
        EXPECT_EQ((*w)["role"], "admin");
    }
}

/// A TLS handshake with the server speaking only TLS version `version` (the client allows
/// every cipher and security level 0, so that only the server can refuse); then, when it
/// succeeded, GET /healthz over it. Returns the negotiated version (0: refused) and the error.
struct TlsResult {
    int version = 0;
    std::string error;
    std::string response;
};
TlsResult handshake_at(int port, int version) {
    TlsResult r;
    SSL_CTX* ctx = SSL_CTX_new(TLS_client_method());
    if (!ctx) {
        r.error = "SSL_CTX_new failed";
        return r;
    }
    SSL_CTX_set_security_level(ctx, 0);
    SSL_CTX_set_cipher_list(ctx, "ALL:@SECLEVEL=0");
    SSL_CTX_set_verify(ctx, SSL_VERIFY_NONE, nullptr);
    const bool settable = SSL_CTX_set_min_proto_version(ctx, version) == 1 &&
                          SSL_CTX_set_max_proto_version(ctx, version) == 1;
    const int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_port = htons(static_cast<std::uint16_t>(port));
    ::inet_pton(AF_INET, "127.0.0.1", &a.sin_addr);
    timeval tv{10, 0};
    ::setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    SSL* ssl = nullptr;
    if (!settable) {
        r.error = "this OpenSSL cannot be limited to that version";
    } else if (::connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0) {
        r.error = "connect failed";
    } else {
        ssl = SSL_new(ctx);
        SSL_set_fd(ssl, fd);
        ERR_clear_error();
        if (SSL_connect(ssl) == 1) {
            r.version = SSL_version(ssl);
            const std::string req = "GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n";
            SSL_write(ssl, req.data(), static_cast<int>(req.size()));
            char buf[4096];
            for (int n; (n = SSL_read(ssl, buf, sizeof buf)) > 0;)
                r.response.append(buf, static_cast<std::size_t>(n));
        } else {
            char buf[256];
            ERR_error_string_n(ERR_peek_last_error(), buf, sizeof buf);
            r.error = buf;
        }
    }
    if (ssl)
        SSL_free(ssl);
    ::close(fd);
    SSL_CTX_free(ctx);
    return r;
}

TEST(RobustnessEndToEnd, TlsBelow1_2IsRefusedAnd1_2And1_3Work) {
    TempDir dir("robust_tls");
    const CommandResult cert = run(fmt::format("bash '{}/deploy/make-dev-cert.sh' --force '{}'",
                                               TENSORCAST_SOURCE_DIR, dir.path));
    ASSERT_EQ(cert.status, 0) << cert.output;
    Server s({"--tls-cert", dir / "cert.pem", "--tls-key", dir / "key.pem"});
    ASSERT_TRUE(s.ready()) << (s.lines().empty() ? "" : s.lines()[0]);
    ASSERT_EQ(s.url().rfind("wss://", 0), 0u) << s.url();
    for (const int version : {TLS1_VERSION, TLS1_1_VERSION}) {
        SCOPED_TRACE(fmt::format("version 0x{:x}", version));
        const TlsResult r = handshake_at(s.port(), version);
        EXPECT_EQ(r.version, 0) << "the server spoke " << r.version << ": " << r.response;
        // The server refused it (a protocol_version alert), not our own library.
        EXPECT_NE(r.error.find("protocol version"), std::string::npos) << r.error;
    }
    for (const int version : {TLS1_2_VERSION, TLS1_3_VERSION}) {
        SCOPED_TRACE(fmt::format("version 0x{:x}", version));
        const TlsResult r = handshake_at(s.port(), version);
        EXPECT_EQ(r.version, version) << r.error;
        EXPECT_EQ(r.response.rfind("HTTP/1.1 200", 0), 0u) << r.response;
    }
}

}  // namespace

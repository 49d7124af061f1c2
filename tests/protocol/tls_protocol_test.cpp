// wss:// over loopback: the server's connections and the client both run the WebSocket over
// transport::AnyStream, which picks TCP or TLS at run time. This checks the TLS side end to end
// without GL, so it also runs under the sanitizers: the handshake, messages and frames both
// ways (byte for byte what ws:// carries), the closing handshake (TLS close_notify) that lets
// the server drop the connection, and a client that does not speak TLS to a TLS port.
#include <unistd.h>

#include <cstdlib>
#include <filesystem>

#include <boost/asio/ssl/context.hpp>

#include "protocol_fixture.hpp"

namespace tc {
namespace {

namespace fs = std::filesystem;
namespace ssl = boost::asio::ssl;

class TlsProtocol : public LoopbackProtocol {
  protected:
    static void SetUpTestSuite() {
        LoopbackProtocol::SetUpTestSuite();
        cert_dir_ = fs::temp_directory_path() / ("tensorcast_tls_" + std::to_string(::getpid()));
        const std::string cmd = "bash '" TENSORCAST_SOURCE_DIR
                                "/deploy/make-dev-cert.sh' --force '" +
                                cert_dir_.string() + "' > /dev/null";
        ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
    }
    static void TearDownTestSuite() {
        std::error_code ignored;
        fs::remove_all(cert_dir_, ignored);
        LoopbackProtocol::TearDownTestSuite();
    }

    static ServerConfig tls_config() {
        ServerConfig c = base_config();
        auto ctx = std::make_shared<ssl::context>(ssl::context::tls_server);
        boost::system::error_code ec;
        ctx->use_certificate_chain_file((cert_dir_ / "cert.pem").string(), ec);
        EXPECT_FALSE(ec) << ec.message();
        ctx->use_private_key_file((cert_dir_ / "key.pem").string(), ssl::context::pem, ec);
        EXPECT_FALSE(ec) << ec.message();
        c.tls = std::move(ctx);
        return c;
    }
    client::WsClient& connect_tls(TestServer& s) {
        clients_.push_back(std::make_unique<client::WsClient>(
            client::TlsOptions{(cert_dir_ / "cert.pem").string(), false}));
        auto ok = clients_.back()->connect({"127.0.0.1", std::to_string(s.port), "/v1", true}, 10s);
        EXPECT_TRUE(ok) << ok.error();
        return *clients_.back();
    }
    /// A lossless (PNG) and a JPEG frame of the same still state.
    static std::pair<Frame, Frame> two_frames(client::WsClient& c) {
        start(c);
        send(c, {{"type", "update"}, {"seq", 2}, {"scene", {{"camera", camera_at(0.7)}}}});
        send(c, {{"type", "render"}, {"seq", 3}, {"encoding", "png"}});
        auto png = next_frame(c, 30s);
        send(c, {{"type", "render"}, {"seq", 4}, {"encoding", "jpeg"}, {"quality", 90}});
        auto jpeg = next_frame(c, 30s);
        EXPECT_TRUE(png && jpeg);
        return {png.value_or(Frame{}), jpeg.value_or(Frame{})};
    }
    static bool wait_for_connections(TestServer& s, std::size_t n) {
        for (int i = 0; i < 500 && s.server.connections() != n; ++i)
            std::this_thread::sleep_for(10ms);
        return s.server.connections() == n;
    }

    static inline fs::path cert_dir_;
};

TEST_F(TlsProtocol, WssCarriesTheSameMessagesAndFramesAsWs) {
    auto& tls_server = server(tls_config());
    auto& plain_server = server();
    auto& secure = connect_tls(tls_server);
    auto& plain = connect(plain_server);
    EXPECT_TRUE(secure.tls());
    EXPECT_FALSE(plain.tls());

    const json welcome = roundtrip(secure, {{"type", "hello"}, {"protocol", 1}});
    ASSERT_EQ(welcome["type"], "welcome");
    const auto& features = welcome["capabilities"]["features"];
    EXPECT_NE(std::find(features.begin(), features.end(), "tls"), features.end());
    EXPECT_EQ(roundtrip(plain, {{"type", "hello"}, {"protocol", 1}})["capabilities"]["features"]
                  .dump()
                  .find("\"tls\""),
              std::string::npos);

    // The same requests on both: the same pixels, in the same bytes (the reference backend and
    // the encoders are deterministic), whatever the transport.
    const auto [png_tls, jpeg_tls] = two_frames(secure);
    const auto [png_plain, jpeg_plain] = two_frames(plain);
    EXPECT_EQ(png_tls.header.width, 40u);
    EXPECT_TRUE(png_tls.header.lossless);
    EXPECT_FALSE(png_tls.payload.empty());
    EXPECT_EQ(png_tls.payload, png_plain.payload);
    EXPECT_EQ(jpeg_tls.payload, jpeg_plain.payload);

    // An error reply, and the connection stays usable.
    EXPECT_EQ(
        roundtrip(secure, {{"type", "update"}, {"seq", 5}, {"scene", {{"nonsense", 1}}}})["type"],
        "error");
    EXPECT_EQ(roundtrip(secure, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
}

TEST_F(TlsProtocol, TheClosingHandshakeEndsTheConnectionOnBothSides) {
    auto& s = server(tls_config());
    auto& a = connect_tls(s);
    auto& b = connect_tls(s);
    ASSERT_EQ(roundtrip(a, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    ASSERT_EQ(roundtrip(b, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    ASSERT_TRUE(wait_for_connections(s, 2));
    a.close();  // WebSocket close, then TLS close_notify and the TCP shutdown
    EXPECT_TRUE(wait_for_connections(s, 1)) << s.server.connections() << " still open";
    EXPECT_EQ(roundtrip(b, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
}

TEST_F(TlsProtocol, APlainClientOnATlsPortFailsAndTheServerGoesOn) {
    auto& s = server(tls_config());
    client::WsClient plain;
    auto refused = plain.connect({"127.0.0.1", std::to_string(s.port), "/v1"}, 5s);
    EXPECT_FALSE(refused);
    // A client that does not trust the certificate is refused by its own check.
    client::WsClient untrusting(client::TlsOptions{"", false});
    auto untrusted = untrusting.connect({"127.0.0.1", std::to_string(s.port), "/v1", true}, 5s);
    ASSERT_FALSE(untrusted);
    EXPECT_NE(untrusted.error().find("not trusted"), std::string::npos) << untrusted.error();
    // Neither leaves anything behind, and a TLS client still gets in.
    EXPECT_TRUE(wait_for_connections(s, 0)) << s.server.connections() << " still open";
    auto& c = connect_tls(s);
    EXPECT_EQ(roundtrip(c, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
}

}  // namespace
}  // namespace tc

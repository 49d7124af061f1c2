#include "tensorcast/transport/any_stream.hpp"

#include <boost/asio/bind_executor.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/ssl.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/ssl.hpp>
#include <boost/beast/websocket/ssl.hpp>
#include <boost/beast/websocket/teardown.hpp>

namespace tc::transport {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace ssl = asio::ssl;
using error_code = AnyStream::error_code;
using executor_type = AnyStream::executor_type;

struct AnyStream::Impl {
    virtual ~Impl() = default;
    virtual beast::tcp_stream& tcp() = 0;
    virtual SSL* tls_handle() = 0;
    virtual void verify_host_name(const std::string& host) = 0;
    virtual void read(MutableBuffers buffers, executor_type ex, IoHandler handler) = 0;
    virtual void write(ConstBuffers buffers, executor_type ex, IoHandler handler) = 0;
    virtual void handshake(ssl::stream_base::handshake_type type, executor_type ex,
                           Handler handler) = 0;
    virtual void teardown(beast::role_type role, executor_type ex, Handler handler) = 0;
    virtual void teardown(beast::role_type role, error_code& ec) = 0;
};

namespace {

/// The one completion handler type the transports' operations are compiled for: the caller's
/// handler, run on the caller's executor.
auto bind_io(executor_type ex, AnyStream::IoHandler handler) {
    return asio::bind_executor(
        std::move(ex),
        [h = std::move(handler)](error_code ec, std::size_t n) mutable { h(ec, n); });
}
auto bind_done(executor_type ex, AnyStream::Handler handler) {
    return asio::bind_executor(std::move(ex),
                               [h = std::move(handler)](error_code ec) mutable { h(ec); });
}

/// Operations common to both transports; `Stream` is beast::tcp_stream or
/// beast::ssl_stream<beast::tcp_stream>.
template <class Stream>
struct StreamImpl : AnyStream::Impl {
    template <class... Args>
    explicit StreamImpl(Args&&... args) : stream(std::forward<Args>(args)...) {}

    beast::tcp_stream& tcp() override { return beast::get_lowest_layer(stream); }
    void read(AnyStream::MutableBuffers buffers, executor_type ex,
              AnyStream::IoHandler handler) override {
        stream.async_read_some(buffers, bind_io(std::move(ex), std::move(handler)));
    }
    void write(AnyStream::ConstBuffers buffers, executor_type ex,
               AnyStream::IoHandler handler) override {
        stream.async_write_some(buffers, bind_io(std::move(ex), std::move(handler)));
    }
    void teardown(beast::role_type role, executor_type ex, AnyStream::Handler handler) override {
        using beast::websocket::async_teardown;
        async_teardown(role, stream, bind_done(std::move(ex), std::move(handler)));
    }
    void teardown(beast::role_type role, error_code& ec) override {
        using beast::websocket::teardown;
        teardown(role, stream, ec);
    }

    Stream stream;
};

struct PlainImpl final : StreamImpl<beast::tcp_stream> {
    using StreamImpl::StreamImpl;
    SSL* tls_handle() override { return nullptr; }
    void verify_host_name(const std::string&) override {}
    void handshake(ssl::stream_base::handshake_type, executor_type ex,
                   AnyStream::Handler handler) override {
        asio::post(std::move(ex), [h = std::move(handler)]() mutable { h(error_code{}); });
    }
};

struct TlsImpl final : StreamImpl<beast::ssl_stream<beast::tcp_stream>> {
    using StreamImpl::StreamImpl;
    SSL* tls_handle() override { return stream.native_handle(); }
    void verify_host_name(const std::string& host) override {
        stream.set_verify_callback(ssl::host_name_verification(host));
    }
    void handshake(ssl::stream_base::handshake_type type, executor_type ex,
                   AnyStream::Handler handler) override {
        stream.async_handshake(type, bind_done(std::move(ex), std::move(handler)));
    }
};

}  // namespace

AnyStream::AnyStream(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
AnyStream::AnyStream(AnyStream&&) noexcept = default;
AnyStream& AnyStream::operator=(AnyStream&&) noexcept = default;
AnyStream::~AnyStream() = default;

AnyStream AnyStream::plain(asio::ip::tcp::socket&& socket) {
    return AnyStream(std::make_unique<PlainImpl>(std::move(socket)));
}
AnyStream AnyStream::plain(const executor_type& ex) {
    return AnyStream(std::make_unique<PlainImpl>(ex));
}
AnyStream AnyStream::tls(asio::ip::tcp::socket&& socket, ssl::context& context) {
    return AnyStream(std::make_unique<TlsImpl>(std::move(socket), context));
}
AnyStream AnyStream::tls(const executor_type& ex, ssl::context& context) {
    return AnyStream(std::make_unique<TlsImpl>(ex, context));
}

executor_type AnyStream::get_executor() noexcept {
    return impl_->tcp().get_executor();
}
beast::tcp_stream& AnyStream::tcp() noexcept {
    return impl_->tcp();
}
bool AnyStream::is_tls() const noexcept {
    return impl_->tls_handle() != nullptr;
}
SSL* AnyStream::tls_handle() noexcept {
    return impl_->tls_handle();
}
void AnyStream::verify_host_name(const std::string& host) {
    impl_->verify_host_name(host);
}

void AnyStream::start_read(MutableBuffers buffers, executor_type ex, IoHandler handler) {
    impl_->read(buffers, std::move(ex), std::move(handler));
}
void AnyStream::start_write(ConstBuffers buffers, executor_type ex, IoHandler handler) {
    impl_->write(buffers, std::move(ex), std::move(handler));
}
void AnyStream::start_handshake(ssl::stream_base::handshake_type type, executor_type ex,
                                Handler handler) {
    impl_->handshake(type, std::move(ex), std::move(handler));
}
void AnyStream::start_teardown(beast::role_type role, executor_type ex, Handler handler) {
    impl_->teardown(role, std::move(ex), std::move(handler));
}
void AnyStream::sync_teardown(beast::role_type role, error_code& ec) {
    impl_->teardown(role, ec);
}
void AnyStream::close() noexcept {
    error_code ignored;
    impl_->tcp().socket().close(ignored);
}

}  // namespace tc::transport

#pragma once
// AnyStream: the byte stream under a WebSocket, plain TCP (ws://) or TLS over TCP (wss://),
// chosen at run time, for the server's connections and the client.
//
// websocket::stream<AnyStream> is one type for both, so the WebSocket code and everything that
// calls it is compiled once instead of once per transport; and AnyStream passes each operation
// to the transport with one handler type (a std::move_only_function bound to the caller's
// executor), so Boost.Asio's TCP and TLS operations are compiled once, in any_stream.cpp, rather
// than for every handler type of Beast's WebSocket and HTTP operations in every file that uses
// them. (Before, the TLS variants made three quarters of server.cpp's object code and compile
// time.) The cost is a heap-allocated function object per read or write.
//
// It models Asio's AsyncReadStream and AsyncWriteStream and Beast's customization points for a
// WebSocket's next layer (teardown, async_teardown, beast_close_socket). A completion handler
// runs on its associated executor (for the server, the connection's strand), never inside the
// call that started the operation.

#include <openssl/ssl.h>

#include <array>
#include <cstddef>
#include <functional>
#include <memory>
#include <string>
#include <utility>

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/associated_executor.hpp>
#include <boost/asio/async_result.hpp>
#include <boost/asio/buffer.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/ssl/context.hpp>
#include <boost/asio/ssl/stream_base.hpp>
#include <boost/beast/core/role.hpp>
#include <boost/beast/core/tcp_stream.hpp>

namespace tc::transport {

class AnyStream {
  public:
    using executor_type = boost::asio::any_io_executor;
    using error_code = boost::system::error_code;
    using IoHandler = std::move_only_function<void(error_code, std::size_t)>;
    using Handler = std::move_only_function<void(error_code)>;

    /// At most this many buffers of a sequence go to one read_some or write_some (the rest wait
    /// for the next call, as a partial read or write allows).
    static constexpr std::size_t kMaxBuffers = 16;
    template <class Buffer>
    struct BufferList {
        std::array<Buffer, kMaxBuffers> items{};
        std::size_t count = 0;
        const Buffer* begin() const { return items.data(); }
        const Buffer* end() const { return items.data() + count; }
    };
    using MutableBuffers = BufferList<boost::asio::mutable_buffer>;
    using ConstBuffers = BufferList<boost::asio::const_buffer>;

    /// Plain TCP on an accepted socket, or a new socket on `ex` (to connect: tcp()).
    static AnyStream plain(boost::asio::ip::tcp::socket&& socket);
    static AnyStream plain(const executor_type& ex);
    /// TLS over TCP: the handshake (async_handshake) comes first. `context` must outlive it.
    static AnyStream tls(boost::asio::ip::tcp::socket&& socket, boost::asio::ssl::context& context);
    static AnyStream tls(const executor_type& ex, boost::asio::ssl::context& context);

    AnyStream(AnyStream&&) noexcept;
    AnyStream& operator=(AnyStream&&) noexcept;
    ~AnyStream();

    executor_type get_executor() noexcept;
    /// The TCP layer under it: connect, socket options, endpoints, timeouts, closing.
    boost::beast::tcp_stream& tcp() noexcept;
    bool is_tls() const noexcept;
    /// OpenSSL's handle of a TLS stream (SNI, the verification result); nullptr for plain TCP.
    SSL* tls_handle() noexcept;
    /// A TLS client's check of the server certificate's name (RFC 6125); nothing for plain TCP.
    void verify_host_name(const std::string& host);

    template <class MutableBufferSequence, class ReadHandler>
    auto async_read_some(const MutableBufferSequence& buffers, ReadHandler&& handler) {
        return boost::asio::async_initiate<ReadHandler, void(error_code, std::size_t)>(
            [this](auto h, const MutableBufferSequence& b) {
                executor_type ex = boost::asio::get_associated_executor(h, get_executor());
                start_read(gather<boost::asio::mutable_buffer>(b), std::move(ex),
                           IoHandler(std::move(h)));
            },
            handler, buffers);
    }

    template <class ConstBufferSequence, class WriteHandler>
    auto async_write_some(const ConstBufferSequence& buffers, WriteHandler&& handler) {
        return boost::asio::async_initiate<WriteHandler, void(error_code, std::size_t)>(
            [this](auto h, const ConstBufferSequence& b) {
                executor_type ex = boost::asio::get_associated_executor(h, get_executor());
                start_write(gather<boost::asio::const_buffer>(b), std::move(ex),
                            IoHandler(std::move(h)));
            },
            handler, buffers);
    }

    /// The TLS handshake; for plain TCP it completes at once, successfully.
    template <class HandshakeHandler>
    auto async_handshake(boost::asio::ssl::stream_base::handshake_type type,
                         HandshakeHandler&& handler) {
        return boost::asio::async_initiate<HandshakeHandler, void(error_code)>(
            [this, type](auto h) {
                executor_type ex = boost::asio::get_associated_executor(h, get_executor());
                start_handshake(type, std::move(ex), Handler(std::move(h)));
            },
            handler);
    }

    // Beast's customization points for a WebSocket's next layer (found by argument-dependent
    // lookup): the closing handshake's end (TLS close_notify, then the TCP shutdown) and the
    // socket's closing when a WebSocket timeout expires.
    friend void beast_close_socket(AnyStream& s) { s.close(); }
    friend void teardown(boost::beast::role_type role, AnyStream& s, error_code& ec) {
        s.sync_teardown(role, ec);
    }
    template <class TeardownHandler>
    friend void async_teardown(boost::beast::role_type role, AnyStream& s,
                               TeardownHandler&& handler) {
        executor_type ex = boost::asio::get_associated_executor(handler, s.get_executor());
        s.start_teardown(role, std::move(ex), Handler(std::forward<TeardownHandler>(handler)));
    }

    struct Impl;  // (any_stream.cpp)

  private:
    explicit AnyStream(std::unique_ptr<Impl> impl);

    template <class Buffer, class Sequence>
    static BufferList<Buffer> gather(const Sequence& sequence) {
        BufferList<Buffer> out;
        for (auto it = boost::asio::buffer_sequence_begin(sequence),
                  end = boost::asio::buffer_sequence_end(sequence);
             it != end && out.count < kMaxBuffers; ++it) {
            Buffer b(*it);
            if (b.size() != 0)
                out.items[out.count++] = b;
        }
        return out;
    }

    void start_read(MutableBuffers buffers, executor_type ex, IoHandler handler);
    void start_write(ConstBuffers buffers, executor_type ex, IoHandler handler);
    void start_handshake(boost::asio::ssl::stream_base::handshake_type type, executor_type ex,
                         Handler handler);
    void start_teardown(boost::beast::role_type role, executor_type ex, Handler handler);
    void sync_teardown(boost::beast::role_type role, error_code& ec);
    void close() noexcept;

    std::unique_ptr<Impl> impl_;
};

}  // namespace tc::transport

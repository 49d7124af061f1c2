#pragma once
// What the acceptor and every connection share (server.cpp, http_session.cpp, session.cpp): the
// server's counts and limits, the registry of live connections, the connections that have not
// authenticated yet, and a connection's places in those counts (Slots), which move with it
// from its HTTP session to its WebSocket session. Internal to tensorcast_net.

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/http/message.hpp>
#include <boost/beast/http/string_body.hpp>

#include "net/http_front.hpp"
#include "net/review.hpp"
#include "net/server.hpp"
#include "tensorcast/transport/any_stream.hpp"

namespace boost::asio {
class io_context;
}  // namespace boost::asio

namespace tc {

class DatasetStore;
class RenderService;

/// What the server's registry of live connections needs from one.
class Connection {
  public:
    virtual ~Connection() = default;
    /// Posted to the connection's strand.
    virtual void begin_shutdown(std::chrono::milliseconds grace) = 0;
    /// Closes a connection that has not authenticated, to make room for a new one (posted).
    virtual void evict() = 0;
};

/// The connections that have not yet authenticated (accepted, not yet a valid hello), oldest
/// first, and how many of them each address has. Admission runs on the acceptor's strand only;
/// removals come from any connection's strand.
class PendingGate {
  public:
    struct Admission {
        bool admitted = false;
        std::shared_ptr<Connection> evicted;  // the oldest pending one, to close
    };
    /// Whether a new connection from `address` may come in, and which pending one goes for it.
    Admission admit(const std::string& address, std::size_t max_total, std::size_t max_per) {
        std::lock_guard lock(mutex_);
        Admission a;
        if (auto it = per_address_.find(address); it != per_address_.end() && it->second >= max_per)
            return a;
        a.admitted = true;
        while (order_.size() >= max_total && !order_.empty()) {
            Entry oldest = std::move(order_.front());
            order_.pop_front();
            forget_address_locked(oldest.address);
            if (auto c = oldest.connection.lock()) {
                a.evicted = std::move(c);
                break;
            }
        }
        return a;
    }
    std::uint64_t add(const std::string& address, std::weak_ptr<Connection> c) {
        std::lock_guard lock(mutex_);
        const std::uint64_t id = next_id_++;
        order_.push_back({id, address, std::move(c)});
        ++per_address_[address];
        return id;
    }
    /// The connection is now run by another object (its WebSocket session, after the upgrade):
    /// an eviction goes there.
    void rebind(std::uint64_t id, std::weak_ptr<Connection> c) {
        std::lock_guard lock(mutex_);
        auto it = std::ranges::find(order_, id, &Entry::id);
        if (it != order_.end())
            it->connection = std::move(c);
    }
    /// The connection authenticated or went: it no longer counts.
    void remove(std::uint64_t id) {
        std::lock_guard lock(mutex_);
        auto it = std::ranges::find(order_, id, &Entry::id);
        if (it == order_.end())
            return;
        forget_address_locked(it->address);
        order_.erase(it);
    }
    std::size_t size() const {
        std::lock_guard lock(mutex_);
        return order_.size();
    }

  private:
    struct Entry {
        std::uint64_t id;
        std::string address;
        std::weak_ptr<Connection> connection;
    };
    void forget_address_locked(const std::string& address) {
        auto it = per_address_.find(address);
        if (it != per_address_.end() && --it->second == 0)
            per_address_.erase(it);
    }
    mutable std::mutex mutex_;
    std::deque<Entry> order_;
    std::unordered_map<std::string, std::size_t> per_address_;
    std::uint64_t next_id_ = 1;
};

/// Shared by the acceptor and every connection.
struct ServerShared {
    ServerConfig config;
    RenderService* renderer = nullptr;
    DatasetStore* store = nullptr;
    boost::asio::io_context* io = nullptr;
    ReviewRegistry reviews;
    std::shared_ptr<DetachedBudget> detached = std::make_shared<DetachedBudget>();
    std::atomic<std::size_t> connections{0};  // counted until closed (the limits, /metrics)
    std::atomic<std::size_t> alive{0};        // connection objects that exist (connections())
    std::atomic<std::size_t> upgraded{0};     // WebSocket connections (the max_connections limit)
    std::atomic<std::size_t> sessions{0};     // connections that said hello
    PendingGate pending;
    std::chrono::steady_clock::time_point started = std::chrono::steady_clock::now();
    HttpFront http;  // the answers to plain HTTP requests (set up by WsServer::start)

    std::mutex registry_mutex;
    std::vector<std::weak_ptr<Connection>> registry;
    void add(std::weak_ptr<Connection> c) {
        std::lock_guard lock(registry_mutex);
        std::erase_if(registry, [](const auto& w) { return w.expired(); });
        registry.push_back(std::move(c));
    }
    std::vector<std::shared_ptr<Connection>> live() {
        std::lock_guard lock(registry_mutex);
        std::vector<std::shared_ptr<Connection>> out;
        for (auto& w : registry) {
            if (auto s = w.lock())
                out.push_back(std::move(s));
        }
        return out;
    }
};

/// A connection's places in the server's counts: counted from admission, given back once
/// (release(): at a hard close, or when the last owner goes). Moves from the HTTP session to
/// the WebSocket session on upgrade.
class Slots {
  public:
    explicit Slots(std::shared_ptr<ServerShared> shared) : shared_(std::move(shared)) {
        ++shared_->connections;
        ++shared_->alive;
    }
    Slots(Slots&& o) noexcept
        : shared_(std::move(o.shared_)),
          pending_id_(o.pending_id_),
          upgraded_(o.upgraded_),
          authenticated_(o.authenticated_),
          released_(o.released_) {}
    Slots& operator=(Slots&&) = delete;
    ~Slots() {
        if (!shared_)
            return;  // moved from
        release();
        --shared_->alive;
    }

    /// Counted among the connections that have not authenticated (PendingGate's id).
    void set_pending(std::uint64_t id) { pending_id_ = id; }
    std::uint64_t pending_id() const { return pending_id_; }
    /// Takes a WebSocket place; false (and nothing taken) when max_connections are open.
    bool take_websocket_place() {
        if (shared_->upgraded.fetch_add(1) >= shared_->config.max_connections) {
            --shared_->upgraded;
            return false;
        }
        upgraded_ = true;
        return true;
    }
    /// A valid hello: no longer pending, counted among the sessions.
    void authenticated() {
        if (authenticated_ || released_)
            return;
        authenticated_ = true;
        shared_->pending.remove(pending_id_);
        ++shared_->sessions;
    }
    void release() {
        if (released_)
            return;
        released_ = true;
        shared_->pending.remove(pending_id_);
        --shared_->connections;
        if (upgraded_)
            --shared_->upgraded;
        if (authenticated_)
            --shared_->sessions;
    }

  private:
    std::shared_ptr<ServerShared> shared_;
    std::uint64_t pending_id_ = 0;
    bool upgraded_ = false;
    bool authenticated_ = false;
    bool released_ = false;
};

/// The WebSocket session of an upgraded connection (session.cpp): takes the stream, its
/// places and the upgrade request, answers the handshake and runs the protocol; it replaces
/// the HTTP session in the registry and the pending gate. Called on the connection's strand;
/// `slots` already holds a WebSocket place.
std::shared_ptr<Connection> start_websocket_session(
    transport::AnyStream&& stream, std::shared_ptr<ServerShared> shared, std::string peer,
    Slots slots, const boost::beast::http::request<boost::beast::http::string_body>& req);

/// A newly accepted connection, admitted: counted, registered (live and pending, from
/// `address`) and started. Its HTTP session (http_session.cpp) reads the request, answers plain
/// HTTP and hands an upgrade to start_websocket_session.
void start_http_session(boost::asio::ip::tcp::socket&& socket, std::shared_ptr<ServerShared> shared,
                        const std::string& address);

}  // namespace tc

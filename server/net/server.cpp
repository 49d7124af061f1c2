#include "net/server.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <atomic>
#include <charconv>
#include <chrono>
#include <deque>
#include <mutex>
#include <unordered_map>
#include <variant>

#include <boost/asio/dispatch.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/ssl/context.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/strand.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

#include "core/log.hpp"
#include "net/auth.hpp"
#include "net/bookmarks.hpp"
#include "net/connection.hpp"
#include "net/http_front.hpp"
#include "net/ladder.hpp"
#include "net/metrics.hpp"
#include "net/outbox.hpp"
#include "net/rate_limit.hpp"
#include "net/review.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"
#include "tensorcast/transport/any_stream.hpp"

namespace tc {

namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
namespace asio = boost::asio;
namespace ssl = asio::ssl;
using tcp = asio::ip::tcp;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

/// The seq a client message carries, if any (for the errors that answer it).
std::optional<std::uint64_t> seq_of(const protocol::ClientMessage& m) {
    return std::visit(
        [](const auto& msg) -> std::optional<std::uint64_t> {
            if constexpr (requires { msg.seq; })
                return msg.seq;
            else
                return std::nullopt;
        },
        m);
}

std::string_view message_type(const protocol::ClientMessage& m) {
    static constexpr std::string_view names[] = {
#define TC_X(name, type) #name,
        TC_CLIENT_MESSAGES(TC_X)
#undef TC_X
            "none"};
    return names[m.index()];
}

double ms_between(Clock::time_point a, Clock::time_point b) {
    return std::chrono::duration<double, std::milli>(b - a).count();
}

}  // namespace

namespace {

/// The body of GET /healthz.
std::string health_json(ServerShared& shared) {
    json j{{"status", "ok"},
           {"uptime_s", ms_between(shared.started, Clock::now()) / 1000.0},
           {"connections", shared.connections.load()},
           {"sessions", shared.sessions.load()}};
    return j.dump() + "\n";
}

void refresh_gauges(ServerShared& shared) {
    auto& m = shared.config.metrics;
    if (!m || !shared.renderer)
        return;
    m->connections.set(static_cast<double>(shared.connections.load()));
    m->sessions.set(static_cast<double>(shared.sessions.load()));
    m->gpu_bytes.set(static_cast<double>(shared.renderer->gpu_bytes()));
    const auto usage = shared.store->usage();
    m->cpu_bytes.set(static_cast<double>(usage.cpu_bytes));
    m->datasets_resident.set(static_cast<double>(usage.resident));
    m->render_queue.set(static_cast<double>(shared.renderer->queued_renders()));
    m->encode_queue.set(static_cast<double>(shared.renderer->queued_encodes()));
}

/// One client connection, ws:// or (with an ssl::context) wss://.
class Session : public Connection,
                public ReviewMember,
                public std::enable_shared_from_this<Session> {
  public:
    Session(transport::AnyStream&& stream, std::shared_ptr<ServerShared> shared, std::string peer,
            Slots slots)
        : shared_(std::move(shared)),
          config_(shared_->config),
          renderer_(*shared_->renderer),
          store_(*shared_->store),
          ws_(std::move(stream)),
          peer_(std::move(peer)),
          slots_(std::move(slots)),
          deadline_(ws_.get_executor()),
          settle_timer_(ws_.get_executor()),
          stall_timer_(ws_.get_executor()),
          bucket_(config_.rate_per_s, config_.rate_burst, Clock::now()),
          doc_(protocol::default_scene_json()) {}
    ~Session() override {
        if (review_)
            review_->leave(member_id_, /*vanished=*/true);
    }

    /// Answers the upgrade request (on the connection's strand), then reads messages.
    void accept(const http::request<http::string_body>& req) {
        // Beast's server defaults, but with pings: a peer that vanished without a close (a
        // review participant that only watches sends nothing for minutes) is found by its
        // missing pong, so its place is kept and the floor released.
        auto timeouts = websocket::stream_base::timeout::suggested(beast::role_type::server);
        timeouts.keep_alive_pings = true;
        ws_.set_option(timeouts);
        ws_.set_option(websocket::stream_base::decorator(
            [name = config_.server_name](websocket::response_type& res) {
                res.set(http::field::server, name);
            }));
        ws_.read_message_max(protocol::kMaxMessageBytes);
        // One WebSocket frame per message: no 4 KiB fragments, fewer writes.
        ws_.auto_fragment(false);
        ws_.async_accept(req,
                         beast::bind_front_handler(&Session::on_accept, this->shared_from_this()));
    }

    void begin_shutdown(std::chrono::milliseconds grace) override {
        asio::post(ws_.get_executor(),
                   [self = this->shared_from_this(), grace] { self->on_shutdown(grace); });
    }

    void evict() override {
        asio::post(ws_.get_executor(), [self = this->shared_from_this()] {
            if (self->closing_ || self->hello_)
                return;
            log_info("{}: closed before authenticating, to make room for a new connection",
                     self->peer_);
            self->hard_close();
        });
    }

    // ---- ReviewMember: called with the review's lock held; only posts ------------------------

    void review_send(std::shared_ptr<const std::string> text, std::uint64_t replaces) override {
        asio::post(ws_.get_executor(),
                   [self = this->shared_from_this(), text = std::move(text), replaces] {
                       self->send(Kind::control,
                                  std::make_shared<const std::vector<std::uint8_t>>(text->begin(),
                                                                                    text->end()),
                                  replaces);
                   });
    }
    void review_frame(SharedFrame frame) override {
        asio::post(ws_.get_executor(), [self = this->shared_from_this(), frame = std::move(frame)] {
            self->on_shared_frame(frame);
        });
    }
    void review_scene(RenderService::Snapshot state, std::shared_ptr<const json> doc) override {
        asio::post(ws_.get_executor(), [self = this->shared_from_this(), state = std::move(state),
                                        doc = std::move(doc)]() mutable {
            self->on_review_scene(std::move(state), std::move(doc));
        });
    }

  private:
    using Kind = Outbox::Kind;

    void on_accept(beast::error_code ec) {
        if (ec) {
            log_debug("{}: WebSocket handshake: {}", peer_, ec.message());
            return;
        }
        log_info("{}: connected{}", peer_, ws_.next_layer().is_tls() ? " (TLS)" : "");
        last_rx_ = Clock::now();
        arm_deadline(config_.hello_timeout);
        do_read();
    }

    // ---- timeouts --------------------------------------------------------------------------

    void arm_deadline(std::chrono::milliseconds after) {
        deadline_.expires_after(after);
        deadline_.async_wait(
            beast::bind_front_handler(&Session::on_deadline, this->shared_from_this()));
    }

    void on_deadline(beast::error_code ec) {
        if (ec || closing_)
            return;
        const auto now = Clock::now();
        if (!hello_) {
            fatal(
                {protocol::ErrorCode::timeout,
                 fmt::format("no hello within {} ms of connecting", config_.hello_timeout.count()),
                 std::nullopt,
                 {}});
            return;
        }
        const auto idle = now - last_rx_;
        // A review participant may watch in silence; its liveness is the WebSocket pings'.
        if (idle >= config_.idle_timeout && !review_) {
            fatal({protocol::ErrorCode::timeout,
                   fmt::format("no message for {} s; the connection was idle too long",
                               config_.idle_timeout.count() / 1000),
                   std::nullopt,
                   {}});
            return;
        }
        if (idle >= config_.idle_timeout) {
            arm_deadline(config_.idle_timeout);  // in a review session: checked again later
            return;
        }
        arm_deadline(
            std::chrono::duration_cast<std::chrono::milliseconds>(config_.idle_timeout - idle) +
            std::chrono::milliseconds(1));
    }

    // ---- reading ---------------------------------------------------------------------------

    void do_read() {
        ws_.async_read(buffer_,
                       beast::bind_front_handler(&Session::on_read, this->shared_from_this()));
    }

    void on_read(beast::error_code ec, std::size_t) {
        if (ec) {
            if (ec == websocket::error::message_too_big) {
                log_warn("{}: message over {} bytes, connection closed (1009)", peer_,
                         protocol::kMaxMessageBytes);
            } else if (ec != websocket::error::closed) {
                log_debug("{}: read: {}", peer_, ec.message());
            }
            log_info("{}: disconnected", peer_);
            closing_ = true;
            deadline_.cancel();
            settle_timer_.cancel();
            stall_timer_.cancel();
            vanish_from_review();
            return;
        }
        const bool text = ws_.got_text();
        std::string message = beast::buffers_to_string(buffer_.data());
        buffer_.consume(buffer_.size());
        const auto now = Clock::now();
        last_rx_ = now;
        if (!closing_ && !closing_after_flush_) {
            if (admit(now)) {
                if (!text) {
                    send_error({protocol::ErrorCode::bad_message,
                                "binary messages are not accepted from clients; send JSON text",
                                std::nullopt,
                                {}});
                } else {
                    try {
                        handle(std::move(message));
                    } catch (const std::exception& e) {
                        log_error("{}: while handling a message: {}", peer_, e.what());
                        send_error({protocol::ErrorCode::internal, e.what(), std::nullopt, {}});
                    }
                }
            }
        }
        // Once closing after a flush, no new read: the close (async_close) reads the peer's
        // reply itself. A read left waiting beside it deadlocks in Boost 1.74's Beast when the
        // peer's next frame is a protocol error (invalid UTF-8 after a fatal hello, finding 4
        // of docs/fuzzing.md): the read suspends to send its own close frame while the close
        // suspends to read, and neither is resumed, not even when the socket is closed.
        if (!closing_ && !closing_after_flush_)
            do_read();
    }

    /// The rate limit: a message over it is dropped with `rate_limited` (at most 4 such
    /// replies a second); a connection over it for `flood_after` is closed.
    bool admit(Clock::time_point now) {
        if (bucket_.try_take(now))
            return true;
        if (config_.metrics)
            config_.metrics->rate_limited_total.inc();
        // An episode of dropping lasts while drops come less than a second apart.
        if (!over_since_ || now - last_drop_ > std::chrono::seconds(1))
            over_since_ = now;
        last_drop_ = now;
        if (now - *over_since_ >= config_.flood_after) {
            fatal({protocol::ErrorCode::flood,
                   fmt::format("over the rate limit ({} messages/s, burst {}) for {} s",
                               config_.rate_per_s, config_.rate_burst,
                               config_.flood_after.count() / 1000.0),
                   std::nullopt,
                   {}});
            return false;
        }
        if (now - last_rate_error_ >= std::chrono::milliseconds(250)) {
            last_rate_error_ = now;
            send_error({protocol::ErrorCode::rate_limited,
                        fmt::format("over the rate limit of {} messages/s (burst {}): messages "
                                    "are dropped until the rate falls",
                                    config_.rate_per_s, config_.rate_burst),
                        std::nullopt,
                        {}});
        }
        return false;
    }

    void handle(std::string text) {
        // While a load is in flight, later messages wait for it, so replies keep the order of
        // the requests (a render after a load renders the new dataset, a second load wins).
        // Acknowledgements never wait: they only release frames.
        if (load_pending_) {
            auto parsed = protocol::parse_client_message(text);
            if (parsed && std::holds_alternative<protocol::Ack>(*parsed)) {
                on_message(std::get<protocol::Ack>(*parsed));
                return;
            }
            if (held_.size() >= kMaxHeldMessages) {
                send_error({protocol::ErrorCode::busy,
                            fmt::format("a load is in progress and {} messages already wait for it",
                                        held_.size()),
                            parsed ? seq_of(*parsed) : std::nullopt,
                            {}});
                return;
            }
            held_.push_back(std::move(text));
            return;
        }
        dispatch(text);
    }

    void load_finished() {
        load_pending_ = false;
        while (!load_pending_ && !held_.empty() && !closing_ && !closing_after_flush_) {
            const std::string text = std::move(held_.front());
            held_.pop_front();
            try {
                dispatch(text);
            } catch (const std::exception& e) {
                log_error("{}: while handling a message: {}", peer_, e.what());
                send_error({protocol::ErrorCode::internal, e.what(), std::nullopt, {}});
            }
        }
    }

    void dispatch(const std::string& text) {
        auto parsed = protocol::parse_client_message(text);
        if (!parsed) {
            send_error(parsed.error());
            return;
        }
        if (config_.metrics)
            config_.metrics->messages_in_total.with(std::string(message_type(*parsed))).inc();
        std::visit([this](auto& m) { on_message(m); }, *parsed);
    }

    void on_message(std::monostate&) {}

    // ---- hello: version, token, capabilities -------------------------------------------------

    void on_message(protocol::Hello& h) {
        if (h.protocol != protocol::kProtocolVersion) {
            send_error({protocol::ErrorCode::protocol_mismatch,
                        fmt::format("this server speaks protocol {}, the client asked for {}",
                                    protocol::kProtocolVersion, h.protocol),
                        std::nullopt, "protocol"});
            return;
        }
        if (!hello_) {
            if (config_.tokens) {
                std::optional<Identity> who;
                if (h.token)
                    who = config_.tokens->authenticate(*h.token);
                if (!who) {
                    log_warn("{}: hello with {} token; closing (4001)", peer_,
                             h.token ? "an unknown" : "no");
                    fatal({protocol::ErrorCode::unauthorized,
                           h.token ? "the token is not valid"
                                   : "this server needs a token: send hello.token",
                           std::nullopt, "token"});
                    return;
                }
                user_ = who->name;
                role_ = who->role;
            } else {
                user_ = "anonymous";
                role_ = Role::admin;  // an open server (loopback only)
            }
            client_ = h.client;
            hello_ = true;
            slots_.authenticated();
            arm_deadline(config_.idle_timeout);
        }
        if (h.accept) {
            accept_png_ = std::ranges::find(*h.accept, protocol::Encoding::png) != h.accept->end();
            accept_jpeg_ =
                std::ranges::find(*h.accept, protocol::Encoding::jpeg) != h.accept->end();
        }
        protocol::Welcome w;
        w.server = config_.server_name;
        w.renderer = renderer_.info().renderer;
        w.gl_version = renderer_.info().gl_version;
        w.datasets = store_.list();
        w.user = user_;
        w.role = std::string(to_string(role_));
        auto& c = w.capabilities;
        if (accept_jpeg_)
            c.encodings.push_back(protocol::Encoding::jpeg);
        if (accept_png_)
            c.encodings.push_back(protocol::Encoding::png);
        c.features = {"merge_patch", "render", "stream", "ack", "ladder", "progress", "sessions"};
        if (config_.bookmarks)
            c.features.push_back("bookmarks");
        if (accept_png_)
            c.features.push_back("lossless");
        if (ws_.next_layer().is_tls())
            c.features.push_back("tls");
        c.max_message_bytes = protocol::kMaxMessageBytes;
        c.max_frames_in_flight = static_cast<int>(config_.max_frames_in_flight);
        c.max_renders_in_flight = static_cast<int>(config_.max_renders_in_flight);
        c.rate_per_s = config_.rate_per_s;
        c.rate_burst = config_.rate_burst;
        c.idle_timeout_s = static_cast<double>(config_.idle_timeout.count()) / 1000.0;
        c.settle_ms = static_cast<int>(config_.settle.count());
        c.interactive_preset = std::string(protocol::to_string(config_.interactive_preset));
        c.interactive_jpeg_quality = config_.interactive_jpeg_quality;
        c.interactive_subsampled = config_.interactive_subsampled;
        c.full_jpeg_quality = config_.full_jpeg_quality;
        send_json(protocol::to_json(w));
        log_info("{}: hello from \"{}\" as {} ({})", peer_, h.client, user_, to_string(role_));
    }

    // ---- the cost of a frame (ServerConfig::max_frame_samples_*) --------------------------------

    double max_frame_samples() const {
        switch (role_) {
            case Role::viewer:
                return config_.max_frame_samples_viewer;
            case Role::presenter:
                return config_.max_frame_samples_presenter;
            case Role::admin:
                break;
        }
        return config_.max_frame_samples_admin;
    }

    /// Whether a frame of `scene` on `dataset` (at `preset`'s quality, else the scene's own) is
    /// within what this connection's role may ask for; else the error to send.
    std::optional<protocol::ProtocolError> cost_error(const Dataset& dataset,
                                                      const protocol::Scene& scene,
                                                      std::optional<protocol::Preset> preset,
                                                      std::optional<std::uint64_t> seq,
                                                      std::string_view what) const {
        const double limit = max_frame_samples();
        if (limit <= 0.0)
            return std::nullopt;
        const double cost = RenderService::frame_samples(dataset, scene, preset);
        if (cost <= limit)
            return std::nullopt;
        return protocol::ProtocolError{
            protocol::ErrorCode::too_costly,
            fmt::format("{} would cost {:.3g} ray samples ({}x{} pixels at {} samples per voxel "
                        "on \"{}\"); a {} may ask for at most {:.3g} (--max-frame-gsamples-{}): "
                        "lower the viewport, quality.samples_per_voxel or the preset",
                        what, cost, scene.viewport.width, scene.viewport.height,
                        preset ? protocol::preset_quality(*preset).samples_per_voxel
                               : scene.quality.samples_per_voxel,
                        dataset.id, to_string(role_), limit, to_string(role_)),
            seq,
            {}};
    }

    bool require_hello(std::optional<std::uint64_t> seq) {
        if (hello_)
            return true;
        send_error({protocol::ErrorCode::hello_required,
                    "send {\"type\":\"hello\",\"protocol\":1} first",
                    seq,
                    {}});
        return false;
    }

    // ---- load --------------------------------------------------------------------------------

    void on_message(protocol::Load& l) {
        if (!require_hello(l.seq) || !not_in_review(l.seq, "load"))
            return;
        if (shutting_down_) {
            send_error(
                {protocol::ErrorCode::shutting_down, "the server is shutting down", l.seq, {}});
            return;
        }
        if (!store_.contains(l.dataset)) {
            send_error({protocol::ErrorCode::unknown_dataset,
                        fmt::format("no dataset \"{}\"", l.dataset), l.seq, "dataset"});
            return;
        }
        RenderService::LoadProgress progress;
        if (l.progress) {
            progress = [weak = this->weak_from_this(), seq = l.seq, id = l.dataset](
                           std::string_view stage, double fraction) {
                auto self = weak.lock();
                if (!self)
                    return;
                protocol::Progress p{id, std::string(stage), fraction, seq};
                asio::post(self->ws_.get_executor(),
                           [self, p = std::move(p)] { self->send_json(protocol::to_json(p)); });
            };
        }
        load_pending_ = true;
        renderer_.load(l.dataset, std::move(progress),
                       [weak = this->weak_from_this(), seq = l.seq, id = l.dataset](auto result) {
                           auto self = weak.lock();
                           if (!self)
                               return;  // the connection is gone
                           asio::post(self->ws_.get_executor(),
                                      [self, seq, id, result = std::move(result)]() mutable {
                                          self->on_loaded(std::move(result), seq, id);
                                      });
                       });
    }

    void on_loaded(std::expected<RenderService::LoadResult, protocol::ProtocolError> result,
                   std::optional<std::uint64_t> seq, const std::string& id) {
        if (config_.metrics)
            config_.metrics->loads_total.with(result ? "ok" : "failed").inc();
        if (!result) {
            result.error().seq = seq;
            send_error(result.error());
        } else {
            dataset_ = result->dataset;
            protocol::Loaded info = dataset_->describe();
            info.gpu_bytes = result->gpu_bytes;
            info.seq = seq;
            send_json(protocol::to_json(info));
            log_audit("dataset_open", {{"who", user_},
                                       {"role", std::string(to_string(role_))},
                                       {"peer", peer_},
                                       {"client", client_},
                                       {"dataset", id}});
            changed(std::nullopt);
        }
        load_finished();
    }

    // ---- update --------------------------------------------------------------------------------

    void on_message(protocol::Update& u) {
        if (!require_hello(u.seq))
            return;
        if (review_ && following_) {
            const auto shared = review_->snapshot();
            if (shared.dataset && max_frame_samples() > 0.0) {
                auto patched =
                    protocol::apply_scene_patch(protocol::scene_to_json(shared.scene), u.scene);
                if (patched) {
                    if (auto e = cost_error(*shared.dataset, patched->scene, std::nullopt, u.seq,
                                            "the session's view")) {
                        send_error(*e);
                        return;
                    }
                }  // a bad patch gets its error from the session
            }
            if (auto r = review_->update(member_id_, u); !r)
                send_error(r.error());
            return;
        }
        if (review_) {
            detached_update(u);
            return;
        }
        if (u.seq <= state_seq_) {
            send_error({protocol::ErrorCode::stale_seq,
                        fmt::format("update seq {} is not greater than the last applied seq {}",
                                    u.seq, state_seq_),
                        u.seq, "seq"});
            return;
        }
        auto patched = protocol::apply_scene_patch(doc_, u.scene);
        if (!patched) {
            send_error({protocol::ErrorCode::bad_field,
                        fmt::format("scene.{}: {}", patched.error().field, patched.error().message),
                        u.seq, "scene." + patched.error().field});
            return;
        }
        if (dataset_) {
            if (auto e = cost_error(*dataset_, patched->scene, std::nullopt, u.seq, "this view")) {
                send_error(*e);
                return;
            }
        }
        doc_ = std::move(patched->doc);
        scene_ = patched->scene;
        state_seq_ = u.seq;
        changed(Clock::now());
    }

    /// What the connection shows has changed (`motion`: by an update, at that time).
    void changed(std::optional<Clock::time_point> motion) {
        const auto now = Clock::now();
        arrival_ = now;
        ladder_.changed(motion);
        if (dataset_)
            latest_->set(snapshot(), motion);
        pump();
    }

    RenderService::Snapshot snapshot() const {
        return {dataset_, scene_, state_seq_, arrival_, ladder_.version()};
    }

    // ---- render on demand ----------------------------------------------------------------------

    RenderService::FrameSpec level_spec(protocol::Level level) const {
        RenderService::FrameSpec spec;
        spec.level = level;
        if (level == protocol::Level::interactive)
            spec.preset = config_.interactive_preset;
        if (level == protocol::Level::lossless || !accept_jpeg_) {
            spec.encode.encoding = protocol::Encoding::png;
        } else {
            spec.encode.encoding = protocol::Encoding::jpeg;
            const bool moving = level == protocol::Level::interactive;
            spec.encode.jpeg_quality =
                moving ? config_.interactive_jpeg_quality : config_.full_jpeg_quality;
            spec.encode.subsampling =
                moving && config_.interactive_subsampled ? Subsampling::s420 : Subsampling::s444;
        }
        return spec;
    }

    void on_message(protocol::Render& r) {
        if (!require_hello(r.seq))
            return;
        if (shutting_down_) {
            send_error(
                {protocol::ErrorCode::shutting_down, "the server is shutting down", r.seq, {}});
            return;
        }
        if (!dataset_) {
            send_error({protocol::ErrorCode::no_dataset,
                        "load a dataset (and wait for \"loaded\") before render",
                        r.seq,
                        {}});
            return;
        }
        // Without a level: the scene's own quality, labelled by the encoding (PNG unless asked).
        const protocol::Level level =
            r.level.value_or(r.encoding == protocol::Encoding::jpeg ? protocol::Level::full
                                                                    : protocol::Level::lossless);
        RenderService::FrameSpec spec = level_spec(level);
        if (!r.level)
            spec.encode.jpeg_quality = 90;
        if (r.encoding && *r.encoding != spec.encode.encoding) {
            spec.encode.encoding = *r.encoding;
            spec.encode.subsampling = Subsampling::s444;
            if (*r.encoding == protocol::Encoding::jpeg && spec.level == protocol::Level::lossless)
                spec.level = protocol::Level::full;  // a JPEG is never labelled lossless
        }
        if (r.quality)
            spec.encode.jpeg_quality = *r.quality;
        const bool png = spec.encode.encoding == protocol::Encoding::png;
        if ((png && !accept_png_) || (!png && !accept_jpeg_)) {
            send_error({protocol::ErrorCode::bad_field,
                        fmt::format("this connection's hello.accept does not include {}",
                                    protocol::to_string(spec.encode.encoding)),
                        r.seq, r.encoding ? "encoding" : "level"});
            return;
        }
        if (renders_in_flight_ >= config_.max_renders_in_flight) {
            send_error(
                {protocol::ErrorCode::busy,
                 fmt::format("{} renders already in flight on this connection", renders_in_flight_),
                 r.seq,
                 {}});
            return;
        }
        RenderService::Snapshot state = review_ && following_ ? review_->snapshot() : snapshot();
        if (state.dataset) {
            if (auto e =
                    cost_error(*state.dataset, state.scene, spec.preset, r.seq, "this frame")) {
                send_error(*e);
                return;
            }
        }
        ++renders_in_flight_;
        spec.request_seq = r.seq.value_or(0);
        RenderService::FrameRequest req;
        req.state = std::move(state);
        req.state.arrival = Clock::now();  // the render request is the input it answers
        req.spec = spec;
        req.owner = this->weak_from_this();
        renderer_.render(std::move(req), [weak = this->weak_from_this(), seq = r.seq](auto result) {
            auto self = weak.lock();
            if (!self)
                return;  // the connection is gone
            asio::post(self->ws_.get_executor(), [self, seq, result = std::move(result)]() mutable {
                if (!result) {
                    --self->renders_in_flight_;
                    result.error().seq = seq;
                    self->send_error(result.error());
                    self->maybe_finish_shutdown();
                    return;
                }
                self->count_frame(*result, "on_demand");
                // Still in flight until written: a client that does not read cannot make the
                // server hold more than max_renders_in_flight frames for it.
                self->send_frame(std::move(result->message), Kind::reply_frame);
            });
        });
    }

    // ---- the stream: quality ladder and flow control --------------------------------------------

    void on_message(protocol::Stream& st) {
        if (!require_hello(st.seq))
            return;
        if (review_) {
            send_error({protocol::ErrorCode::in_session,
                        "in a review session frames come from the session (following) or from "
                        "your own view (detached): use view, not stream",
                        st.seq,
                        {}});
            return;
        }
        if (st.lossless && !accept_png_) {
            send_error({protocol::ErrorCode::bad_field, "stream.lossless needs png in hello.accept",
                        st.seq, "lossless"});
            return;
        }
        stream_on_ = st.enabled;
        lossless_ = st.lossless;
        if (!stream_on_) {
            settle_timer_.cancel();
            return;
        }
        changed(std::nullopt);  // a stream starts with a frame of the current state
    }

    void on_message(protocol::Ack& a) {
        if (!require_hello(std::nullopt))
            return;
        if (a.frame > frames_sent_) {
            send_error({protocol::ErrorCode::bad_field,
                        fmt::format("ack.frame {} has not been sent (the last frame sent is {})",
                                    a.frame, frames_sent_),
                        std::nullopt, "frame"});
            return;
        }
        while (!unacked_.empty() && unacked_.front() <= a.frame)
            unacked_.pop_front();
        if (unacked_.empty())
            stall_timer_.cancel();
        arm_stall();
        pump();
    }

    std::size_t stream_in_flight() const {
        // The frame being written is already in unacked_ (it was numbered when its write began).
        return (stream_job_ ? 1 : 0) + outbox_.unsent_stream_frames() + unacked_.size();
    }

    /// Starts the next stream frame when one is due and the flow control allows it.
    void pump() {
        if (review_ && following_) {
            pump_shared();
            return;
        }
        if (!stream_on_ || !dataset_ || closing_ || closing_after_flush_ || shutting_down_ ||
            stream_job_)
            return;
        if (stream_in_flight() >= config_.max_frames_in_flight)
            return;  // an ack will call again
        const bool lossless_wanted =
            lossless_ && shown_image_ && shown_header_.encoding != protocol::Encoding::png;
        switch (ladder_.next(Clock::now(), lossless_wanted)) {
            case Ladder::Step::idle:
                return;
            case Ladder::Step::render:
                // The view may have become too costly without an update (a larger dataset
                // loaded).
                if (auto e =
                        cost_error(*dataset_, scene_, std::nullopt, std::nullopt, "this view")) {
                    ladder_.failed();
                    send_error(*e);
                    return;
                }
                start_stream_frame();
                return;
            case Ladder::Step::wait:
                settle_timer_.expires_at(ladder_.settle_deadline());
                settle_timer_.async_wait([self = this->shared_from_this()](beast::error_code ec) {
                    if (!ec)
                        self->pump();
                });
                return;
            case Ladder::Step::lossless: {
                // The still scene's pixels again, lossless: an encode, no render.
                stream_job_ = true;
                ladder_.lossless_started();
                auto spec = level_spec(protocol::Level::lossless);
                spec.streamed = true;
                renderer_.encode(shown_image_, shown_header_, spec, arrival_,
                                 ladder_.shown_version(), this->weak_from_this(),
                                 stream_done_callback());
                shown_image_.reset();
                return;
            }
        }
    }

    void start_stream_frame() {
        stream_job_ = true;
        RenderService::StreamLevels levels;
        levels.interactive = level_spec(protocol::Level::interactive);
        levels.full = level_spec(protocol::Level::full);
        levels.interactive.streamed = levels.full.streamed = true;
        levels.settle = config_.settle;
        renderer_.render_stream(latest_, std::move(levels), this->weak_from_this(),
                                stream_done_callback());
    }

    RenderService::FrameDone stream_done_callback() {
        return [weak = this->weak_from_this()](auto result) {
            auto self = weak.lock();
            if (!self)
                return;
            asio::post(self->ws_.get_executor(), [self, result = std::move(result)]() mutable {
                self->on_stream_frame(std::move(result));
            });
        };
    }

    void on_stream_frame(std::expected<RenderService::FrameResult, protocol::ProtocolError> r) {
        stream_job_ = false;
        if (!r) {
            // Do not retry the same state in a loop: the next change tries again.
            ladder_.failed();
            send_error(r.error());
            maybe_finish_shutdown();
            return;
        }
        if (!ladder_.arrived(r->version, r->header.level)) {
            pump();  // stale: the scene changed while it was encoded
            maybe_finish_shutdown();
            return;
        }
        if (r->header.level == protocol::Level::full) {
            shown_image_ = std::move(r->image);
            shown_header_ = r->header;
        }
        count_frame(*r, std::string(protocol::to_string(r->header.level)));
        send_frame(std::move(r->message), Kind::stream_frame);  // also while shutting down
        pump();
        maybe_finish_shutdown();
    }

    void count_frame(const RenderService::FrameResult& r, const std::string& level) {
        auto& m = config_.metrics;
        if (!m)
            return;
        m->frames_total.with(level).inc();
        if (r.header.render_ms > 0.0f) {  // not the lossless re-encode of a frame
            m->render_seconds.observe(r.header.render_ms / 1000.0);
            m->readback_seconds.observe(r.header.readback_ms / 1000.0);
        }
        m->encode_seconds.observe(r.header.encode_ms / 1000.0);
        m->queue_seconds.observe(r.queue_ms / 1000.0);
        m->server_seconds.observe(r.header.server_ms / 1000.0);
    }

    // ---- review sessions ---------------------------------------------------------------------

    bool in_review(std::optional<std::uint64_t> seq) {
        if (!require_hello(seq))
            return false;
        if (review_)
            return true;
        send_error({protocol::ErrorCode::not_in_session,
                    "join a review session first (session_join, or session_create)",
                    seq,
                    {}});
        return false;
    }

    bool not_in_review(std::optional<std::uint64_t> seq, std::string_view what) {
        if (!review_)
            return true;
        send_error({protocol::ErrorCode::in_session,
                    fmt::format("{} is not allowed in review session {}; send session_leave first",
                                what, review_->id()),
                    seq,
                    {}});
        return false;
    }

    bool can_review(std::optional<std::uint64_t> seq) {
        if (!accept_jpeg_) {
            send_error({protocol::ErrorCode::bad_field,
                        "review sessions stream JPEG frames: add \"jpeg\" to hello.accept", seq,
                        "accept"});
            return false;
        }
        if (shutting_down_) {
            send_error(
                {protocol::ErrorCode::shutting_down, "the server is shutting down", seq, {}});
            return false;
        }
        return true;
    }

    ReviewSettings review_settings() const {
        ReviewSettings s;
        s.max_participants = config_.max_participants;
        s.rejoin_grace = config_.rejoin_grace;
        s.levels.interactive = level_spec(protocol::Level::interactive);
        s.levels.full = level_spec(protocol::Level::full);
        s.levels.settle = config_.settle;
        s.low_jpeg_quality = config_.low_tier_jpeg_quality;
        s.small_jpeg_quality = config_.small_tier_jpeg_quality;
        return s;
    }

    void on_message(protocol::SessionCreate& m) {
        if (!require_hello(m.seq) || !not_in_review(m.seq, "session_create") || !can_review(m.seq))
            return;
        if (!role_allows(role_, Role::presenter)) {
            send_error({protocol::ErrorCode::forbidden,
                        fmt::format("creating a review session needs a presenter token; {} is a {}",
                                    user_, to_string(role_)),
                        m.seq,
                        {}});
            return;
        }
        if (shared_->reviews.size() >= config_.max_sessions) {
            send_error({protocol::ErrorCode::limit_reached,
                        fmt::format("{} review sessions are open, the server's limit",
                                    shared_->reviews.size()),
                        m.seq,
                        {}});
            return;
        }
        if (m.from_bookmark) {
            if (!config_.bookmarks) {
                send_error({protocol::ErrorCode::storage_failed,
                            "this server keeps no bookmarks (no database)", m.seq,
                            "from_bookmark"});
                return;
            }
            load_pending_ = true;
            config_.bookmarks->get(*m.from_bookmark, [weak = this->weak_from_this(), m](auto r) {
                auto self = weak.lock();
                if (!self)
                    return;
                asio::post(self->ws_.get_executor(), [self, m, r = std::move(r)]() mutable {
                    if (!r || !*r) {
                        self->send_error({r ? protocol::ErrorCode::unknown_bookmark
                                            : protocol::ErrorCode::storage_failed,
                                          r ? fmt::format("no bookmark {}", *m.from_bookmark)
                                            : "reading the bookmark failed: " + r.error(),
                                          m.seq, "from_bookmark"});
                        self->load_finished();
                        return;
                    }
                    json doc = json::parse((*r)->scene_json, nullptr, false);
                    if (!m.dataset.empty() && m.dataset != (*r)->dataset) {
                        self->send_error(
                            {protocol::ErrorCode::bad_field,
                             fmt::format("bookmark {} shows dataset \"{}\", not \"{}\"",
                                         *m.from_bookmark, (*r)->dataset, m.dataset),
                             m.seq, "dataset"});
                        self->load_finished();
                        return;
                    }
                    if (m.name.empty())
                        m.name = (*r)->name;
                    self->create_review(m, (*r)->dataset, std::move(doc));
                });
            });
            return;
        }
        if (!store_.contains(m.dataset)) {
            send_error({protocol::ErrorCode::unknown_dataset,
                        fmt::format("no dataset \"{}\"", m.dataset), m.seq, "dataset"});
            return;
        }
        // It starts from the creator's own view of the dataset, when it has one.
        json doc = dataset_ && dataset_->id == m.dataset ? doc_ : protocol::default_scene_json();
        load_pending_ = true;
        create_review(m, m.dataset, std::move(doc));
    }

    /// Loads the dataset (load_pending_ is set), then opens the review and joins it.
    void create_review(const protocol::SessionCreate& m, const std::string& dataset, json doc) {
        auto scene =
            doc.is_discarded() ? std::nullopt : std::optional(protocol::scene_from_json(doc));
        if (!scene || !*scene) {
            send_error({protocol::ErrorCode::storage_failed,
                        "the bookmark holds a scene this server cannot read", m.seq,
                        "from_bookmark"});
            load_finished();
            return;
        }
        renderer_.load(dataset, {},
                       [weak = this->weak_from_this(), m, doc = std::move(doc),
                        sc = std::move(**scene)](auto result) mutable {
                           auto self = weak.lock();
                           if (!self)
                               return;
                           asio::post(self->ws_.get_executor(),
                                      [self, m, doc = std::move(doc), sc = std::move(sc),
                                       result = std::move(result)]() mutable {
                                          self->on_review_loaded(m, std::move(doc), std::move(sc),
                                                                 std::move(result));
                                      });
                       });
    }

    void on_review_loaded(
        const protocol::SessionCreate& m, json doc, protocol::Scene scene,
        std::expected<RenderService::LoadResult, protocol::ProtocolError> result) {
        if (!result) {
            result.error().seq = m.seq;
            send_error(result.error());
            load_finished();
            return;
        }
        if (closing_ || closing_after_flush_ || shutting_down_) {
            load_finished();
            return;
        }
        Review::Origin origin;
        origin.id = shared_->reviews.new_id();
        origin.name =
            m.name.empty() ? fmt::format("{}'s review of {}", user_, result->dataset->id) : m.name;
        origin.dataset = result->dataset;
        origin.doc = std::move(doc);
        origin.scene = std::move(scene);
        origin.created_by = user_;
        origin.from_bookmark = m.from_bookmark;
        Review::Deps deps;
        deps.renderer = &renderer_;
        deps.bookmarks = config_.bookmarks.get();
        deps.executor = asio::make_strand(*shared_->io);
        deps.detached = shared_->detached;
        deps.on_closed = [weak = std::weak_ptr<ServerShared>(shared_)](const std::string& id) {
            if (auto shared = weak.lock())
                shared->reviews.remove(id);
        };
        auto review = Review::create(std::move(origin), review_settings(), std::move(deps));
        shared_->reviews.add(review);
        log_audit("session_create", {{"who", user_},
                                     {"role", std::string(to_string(role_))},
                                     {"peer", peer_},
                                     {"session", review->id()},
                                     {"dataset", review->dataset_id()}});
        join_review(review, m.tier, /*creator=*/true, m.seq);
        load_finished();
    }

    void join_review(const std::shared_ptr<Review>& review, protocol::Tier tier, bool creator,
                     std::optional<std::uint64_t> seq) {
        // Set before joining: the join sends the newest frame, which must find us following.
        review_ = review;
        following_ = true;
        stream_on_ = false;
        settle_timer_.cancel();
        latest_->set({}, std::nullopt);  // its own stream's state (and dataset) is not used now
        shown_image_.reset();
        pending_shared_.reset();
        shared_version_sent_ = 0;
        shared_level_sent_ = protocol::Level::full;
        auto joined =
            review->join(std::static_pointer_cast<ReviewMember>(this->shared_from_this()),
                         {user_, role_, client_, config_.tokens != nullptr}, tier, creator, seq);
        if (!joined) {
            review_.reset();
            following_ = false;
            send_error(joined.error());
            return;
        }
        member_id_ = joined->id;
        dataset_ = review->snapshot().dataset;
        log_audit("session_join", {{"who", user_},
                                   {"role", std::string(to_string(role_))},
                                   {"peer", peer_},
                                   {"session", review->id()},
                                   {"participant", std::to_string(member_id_)}});
    }

    void on_message(protocol::SessionJoin& m) {
        if (!require_hello(m.seq) || !not_in_review(m.seq, "session_join") || !can_review(m.seq))
            return;
        auto review = shared_->reviews.find(m.id);
        if (!review) {
            send_error({protocol::ErrorCode::unknown_session,
                        fmt::format("no review session \"{}\" (it may have closed)", m.id), m.seq,
                        "id"});
            return;
        }
        join_review(review, m.tier, /*creator=*/false, m.seq);
    }

    /// Back to a connection of its own (no dataset, the default scene).
    void exit_review() {
        review_.reset();
        member_id_ = 0;
        following_ = false;
        pending_shared_.reset();
        review_doc_.reset();
        review_state_ = {};
        own_camera_ = nullptr;
        stream_on_ = false;
        settle_timer_.cancel();
        dataset_.reset();
        latest_->set({}, std::nullopt);
        shown_image_.reset();
        doc_ = protocol::default_scene_json();
        scene_ = protocol::Scene{};
    }

    void vanish_from_review() {
        if (!review_)
            return;
        review_->leave(member_id_, /*vanished=*/true);
        review_.reset();
    }

    void on_message(protocol::SessionLeave& m) {
        if (!in_review(m.seq))
            return;
        const std::string id = review_->id();
        review_->leave(member_id_, /*vanished=*/false);
        exit_review();
        json j{{"type", "session_left"}, {"session", id}};
        if (m.seq)
            j["seq"] = *m.seq;
        send_json(j);
    }

    /// A message that only the review session handles: in one, it goes there, and its refusal
    /// comes back as the error reply.
    template <auto Handler, class M>
    void forward_to_review(const M& m) {
        if (!in_review(m.seq))
            return;
        if (auto r = (review_.get()->*Handler)(member_id_, m); !r)
            send_error(r.error());
    }
    void on_message(protocol::FloorRequest& m) { forward_to_review<&Review::floor>(m); }
    void on_message(protocol::Annotate& m) { forward_to_review<&Review::annotate>(m); }
    void on_message(protocol::AnnotationRemove& m) {
        forward_to_review<&Review::remove_annotation>(m);
    }
    void on_message(protocol::BookmarkSave& m) { forward_to_review<&Review::save_bookmark>(m); }
    void on_message(protocol::BookmarkRestore& m) {
        forward_to_review<&Review::restore_bookmark>(m);
    }

    void on_message(protocol::View& m) {
        if (!in_review(m.seq))
            return;
        const bool was_following = following_;
        if (auto r = review_->view(member_id_, m); !r) {
            send_error(r.error());
            return;
        }
        if (m.follow)
            following_ = *m.follow;
        if (was_following && !following_) {
            // Detached: its own stream of the shared scene (review_scene arrives next).
            pending_shared_.reset();
            own_camera_ = nullptr;
            lossless_ = m.lossless.value_or(lossless_);
            stream_on_ = true;
        } else if (!was_following && following_) {
            stream_on_ = false;
            settle_timer_.cancel();
            own_camera_ = nullptr;
            shared_version_sent_ = 0;
        } else if (!following_ && m.lossless) {
            lossless_ = *m.lossless;
        }
    }

    void on_message(protocol::Pointer& m) {
        if (in_review(std::nullopt))
            review_->pointer(member_id_, m);
    }

    void on_message(protocol::BookmarkList& m) {
        if (!require_hello(m.seq))
            return;
        if (!config_.bookmarks) {
            send_error({protocol::ErrorCode::storage_failed,
                        "this server keeps no bookmarks (no database)",
                        m.seq,
                        {}});
            return;
        }
        BookmarkQuery q;
        q.session = m.session;
        q.dataset = m.dataset;
        if (!q.session && !q.dataset && review_)
            q.session = review_->id();  // in a session: its own bookmarks
        config_.bookmarks->list(q, [weak = this->weak_from_this(), seq = m.seq](auto r) {
            auto self = weak.lock();
            if (!self)
                return;
            json j;
            if (r) {
                j = json{{"type", "bookmarks"}, {"items", json::array()}};
                for (const auto& b : *r)
                    j["items"].push_back(bookmark_json(b));
                if (seq)
                    j["seq"] = *seq;
            } else {
                j = protocol::to_json(
                    protocol::ProtocolError{protocol::ErrorCode::storage_failed,
                                            "listing bookmarks failed: " + r.error(),
                                            seq,
                                            {}});
            }
            asio::post(self->ws_.get_executor(), [self, j = std::move(j)] { self->send_json(j); });
        });
    }

    /// A frame of the shared stream for this follower: newest wins.
    void on_shared_frame(const SharedFrame& f) {
        if (!review_ || !following_ || closing_ || closing_after_flush_)
            return;
        // Older than what it has, or the very frame it had: dropped.
        if (f.version < shared_version_sent_ ||
            (f.version == shared_version_sent_ && f.tier == shared_tier_sent_ &&
             f.level == shared_level_sent_))
            return;
        if (pending_shared_ && pending_shared_->version > f.version)
            return;
        pending_shared_ = f;
        pump();
    }

    void pump_shared() {
        if (!pending_shared_ || closing_ || closing_after_flush_)
            return;
        if (stream_in_flight() >= config_.max_frames_in_flight)
            return;  // an ack will call again
        SharedFrame f = std::move(*pending_shared_);
        pending_shared_.reset();
        shared_version_sent_ = f.version;
        shared_tier_sent_ = f.tier;
        shared_level_sent_ = f.level;
        if (config_.metrics)
            config_.metrics->frames_total.with("shared").inc();
        send_frame(f.message, Kind::stream_frame);
    }

    /// The shared scene changed (or this participant detached): its own view follows it.
    void on_review_scene(RenderService::Snapshot state, std::shared_ptr<const json> doc) {
        if (!review_ || following_ || closing_)
            return;
        review_state_ = std::move(state);
        review_doc_ = std::move(doc);
        if (!compose_own_view())
            own_camera_ = nullptr, compose_own_view();
        state_seq_ = std::max(state_seq_, review_state_.state_seq);
        changed(Clock::now());
    }

    /// scene_ = the shared scene with this participant's camera; false if that is invalid.
    bool compose_own_view() {
        dataset_ = review_state_.dataset;
        if (own_camera_.is_null() || !review_doc_) {
            scene_ = review_state_.scene;
            return true;
        }
        auto patched = protocol::apply_scene_patch(*review_doc_, json{{"camera", own_camera_}});
        if (!patched)
            return false;
        scene_ = std::move(patched->scene);
        return true;
    }

    /// A detached participant's update: its own camera only.
    void detached_update(protocol::Update& u) {
        if (u.seq <= own_seq_) {
            send_error({protocol::ErrorCode::stale_seq,
                        fmt::format("update seq {} is not greater than the last applied seq {}",
                                    u.seq, own_seq_),
                        u.seq, "seq"});
            return;
        }
        for (auto it = u.scene.begin(); it != u.scene.end(); ++it) {
            if (it.key() != "camera") {
                send_error({protocol::ErrorCode::not_driver,
                            fmt::format("while detached only the camera is yours (scene.{} is "
                                        "shared): follow and request the floor to change it",
                                        it.key()),
                            u.seq, "scene." + it.key()});
                return;
            }
        }
        if (!review_doc_)
            return;
        json camera =
            own_camera_.is_null() ? review_doc_->value("camera", json(nullptr)) : own_camera_;
        camera.merge_patch(u.scene["camera"]);
        auto patched = protocol::apply_scene_patch(*review_doc_, json{{"camera", camera}});
        if (!patched) {
            send_error({protocol::ErrorCode::bad_field,
                        fmt::format("scene.{}: {}", patched.error().field, patched.error().message),
                        u.seq, "scene." + patched.error().field});
            return;
        }
        if (review_state_.dataset) {
            if (auto e = cost_error(*review_state_.dataset, patched->scene, std::nullopt, u.seq,
                                    "this view")) {
                send_error(*e);
                return;
            }
        }
        own_camera_ = std::move(camera);
        scene_ = std::move(patched->scene);
        own_seq_ = u.seq;
        state_seq_ = u.seq;
        changed(Clock::now());
    }

    // ---- shutdown ----------------------------------------------------------------------------

    void on_shutdown(std::chrono::milliseconds grace) {
        if (closing_ || shutting_down_)
            return;
        shutting_down_ = true;
        settle_timer_.cancel();
        if (hello_) {
            send_json(protocol::to_json(protocol::Shutdown{"the server is shutting down",
                                                           static_cast<int>(grace.count())}));
        }
        maybe_finish_shutdown();
    }

    /// Once shutting down with no frame left to make, closes with 1001 after the queue.
    void maybe_finish_shutdown() {
        if (!shutting_down_ || closing_ || closing_after_flush_)
            return;
        if (renders_in_flight_ > 0 || stream_job_ || load_pending_)
            return;
        close_after_flush(protocol::close_code::going_away, "server shutting down");
    }

    // ---- writing
    // ---------------------------------------------------------------------------------

    void send_error(const protocol::ProtocolError& e) {
        log_debug("{}: error {}: {}", peer_, protocol::to_string(e.code), e.message);
        if (config_.metrics)
            config_.metrics->errors_total.with(std::string(protocol::to_string(e.code))).inc();
        send_json(protocol::to_json(e));
    }

    /// Sends a fatal error, then closes with its close code.
    void fatal(const protocol::ProtocolError& e) {
        if (closing_ || closing_after_flush_)
            return;
        vanish_from_review();  // at once, not after the close handshake
        send_error(e);
        close_after_flush(protocol::close_code_for(e.code),
                          std::string(protocol::to_string(e.code)));
    }

    void send_json(const json& j) {
        // Replace, not throw, on invalid UTF-8: an error may quote bytes from a volume file.
        const std::string s = j.dump(-1, ' ', false, json::error_handler_t::replace);
        send(Kind::control, std::make_shared<const std::vector<std::uint8_t>>(s.begin(), s.end()));
    }

    void send_frame(std::vector<std::uint8_t> message, Kind kind) {
        send_frame(std::make_shared<const std::vector<std::uint8_t>>(std::move(message)), kind);
    }

    void send_frame(std::shared_ptr<const std::vector<std::uint8_t>> bytes, Kind kind) {
        if (kind != Kind::stream_frame) {
            send(kind, std::move(bytes));
            return;
        }
        // Newest wins: a stream frame still waiting in the queue is replaced, in place.
        if (closing_ || closing_after_flush_)
            return;
        if (outbox_.push_stream_frame(std::move(bytes), Clock::now()) == Outbox::Pushed::replaced) {
            if (config_.metrics)
                config_.metrics->frames_replaced_total.inc();
            return;
        }
        if (!outbox_.writing())
            do_write();
    }

    void send(Kind kind, std::shared_ptr<const std::vector<std::uint8_t>> bytes,
              std::uint64_t replaces = 0) {
        if (closing_ || closing_after_flush_)
            return;
        const std::size_t size = bytes->size();
        switch (outbox_.push(kind, std::move(bytes), Clock::now(), replaces)) {
            case Outbox::Pushed::not_reading:
                // A close frame would wait behind the queue too: the connection is cut.
                log_warn("{}: client is not reading ({} messages, {} KiB queued); closing", peer_,
                         outbox_.size(), (outbox_.control_bytes() + size) / 1024);
                if (config_.metrics)
                    config_.metrics->errors_total.with("not_reading").inc();
                hard_close();
                return;
            case Outbox::Pushed::replaced:
                return;
            case Outbox::Pushed::queued:
                if (!outbox_.writing())
                    do_write();
                return;
        }
    }

    void do_write() {
        Outbox::Message& o = outbox_.begin_write();
        ws_.text(o.kind == Kind::control);
        if (o.kind == Kind::control || o.bytes->size() < protocol::kFrameHeaderSize) {
            ws_.async_write(
                asio::buffer(*o.bytes),
                beast::bind_front_handler(&Session::on_write, this->shared_from_this()));
            return;
        }
        ++frames_sent_;
        std::copy_n(o.bytes->begin(), protocol::kFrameHeaderSize, o.head.begin());
        protocol::set_frame_number(o.head, frames_sent_);
        if (o.kind == Kind::stream_frame) {
            unacked_.push_back(frames_sent_);
            arm_stall();
        }
        const std::array<asio::const_buffer, 2> buffers{
            asio::buffer(o.head), asio::buffer(o.bytes->data() + protocol::kFrameHeaderSize,
                                               o.bytes->size() - protocol::kFrameHeaderSize)};
        ws_.async_write(buffers,
                        beast::bind_front_handler(&Session::on_write, this->shared_from_this()));
    }

    /// A stream frame unacknowledged for stall_timeout: the client stopped reading (or
    /// acking). It is closed so that it holds nothing (frames, a render slot) for long.
    void arm_stall() {
        if (unacked_.empty() || stall_frame_ == unacked_.front() || closing_)
            return;
        stall_frame_ = unacked_.front();
        stall_timer_.expires_after(config_.stall_timeout);
        stall_timer_.async_wait([self = this->shared_from_this()](beast::error_code ec) {
            if (ec || self->closing_ || self->unacked_.empty() ||
                self->unacked_.front() != self->stall_frame_)
                return;
            log_warn("{}: frame {} unacknowledged for {} s; closing (not_reading)", self->peer_,
                     self->stall_frame_, self->config_.stall_timeout.count() / 1000.0);
            self->fatal(
                {protocol::ErrorCode::not_reading,
                 fmt::format("frame {} was not acknowledged within {} s: send ack "
                             "{{\"type\":\"ack\",\"frame\":N}} for the frames you have read",
                             self->stall_frame_, self->config_.stall_timeout.count() / 1000.0),
                 std::nullopt,
                 {}});
        });
    }

    void on_write(beast::error_code ec, std::size_t bytes) {
        // The write that just completed used the queue's front: only now may it go.
        const Kind kind = outbox_.end_write();
        if (ec || closing_) {
            // Failed, or the connection was closed (hard_close, a read error) while the write
            // was in flight: nothing more is written, and what is queued is released.
            if (ec)
                log_debug("{}: write: {}", peer_, ec.message());
            closing_ = true;
            outbox_.drop_unsent();
            deadline_.cancel();
            settle_timer_.cancel();
            stall_timer_.cancel();
            vanish_from_review();
            return;
        }
        if (config_.metrics)
            config_.metrics->bytes_out_total.inc(bytes);
        if (kind == Kind::reply_frame)
            --renders_in_flight_;
        if (!outbox_.empty()) {
            do_write();
            return;
        }
        if (closing_after_flush_) {
            do_close();
            return;
        }
        pump();
        maybe_finish_shutdown();
    }

    void close_after_flush(std::uint16_t code, std::string reason) {
        closing_after_flush_ = true;
        close_code_ = code;
        close_reason_ = std::move(reason);
        stream_on_ = false;
        settle_timer_.cancel();
        // A peer that never reads would keep the queue full: cut it after a while.
        deadline_.expires_after(std::chrono::seconds(2));
        deadline_.async_wait([self = this->shared_from_this()](beast::error_code ec) {
            if (!ec)
                self->hard_close();
        });
        if (!outbox_.writing())
            do_close();
    }

    void do_close() {
        if (closing_)
            return;
        closing_ = true;
        ws_.async_close(
            websocket::close_reason(static_cast<websocket::close_code>(close_code_), close_reason_),
            [self = this->shared_from_this()](beast::error_code) { self->deadline_.cancel(); });
    }

    void hard_close() {
        closing_ = true;
        // The message being written stays in the queue until its write completes (on_write
        // releases it): its buffers are in use by the stream until then.
        outbox_.drop_unsent();
        deadline_.cancel();
        settle_timer_.cancel();
        stall_timer_.cancel();
        vanish_from_review();
        beast::error_code ignored;
        ws_.next_layer().tcp().socket().shutdown(tcp::socket::shutdown_both, ignored);
        ws_.next_layer().tcp().close();
        // A Beast operation suspended on another (see on_read) is not resumed by the closed
        // socket, and its handler keeps this session alive. Whatever still holds it, the
        // connection no longer counts against the limits, so it cannot lock its address out.
        slots_.release();
    }

    std::shared_ptr<ServerShared> shared_;
    const ServerConfig& config_;
    RenderService& renderer_;
    DatasetStore& store_;
    websocket::stream<transport::AnyStream> ws_;
    beast::flat_buffer buffer_;
    std::string peer_;
    Slots slots_;                      // its places in the server's counts
    asio::steady_timer deadline_;      // hello and idle timeouts, the close's last resort
    asio::steady_timer settle_timer_;  // the ladder's step to full quality
    asio::steady_timer stall_timer_;   // stream frames unacknowledged too long
    std::uint64_t stall_frame_ = 0;    // the frame it watches
    Clock::time_point last_rx_{};

    TokenBucket bucket_;
    std::optional<Clock::time_point> over_since_;
    Clock::time_point last_drop_{};
    Clock::time_point last_rate_error_{};

    Outbox outbox_{{.max_control_messages = config_.max_queued_messages}};  // net/outbox.hpp
    bool closing_ = false;  // closed or closing: nothing more is sent
    bool closing_after_flush_ = false;
    std::uint16_t close_code_ = protocol::close_code::normal;
    std::string close_reason_;
    bool shutting_down_ = false;

    static constexpr std::size_t kMaxHeldMessages = 256;
    bool load_pending_ = false;
    std::deque<std::string> held_;  // messages that arrived during the pending load

    bool hello_ = false;
    std::string user_;
    Role role_ = Role::viewer;
    std::string client_;
    bool accept_png_ = true;
    bool accept_jpeg_ = true;

    std::shared_ptr<const Dataset> dataset_;
    json doc_;
    protocol::Scene scene_;
    std::uint64_t state_seq_ = 0;
    Clock::time_point arrival_ = Clock::now();
    std::size_t renders_in_flight_ = 0;
    std::uint64_t frames_sent_ = 0;

    // The stream.
    std::shared_ptr<RenderService::Latest> latest_ = std::make_shared<RenderService::Latest>();
    bool stream_on_ = false;
    bool lossless_ = false;
    bool stream_job_ = false;  // a stream frame is being rendered or encoded
    std::deque<std::uint64_t> unacked_;
    Ladder ladder_{config_.settle};             // versions, levels, settling (net/ladder.hpp)
    std::shared_ptr<const Image> shown_image_;  // the last full frame's pixels
    protocol::FrameHeader shown_header_;

    // A review session.
    std::shared_ptr<Review> review_;
    ParticipantId member_id_ = 0;
    bool following_ = false;                     // watching the shared stream
    std::optional<SharedFrame> pending_shared_;  // newest shared frame not yet sent
    std::uint64_t shared_version_sent_ = 0;
    protocol::Tier shared_tier_sent_ = protocol::Tier::full;
    protocol::Level shared_level_sent_ = protocol::Level::full;
    std::shared_ptr<const json> review_doc_;  // the shared scene (while detached)
    RenderService::Snapshot review_state_;
    json own_camera_;  // a detached participant's camera (null: shared)
    std::uint64_t own_seq_ = 0;
};

}  // namespace

std::shared_ptr<Connection> start_websocket_session(transport::AnyStream&& stream,
                                                    std::shared_ptr<ServerShared> shared,
                                                    std::string peer, Slots slots,
                                                    const http::request<http::string_body>& req) {
    const std::uint64_t pending_id = slots.pending_id();
    auto session =
        std::make_shared<Session>(std::move(stream), shared, std::move(peer), std::move(slots));
    shared->add(session);
    shared->pending.rebind(pending_id, session);
    session->accept(req);
    return session;
}

struct WsServer::Impl : std::enable_shared_from_this<WsServer::Impl> {
    Impl(asio::io_context& io_, ServerConfig c)
        : io(io_),
          acceptor(asio::make_strand(io_)),
          retry(acceptor.get_executor()),
          shared(std::make_shared<ServerShared>()) {
        shared->config = std::move(c);
    }

    void accept() {
        acceptor.async_accept(asio::make_strand(io),
                              [self = shared_from_this()](beast::error_code ec, tcp::socket s) {
                                  if (ec == asio::error::operation_aborted || self->stopped)
                                      return;  // stopped
                                  if (ec) {
                                      // E.g. out of file descriptors: retry shortly instead of
                                      // spinning.
                                      log_warn("accept: {}; retrying in 100 ms", ec.message());
                                      self->retry.expires_after(std::chrono::milliseconds(100));
                                      self->retry.async_wait([self](beast::error_code e) {
                                          if (!e)
                                              self->accept();
                                      });
                                      return;
                                  }
                                  self->admit(std::move(s));
                                  self->accept();
                              });
    }

    /// A new TCP connection: within the limits on connections that have not authenticated
    /// (per address: refused; in all: the oldest of them makes room) and on file descriptors.
    void admit(tcp::socket s) {
        const auto& config = shared->config;
        beast::error_code ec;
        const auto ep = s.remote_endpoint(ec);
        const std::string address = ec ? std::string("?") : ep.address().to_string();
        const std::size_t open = shared->connections.load();
        if (open >= config.max_connections + config.max_pending) {
            log_warn("refusing a connection from {}: {} open (the limit)", address, open);
            s.close(ec);
            return;
        }
        auto admission =
            shared->pending.admit(address, config.max_pending, config.max_pending_per_address);
        if (!admission.admitted) {
            log_warn_every(refused_log_,
                           "refusing a connection from {}: {} of its connections "
                           "have not authenticated yet (the limit per address)",
                           address, config.max_pending_per_address);
            s.close(ec);
            return;
        }
        if (admission.evicted)
            admission.evicted->evict();
        start_http_session(std::move(s), shared, address);
    }

    /// A warning at most once a second (a flood of refusals must not flood the log).
    template <class... Args>
    static void log_warn_every(Clock::time_point& last, fmt::format_string<Args...> f,
                               Args&&... args) {
        const auto now = Clock::now();
        if (now - last < std::chrono::seconds(1))
            return;
        last = now;
        log_warn(f, std::forward<Args>(args)...);
    }

    void wait_for_sessions(Clock::time_point deadline, std::function<void()> done) {
        if (shared->live().empty() || Clock::now() >= deadline) {
            done();
            return;
        }
        retry.expires_after(std::chrono::milliseconds(20));
        retry.async_wait([self = shared_from_this(), deadline,
                          done = std::move(done)](beast::error_code) mutable {
            self->wait_for_sessions(deadline, std::move(done));
        });
    }

    asio::io_context& io;
    tcp::acceptor acceptor;
    asio::steady_timer retry;
    std::shared_ptr<ServerShared> shared;
    bool stopped = false;
    Clock::time_point refused_log_{};
};

WsServer::WsServer(asio::io_context& io, ServerConfig config)
    : impl_(std::make_shared<Impl>(io, std::move(config))) {}

WsServer::~WsServer() {
    stop();
}

std::expected<std::uint16_t, std::string> WsServer::listen(const std::string& host,
                                                           std::uint16_t port) {
    beast::error_code ec;
    const auto address = asio::ip::make_address(host, ec);
    if (ec) {
        return std::unexpected(fmt::format("\"{}\" is not an IP address: {}", host, ec.message()));
    }
    const tcp::endpoint ep(address, port);
    auto& a = impl_->acceptor;
    a.open(ep.protocol(), ec);
    if (!ec)
        a.set_option(asio::socket_base::reuse_address(true), ec);
    if (!ec)
        a.bind(ep, ec);
    if (!ec)
        a.listen(asio::socket_base::max_listen_connections, ec);
    if (ec) {
        return std::unexpected(fmt::format("cannot listen on {}:{}: {}", host, port, ec.message()));
    }
    return a.local_endpoint().port();
}

void WsServer::start(RenderService& renderer, DatasetStore& store) {
    ServerShared& shared = *impl_->shared;
    shared.renderer = &renderer;
    shared.store = &store;
    shared.http.server_name = shared.config.server_name;
    shared.http.tokens = shared.config.tokens;
    shared.http.metrics = shared.config.metrics;
    shared.http.health = [&shared] { return health_json(shared); };
    shared.http.refresh_gauges = [&shared] { refresh_gauges(shared); };
    renderer.set_tile_samples(impl_->shared->config.tile_samples);
    impl_->shared->io = &impl_->io;
    impl_->shared->detached->limit = impl_->shared->config.max_detached;
    asio::post(impl_->acceptor.get_executor(), [impl = impl_]() { impl->accept(); });
}

void WsServer::stop() {
    asio::post(impl_->acceptor.get_executor(), [impl = impl_]() {
        impl->stopped = true;
        beast::error_code ec;
        impl->acceptor.close(ec);
    });
}

void WsServer::shutdown(std::chrono::milliseconds grace, std::function<void()> done) {
    asio::post(impl_->acceptor.get_executor(), [impl = impl_, grace, done = std::move(done)]() {
        impl->stopped = true;
        beast::error_code ec;
        impl->acceptor.close(ec);
        const auto live = impl->shared->live();
        log_info("shutting down: {} connection(s), up to {} ms for the frames in flight",
                 live.size(), grace.count());
        for (const auto& c : live)
            c->begin_shutdown(grace);
        // A long frame (in tiles) stops at its next tile: the grace period is kept and every
        // connection gets its close frame. (After the posts above, so each connection has its
        // `shutdown` message before the error of its abandoned frame.)
        if (impl->shared->renderer)
            impl->shared->renderer->abandon_tiled_frames();
        impl->wait_for_sessions(Clock::now() + grace, [impl, done = std::move(done)] {
            for (const auto& r : impl->shared->reviews.all())
                r->close();
            done();
        });
    });
}

std::size_t WsServer::connections() const {
    return impl_->shared->alive.load();
}

std::size_t WsServer::review_sessions() const {
    return impl_->shared->reviews.size();
}

bool is_loopback_address(const std::string& host) {
    beast::error_code ec;
    const auto a = asio::ip::make_address(host, ec);
    return !ec && a.is_loopback();
}

std::expected<std::pair<std::string, std::uint16_t>, std::string> parse_listen_address(
    const std::string& text) {
    std::string host;
    std::string port_text;
    if (!text.empty() && text.front() == '[') {
        const auto close = text.find(']');
        if (close == std::string::npos || close + 1 >= text.size() || text[close + 1] != ':') {
            return std::unexpected(fmt::format("\"{}\": expected [IPv6]:PORT", text));
        }
        host = text.substr(1, close - 1);
        port_text = text.substr(close + 2);
    } else {
        const auto colon = text.rfind(':');
        if (colon == std::string::npos) {
            return std::unexpected(fmt::format("\"{}\": expected HOST:PORT", text));
        }
        host = text.substr(0, colon);
        port_text = text.substr(colon + 1);
    }
    unsigned port = 0;
    auto [ptr, ec] = std::from_chars(port_text.data(), port_text.data() + port_text.size(), port);
    if (ec != std::errc() || ptr != port_text.data() + port_text.size() || port > 65535 ||
        host.empty()) {
        return std::unexpected(
            fmt::format("\"{}\": expected HOST:PORT with a port in 0..65535", text));
    }
    if (host == "localhost")
        host = "127.0.0.1";
    return std::pair{host, static_cast<std::uint16_t>(port)};
}

}  // namespace tc

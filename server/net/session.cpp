// A WebSocket connection's protocol session (docs/architecture.md, "Threads"): hello, roles,
// limits and dispatch, over its transport (ws_transport.hpp), with its own stream
// (stream_controller.hpp) and its part in a review session (review_binding.hpp).

#include "net/server.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <chrono>
#include <deque>
#include <variant>

#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/strand.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>

#include "core/log.hpp"
#include "net/auth.hpp"
#include "net/bookmarks.hpp"
#include "net/connection.hpp"
#include "net/frame_cost.hpp"
#include "net/frame_spec.hpp"
#include "net/metrics.hpp"
#include "net/rate_limit.hpp"
#include "net/review.hpp"
#include "net/review_binding.hpp"
#include "net/stream_controller.hpp"
#include "net/ws_transport.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"
#include "tensorcast/transport/any_stream.hpp"

namespace tc {

namespace beast = boost::beast;
namespace http = beast::http;
namespace asio = boost::asio;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

/// What a connection offers: the encodings its hello accepts, TLS.
struct Offers {
    bool png = true;
    bool jpeg = true;
    bool tls = false;
};

/// The reply to a valid hello: the server, the caller as authenticated, the catalogue and the
/// capabilities (encodings, features, the limits and the ladder's settings).
protocol::Welcome welcome_for(const ServerConfig& config, const BackendInfo& info,
                              std::vector<protocol::DatasetInfo> datasets,
                              const ReviewHost::Caller& me, Offers offers) {
    protocol::Welcome w;
    w.server = config.server_name;
    w.renderer = info.renderer;
    w.gl_version = info.gl_version;
    w.datasets = std::move(datasets);
    w.user = me.user;
    w.role = std::string(to_string(me.role));
    auto& c = w.capabilities;
    if (offers.jpeg)
        c.encodings.push_back(protocol::Encoding::jpeg);
    if (offers.png)
        c.encodings.push_back(protocol::Encoding::png);
    c.features = {"merge_patch", "render", "stream", "ack", "ladder", "progress", "sessions"};
    if (config.bookmarks)
        c.features.push_back("bookmarks");
    if (offers.png)
        c.features.push_back("lossless");
    if (offers.tls)
        c.features.push_back("tls");
    c.max_message_bytes = protocol::kMaxMessageBytes;
    c.max_frames_in_flight = static_cast<int>(config.max_frames_in_flight);
    c.max_renders_in_flight = static_cast<int>(config.max_renders_in_flight);
    c.rate_per_s = config.rate_per_s;
    c.rate_burst = config.rate_burst;
    c.idle_timeout_s = static_cast<double>(config.idle_timeout.count()) / 1000.0;
    c.settle_ms = static_cast<int>(config.settle.count());
    c.interactive_preset = std::string(protocol::to_string(config.interactive_preset));
    c.interactive_jpeg_quality = config.interactive_jpeg_quality;
    c.interactive_subsampled = config.interactive_subsampled;
    c.full_jpeg_quality = config.full_jpeg_quality;
    return w;
}

/// One client connection, ws:// or (with an ssl::context) wss://.
class Session : public Connection,
                public ReviewMember,
                private WsTransport::Events,
                private ReviewHost,
                public std::enable_shared_from_this<Session> {
  public:
    Session(transport::AnyStream&& stream, std::shared_ptr<ServerShared> shared, std::string peer,
            Slots slots)
        : shared_(std::move(shared)),
          config_(shared_->config),
          renderer_(*shared_->renderer),
          store_(*shared_->store),
          peer_(std::move(peer)),
          transport_(std::move(stream), *this,
                     {.peer = peer_,
                      .max_queued_messages = config_.max_queued_messages,
                      .stall_timeout = config_.stall_timeout,
                      .metrics = config_.metrics.get()}),
          slots_(std::move(slots)),
          deadline_(transport_.executor()),
          gate_(config_.rate_per_s, config_.rate_burst, config_.flood_after, Clock::now()),
          doc_(protocol::default_scene_json()) {
        me_.peer = peer_;
    }

    /// Answers the upgrade request (on the connection's strand), then reads messages.
    void accept(const http::request<http::string_body>& req) {
        transport_.accept(req, config_.server_name);
    }

    void begin_shutdown(std::chrono::milliseconds grace) override {
        asio::post(transport_.executor(),
                   [self = this->shared_from_this(), grace] { self->on_shutdown(grace); });
    }

    void evict() override {
        asio::post(transport_.executor(), [self = this->shared_from_this()] {
            if (self->transport_.closed() || self->hello_)
                return;
            log_info("{}: closed before authenticating, to make room for a new connection",
                     self->peer_);
            self->transport_.cut();
        });
    }

    // ---- ReviewMember: called with the review's lock held; only posts ------------------------

    void review_send(std::shared_ptr<const std::string> text, std::uint64_t replaces) override {
        asio::post(transport_.executor(),
                   [self = this->shared_from_this(), text = std::move(text), replaces] {
                       self->transport_.send_text(*text, replaces);
                   });
    }
    void review_frame(SharedFrame frame) override {
        asio::post(transport_.executor(),
                   [self = this->shared_from_this(), frame = std::move(frame)] {
                       self->review_.on_shared_frame(frame);
                   });
    }
    void review_scene(RenderService::Snapshot state, std::shared_ptr<const json> doc) override {
        asio::post(transport_.executor(),
                   [self = this->shared_from_this(), state = std::move(state),
                    doc = std::move(doc)]() mutable {
                       self->review_.on_review_scene(std::move(state), std::move(doc));
                   });
    }

  private:
    using Kind = Outbox::Kind;

    // ---- WsTransport::Events ---------------------------------------------------------------

    std::shared_ptr<void> hold() override { return this->shared_from_this(); }

    void opened() override {
        log_info("{}: connected{}", peer_, transport_.is_tls() ? " (TLS)" : "");
        last_rx_ = Clock::now();
        arm_deadline(config_.hello_timeout);
    }

    void received(std::string message, bool text) override {
        const auto now = Clock::now();
        last_rx_ = now;
        if (!admit(now))
            return;
        if (!text) {
            send_error({protocol::ErrorCode::bad_message,
                        "binary messages are not accepted from clients; send JSON text",
                        std::nullopt,
                        {}});
            return;
        }
        try {
            handle(std::move(message));
        } catch (const std::exception& e) {
            log_error("{}: while handling a message: {}", peer_, e.what());
            send_error({protocol::ErrorCode::internal, e.what(), std::nullopt, {}});
        }
    }

    void written(Kind kind) override {
        if (kind == Kind::reply_frame)
            --renders_in_flight_;
    }

    void drained() override {
        pump();
        maybe_finish_shutdown();
    }

    void stalled(std::uint64_t frame) override {
        fatal({protocol::ErrorCode::not_reading,
               fmt::format("frame {} was not acknowledged within {} s: send ack "
                           "{{\"type\":\"ack\",\"frame\":N}} for the frames you have read",
                           frame, config_.stall_timeout.count() / 1000.0),
               std::nullopt,
               {}});
    }

    void closed(WsTransport::Closed how) override {
        deadline_.cancel();
        stream_.cancel_settle();
        if (how == WsTransport::Closed::handshake)
            return;  // a graceful close: fatal() has left the review already, or shutdown
        review_.vanish();
        // A Beast operation suspended on another (see WsTransport::on_read) is not resumed by
        // the closed socket, and its handler keeps this session alive. Whatever still holds
        // it, a cut connection no longer counts against the limits, so it cannot lock its
        // address out.
        if (how == WsTransport::Closed::cut)
            slots_.release();
    }

    // ---- timeouts --------------------------------------------------------------------------

    void arm_deadline(std::chrono::milliseconds after) {
        deadline_.expires_after(after);
        deadline_.async_wait(
            beast::bind_front_handler(&Session::on_deadline, this->shared_from_this()));
    }

    void on_deadline(beast::error_code ec) {
        if (ec || transport_.closed())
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
        if (idle >= config_.idle_timeout && !review_.active()) {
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

    /// The rate limit: a message over it is dropped with `rate_limited` (at most 4 such
    /// replies a second); a connection over it for `flood_after` is closed.
    bool admit(Clock::time_point now) {
        const auto verdict = gate_.admit(now);
        if (verdict == MessageGate::Verdict::admit)
            return true;
        if (config_.metrics)
            config_.metrics->rate_limited_total.inc();
        if (verdict == MessageGate::Verdict::flood) {
            fatal({protocol::ErrorCode::flood,
                   fmt::format("over the rate limit ({} messages/s, burst {}) for {} s",
                               config_.rate_per_s, config_.rate_burst,
                               config_.flood_after.count() / 1000.0),
                   std::nullopt,
                   {}});
        } else if (verdict == MessageGate::Verdict::drop_and_tell) {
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

    void load_finished() override {
        load_pending_ = false;
        while (!load_pending_ && !held_.empty() && transport_.open()) {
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
            config_.metrics->messages_in_total.with(std::string(protocol::type_name(*parsed)))
                .inc();
        // The messages only a review session handles go to the review binding.
        std::visit(
            [this](auto& m) {
                if constexpr (requires { review_.on_message(m); })
                    review_.on_message(m);
                else
                    on_message(m);
            },
            *parsed);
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
                    fatal({protocol::ErrorCode::unauthorized,
                           h.token ? "the token is not valid"
                                   : "this server needs a token: send hello.token",
                           std::nullopt, "token"});
                    return;
                }
                me_.user = who->name;
                me_.role = who->role;
            } else {
                me_.user = "anonymous";
                me_.role = Role::admin;  // an open server (loopback only)
            }
            me_.client = h.client;
            hello_ = true;
            slots_.authenticated();
            arm_deadline(config_.idle_timeout);
        }
        if (h.accept) {
            accept_png_ = std::ranges::find(*h.accept, protocol::Encoding::png) != h.accept->end();
            accept_jpeg_ =
                std::ranges::find(*h.accept, protocol::Encoding::jpeg) != h.accept->end();
        }
        const protocol::Welcome w =
            welcome_for(config_, renderer_.info(), store_.list(), me_,
                        {.png = accept_png_, .jpeg = accept_jpeg_, .tls = transport_.is_tls()});
        send_json(protocol::to_json(w));
        log_info("{}: hello from \"{}\" as {} ({})", peer_, h.client, me_.user,
                 to_string(me_.role));
    }

    // ---- the cost of a frame (net/frame_cost.hpp) ------------------------------------------

    double max_frame_samples() const { return tc::max_frame_samples(config_, me_.role); }

    std::optional<protocol::ProtocolError> cost_error(const Dataset& dataset,
                                                      const protocol::Scene& scene,
                                                      std::optional<protocol::Preset> preset,
                                                      std::optional<std::uint64_t> seq,
                                                      std::string_view what) const override {
        return frame_cost_error(config_, me_.role, dataset, scene, preset, seq, what);
    }

    bool require_hello(std::optional<std::uint64_t> seq) override {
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
        if (!require_hello(l.seq) || !review_.not_in_review(l.seq, "load"))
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
                asio::post(self->transport_.executor(),
                           [self, p = std::move(p)] { self->send_json(protocol::to_json(p)); });
            };
        }
        load_pending_ = true;
        renderer_.load(l.dataset, std::move(progress),
                       [weak = this->weak_from_this(), seq = l.seq, id = l.dataset](auto result) {
                           auto self = weak.lock();
                           if (!self)
                               return;  // the connection is gone
                           asio::post(self->transport_.executor(),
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
            log_audit("dataset_open", {{"who", me_.user},
                                       {"role", std::string(to_string(me_.role))},
                                       {"peer", peer_},
                                       {"client", me_.client},
                                       {"dataset", id}});
            changed(std::nullopt);
        }
        load_finished();
    }

    // ---- update --------------------------------------------------------------------------------

    void on_message(protocol::Update& u) {
        if (!require_hello(u.seq))
            return;
        if (review_.update(u))
            return;  // in a review session: the driver's update, or a detached camera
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
        arrival_ = Clock::now();
        stream_.changed(view(), motion);
        pump();
    }

    StreamController::View view() const { return {dataset_, scene_, state_seq_, arrival_}; }

    RenderService::Snapshot snapshot() const {
        return {dataset_, scene_, state_seq_, arrival_, stream_.version()};
    }

    // ---- render on demand ----------------------------------------------------------------------

    RenderService::FrameSpec level_spec(protocol::Level level) const override {
        return tc::level_spec(config_, level, accept_jpeg_);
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
        auto spec = render_spec(config_, r, {.png = accept_png_, .jpeg = accept_jpeg_});
        if (!spec) {
            send_error(spec.error());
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
        auto shared_state = review_.shared_state();
        RenderService::Snapshot state = shared_state ? std::move(*shared_state) : snapshot();
        if (state.dataset) {
            if (auto e =
                    cost_error(*state.dataset, state.scene, spec->preset, r.seq, "this frame")) {
                send_error(*e);
                return;
            }
        }
        ++renders_in_flight_;
        RenderService::FrameRequest req;
        req.state = std::move(state);
        req.state.arrival = Clock::now();  // the render request is the input it answers
        req.spec = *spec;
        req.owner = this->weak_from_this();
        renderer_.render(std::move(req), [weak = this->weak_from_this(), seq = r.seq](auto result) {
            auto self = weak.lock();
            if (!self)
                return;  // the connection is gone
            asio::post(self->transport_.executor(),
                       [self, seq, result = std::move(result)]() mutable {
                           if (!result) {
                               --self->renders_in_flight_;
                               result.error().seq = seq;
                               self->send_error(result.error());
                               self->maybe_finish_shutdown();
                               return;
                           }
                           self->count_frame(*result, "on_demand");
                           // Still in flight until written: a client that does not read cannot make
                           // the server hold more than max_renders_in_flight frames for it.
                           self->send_frame(std::move(result->message), Kind::reply_frame);
                       });
        });
    }

    // ---- the stream: quality ladder and flow control --------------------------------------------

    void on_message(protocol::Stream& st) {
        if (!require_hello(st.seq))
            return;
        if (review_.active()) {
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
        if (!st.enabled) {
            stream_.set_lossless(st.lossless);
            stream_.stop(/*forget=*/false);
            return;
        }
        stream_.start(st.lossless);
        changed(std::nullopt);  // a stream starts with a frame of the current state
    }

    void on_message(protocol::Ack& a) {
        if (!require_hello(std::nullopt))
            return;
        if (!transport_.ack(a.frame)) {
            send_error({protocol::ErrorCode::bad_field,
                        fmt::format("ack.frame {} has not been sent (the last frame sent is {})",
                                    a.frame, transport_.frames_sent()),
                        std::nullopt, "frame"});
            return;
        }
        pump();
    }

    std::size_t stream_in_flight() const override { return stream_.in_flight(); }
    std::size_t transport_frames_in_flight() const override {
        return transport_.stream_frames_in_flight();
    }

    /// Starts the next stream frame when one is due and the flow control allows it: the
    /// review session's shared stream while following it, else its own (stream_controller).
    void pump() override {
        if (review_.following()) {
            review_.pump_shared();
            return;
        }
        stream_.pump(view());
    }

    void job_finished() override { maybe_finish_shutdown(); }

    void count_frame(const RenderService::FrameResult& r, const std::string& level) override {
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

    // ---- ReviewHost: what the review binding asks of the connection ---------------------------

    std::weak_ptr<void> weak() override { return this->weak_from_this(); }
    asio::any_io_executor executor() override { return transport_.executor(); }
    std::shared_ptr<ReviewMember> member() override {
        return std::static_pointer_cast<ReviewMember>(this->shared_from_this());
    }
    const Caller& identity() const override { return me_; }
    bool open() const override { return transport_.open(); }
    bool shutting_down() const override { return shutting_down_; }
    bool accepts_jpeg() const override { return accept_jpeg_; }
    void begin_load() override { load_pending_ = true; }
    bool frame_cost_limited() const override { return max_frame_samples() > 0.0; }
    json own_doc_for(const std::string& dataset) const override {
        return dataset_ && dataset_->id == dataset ? doc_ : protocol::default_scene_json();
    }
    std::uint64_t state_seq() const override { return state_seq_; }
    void stop_own_stream(bool forget) override { stream_.stop(forget); }
    void set_dataset(DatasetLease dataset) override { dataset_ = std::move(dataset); }
    void left() override {
        stop_own_stream(/*forget=*/true);
        dataset_.reset();
        doc_ = protocol::default_scene_json();
        scene_ = protocol::Scene{};
    }
    void start_own_stream(std::optional<bool> lossless) override {
        stream_.start(lossless.value_or(stream_.lossless()));
    }
    void set_own_lossless(bool lossless) override { stream_.set_lossless(lossless); }
    void show_own_view(DatasetLease dataset, protocol::Scene scene, std::uint64_t seq) override {
        dataset_ = std::move(dataset);
        scene_ = std::move(scene);
        state_seq_ = seq;
        changed(Clock::now());
    }

    // ---- review sessions (net/review_binding.hpp) ---------------------------------------------

    // ---- shutdown ----------------------------------------------------------------------------

    void on_shutdown(std::chrono::milliseconds grace) {
        if (transport_.closed() || shutting_down_)
            return;
        shutting_down_ = true;
        stream_.cancel_settle();
        if (hello_) {
            send_json(protocol::to_json(protocol::Shutdown{"the server is shutting down",
                                                           static_cast<int>(grace.count())}));
        }
        maybe_finish_shutdown();
    }

    /// Once shutting down with no frame left to make, closes with 1001 after the queue.
    void maybe_finish_shutdown() {
        if (!shutting_down_ || !transport_.open())
            return;
        if (renders_in_flight_ > 0 || stream_.busy() || load_pending_)
            return;
        close_after_flush(protocol::close_code::going_away, "server shutting down");
    }

    // ---- writing
    // ---------------------------------------------------------------------------------

    void send_error(const protocol::ProtocolError& e) override {
        log_debug("{}: error {}: {}", peer_, protocol::to_string(e.code), e.message);
        if (config_.metrics)
            config_.metrics->errors_total.with(std::string(protocol::to_string(e.code))).inc();
        send_json(protocol::to_json(e));
    }

    /// Sends a fatal error, then closes with its close code.
    void fatal(const protocol::ProtocolError& e) {
        if (!transport_.open())
            return;
        review_.vanish();  // at once, not after the close handshake
        log_warn("{}: closing ({}): {}", peer_, protocol::to_string(e.code), e.message);
        send_error(e);
        close_after_flush(protocol::close_code_for(e.code),
                          std::string(protocol::to_string(e.code)));
    }

    void send_json(const json& j) override {
        // Replace, not throw, on invalid UTF-8: an error may quote bytes from a volume file.
        transport_.send_text(j.dump(-1, ' ', false, json::error_handler_t::replace));
    }

    void send_frame(std::vector<std::uint8_t> message, Kind kind) {
        transport_.send_frame(std::make_shared<const std::vector<std::uint8_t>>(std::move(message)),
                              kind);
    }

    void send_frame(Outbox::Bytes bytes, Kind kind) override {
        transport_.send_frame(std::move(bytes), kind);
    }

    void close_after_flush(std::uint16_t code, std::string reason) {
        stream_.stop(/*forget=*/false);
        deadline_.cancel();  // the transport has its own timer for the close
        transport_.close_after_flush(code, std::move(reason));
    }

    std::shared_ptr<ServerShared> shared_;
    const ServerConfig& config_;
    RenderService& renderer_;
    DatasetStore& store_;
    std::string peer_;
    WsTransport transport_;        // the stream, the write queue, acks, close (ws_transport)
    Slots slots_;                  // its places in the server's counts
    asio::steady_timer deadline_;  // hello and idle timeouts
    Clock::time_point last_rx_{};

    MessageGate gate_;  // the rate limit (net/rate_limit.hpp)

    bool shutting_down_ = false;

    static constexpr std::size_t kMaxHeldMessages = 256;
    bool load_pending_ = false;
    std::deque<std::string> held_;  // messages that arrived during the pending load

    bool hello_ = false;
    Caller me_;  // user, role, client, peer
    bool accept_png_ = true;
    bool accept_jpeg_ = true;

    std::shared_ptr<const Dataset> dataset_;
    json doc_;
    protocol::Scene scene_;
    std::uint64_t state_seq_ = 0;
    Clock::time_point arrival_ = Clock::now();
    std::size_t renders_in_flight_ = 0;

    // Its own stream (net/stream_controller.hpp).
    StreamController stream_{*this, renderer_, config_.settle, config_.max_frames_in_flight};

    ReviewBinding review_{*this, shared_};  // a review session (net/review_binding.hpp)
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

}  // namespace tc

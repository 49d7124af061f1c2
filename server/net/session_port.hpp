#pragma once
// What the parts of a WebSocket connection (its stream controller, its review binding) ask of
// the protocol session that owns them (session.cpp): where to post, whether it is still open,
// the connection's frame specs and cost limit, and the way out (errors, frames). Every method
// runs on the connection's strand.

#include <cstddef>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>

#include <boost/asio/any_io_executor.hpp>

#include "net/outbox.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

class SessionPort {
  public:
    virtual ~SessionPort() = default;
    /// The connection, weakly (callbacks from other threads check that it is still there; the
    /// render service's fair queuing knows a connection by it).
    virtual std::weak_ptr<void> weak() = 0;
    /// The connection's strand.
    virtual boost::asio::any_io_executor executor() = 0;
    /// Neither closing nor closed.
    virtual bool open() const = 0;
    virtual bool shutting_down() const = 0;
    /// The spec of a frame at `level` for this connection (its encodings, the server's presets).
    virtual RenderService::FrameSpec level_spec(protocol::Level level) const = 0;
    /// The error to send when a frame of `scene` on `dataset` costs more than the role may ask.
    virtual std::optional<protocol::ProtocolError> cost_error(
        const Dataset& dataset, const protocol::Scene& scene,
        std::optional<protocol::Preset> preset, std::optional<std::uint64_t> seq,
        std::string_view what) const = 0;
    virtual void send_error(const protocol::ProtocolError& e) = 0;
    virtual void send_frame(Outbox::Bytes bytes, Outbox::Kind kind) = 0;
    /// Frames queued or unacknowledged on the transport (the flow control counts them).
    virtual std::size_t transport_frames_in_flight() const = 0;
    /// A frame for the metrics (`level`: its label).
    virtual void count_frame(const RenderService::FrameResult& r, const std::string& level) = 0;
    /// Starts the next frame that is due (the connection's own stream, or a review session's
    /// shared one while following it).
    virtual void pump() = 0;
    /// A job finished: while shutting down, the connection closes once none is left.
    virtual void job_finished() = 0;
};

}  // namespace tc

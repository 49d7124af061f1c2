#include "net/stream_controller.hpp"

#include <string>
#include <utility>

#include <boost/asio/post.hpp>

namespace tc {

namespace asio = boost::asio;

StreamController::StreamController(SessionPort& port, RenderService& renderer,
                                   std::chrono::milliseconds settle,
                                   std::size_t max_frames_in_flight)
    : port_(port),
      renderer_(renderer),
      settle_(settle),
      max_frames_in_flight_(max_frames_in_flight),
      settle_timer_(port.executor()) {}

void StreamController::start(bool lossless) {
    enabled_ = true;
    lossless_ = lossless;
}

void StreamController::stop(bool forget) {
    enabled_ = false;
    settle_timer_.cancel();
    if (forget) {
        latest_->set({}, std::nullopt);
        shown_image_.reset();
    }
}

void StreamController::changed(const View& view, std::optional<Clock::time_point> motion) {
    ladder_.changed(motion);
    if (view.dataset) {
        latest_->set({view.dataset, view.scene, view.state_seq, view.arrival, ladder_.version()},
                     motion);
    }
}

void StreamController::pump(const View& view) {
    if (!enabled_ || !view.dataset || !port_.open() || port_.shutting_down() || job_)
        return;
    if (in_flight() >= max_frames_in_flight_)
        return;  // an ack will call again
    const bool lossless_wanted =
        lossless_ && shown_image_ && shown_header_.encoding != protocol::Encoding::png;
    switch (ladder_.next(Clock::now(), lossless_wanted)) {
        case Ladder::Step::idle:
            return;
        case Ladder::Step::render:
            // The view may have become too costly without an update (a larger dataset loaded).
            if (auto e = port_.cost_error(*view.dataset, view.scene, std::nullopt, std::nullopt,
                                          "this view")) {
                ladder_.failed();
                port_.send_error(*e);
                return;
            }
            start_frame();
            return;
        case Ladder::Step::wait:
            settle_timer_.expires_at(ladder_.settle_deadline());
            settle_timer_.async_wait(
                [this, keep = port_.weak().lock()](boost::system::error_code ec) {
                    if (!ec)
                        port_.pump();
                });
            return;
        case Ladder::Step::lossless: {
            // The still scene's pixels again, lossless: an encode, no render.
            job_ = true;
            ladder_.lossless_started();
            auto spec = port_.level_spec(protocol::Level::lossless);
            spec.streamed = true;
            renderer_.encode(shown_image_, shown_header_, spec, view.arrival,
                             ladder_.shown_version(), port_.weak(), done_callback());
            shown_image_.reset();
            return;
        }
    }
}

void StreamController::start_frame() {
    job_ = true;
    RenderService::StreamLevels levels;
    levels.interactive = port_.level_spec(protocol::Level::interactive);
    levels.full = port_.level_spec(protocol::Level::full);
    levels.interactive.streamed = levels.full.streamed = true;
    levels.settle = settle_;
    renderer_.render_stream(latest_, std::move(levels), port_.weak(), done_callback());
}

RenderService::FrameDone StreamController::done_callback() {
    return [this, weak = port_.weak()](auto result) {
        auto keep = weak.lock();
        if (!keep)
            return;  // the connection is gone
        asio::post(port_.executor(), [this, keep, result = std::move(result)]() mutable {
            on_frame(std::move(result));
        });
    };
}

void StreamController::on_frame(
    std::expected<RenderService::FrameResult, protocol::ProtocolError> r) {
    job_ = false;
    if (!r) {
        // Do not retry the same state in a loop: the next change tries again.
        ladder_.failed();
        port_.send_error(r.error());
        port_.job_finished();
        return;
    }
    if (!ladder_.arrived(r->version, r->header.level)) {
        port_.pump();  // stale: the scene changed while it was encoded
        port_.job_finished();
        return;
    }
    if (r->header.level == protocol::Level::full) {
        shown_image_ = std::move(r->image);
        shown_header_ = r->header;
    }
    port_.count_frame(*r, std::string(protocol::to_string(r->header.level)));
    port_.send_frame(std::make_shared<const std::vector<std::uint8_t>>(std::move(r->message)),
                     Outbox::Kind::stream_frame);  // also while shutting down
    port_.pump();
    port_.job_finished();
}

}  // namespace tc

#include "stream_view.hpp"

#include <fmt/format.h>

#include <iostream>

#include "core/encoder.hpp"
#include "frame_window.hpp"

namespace tc::cli {

using nlohmann::json;

std::expected<void, Failure> StreamView::flush(Clock::time_point now, std::uint64_t above) {
    for (const auto& m : outbox_) {
        if (auto ok = conn_.send(m); !ok)
            return ok;
    }
    outbox_.clear();
    if (pending_.is_null())
        return {};
    const auto interval = std::chrono::duration<double>(1.0 / max_rate_);
    if (last_update_ && now - *last_update_ < interval)
        return {};
    seq_ = std::max(seq_, above) + 1;
    tracker_.sent(seq_, Clock::now());  // before the send: the server may read it at once
    if (auto ok = conn_.send({{"type", "update"}, {"seq", seq_}, {"scene", pending_}}); !ok)
        return ok;
    if (log_lines_) {
        std::string what;
        for (const auto& [k, v] : pending_.items())
            what += (what.empty() ? "" : ", ") + k;
        log(fmt::format("update seq {}: {}", seq_, what));
    }
    ++updates_;
    last_update_ = now;
    pending_ = nullptr;
    return {};
}

std::expected<StreamView::Shown, Failure> StreamView::frame(const protocol::DecodedFrame& f,
                                                            Clock::time_point now,
                                                            FrameWindow* window,
                                                            const std::string& out_dir,
                                                            const std::string& pattern, bool save) {
    const auto& h = f.header;
    if (h.streamed) {  // flow control: every stream frame
        if (auto ok = conn_.send({{"type", "ack"}, {"frame", h.frame_number}}); !ok)
            return std::unexpected(ok.error());
    }
    Shown shown;
    for (double ms : tracker_.frame(h.state_seq, now))
        shown.latency = last_latency_ = ms;
    rate_.tick(now);
    last_ = h;
    ++frames_;
    levels_[static_cast<int>(h.level) - 1]++;
    if (window) {
        if (auto img = decode_image(f.payload))
            window->show(*img);
    }
    if (!out_dir.empty() && save) {
        auto path = save_numbered_frame(out_dir, pattern, h.frame_number, f.payload, h.encoding);
        if (!path)
            return std::unexpected(path.error());
        ++saved_;
        shown.saved = ", saved " + *path;
    }
    return shown;
}

void StreamView::log(const std::string& line, bool always) const {
    if (log_lines_)
        std::cout << line << "\n" << std::flush;
    else if (always)
        std::cerr << "\r\x1b[K" << line << "\n";
}

}  // namespace tc::cli
